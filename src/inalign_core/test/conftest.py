"""Fixtures shared by the inalign_core tests."""
