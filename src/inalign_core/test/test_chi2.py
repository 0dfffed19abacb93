"""Chi-square quantiles and the regularised incomplete gamma function against scipy.special."""

from __future__ import annotations

import itertools

import pytest
from scipy import special

from inalign_core import chi2

SHAPES = [0.5, 1.0, 1.5, 2.5, 3.0, 10.0, 29.0, 149.0, 299.0, 1000.0, 3000.0]
PROBABILITIES = [1e-300, 1e-12, 1e-6, 1e-3, 0.05, 0.3, 0.5, 0.7, 0.99, 0.9973, 1 - 1e-6, 1 - 1e-12]


@pytest.mark.parametrize(("a", "p"), list(itertools.product(SHAPES, PROBABILITIES)))
def test_inverses_agree_with_scipy(a: float, p: float) -> None:
    assert 2.0 * chi2._inverse(a, p, upper=False) == pytest.approx(
        2.0 * special.gammaincinv(a, p), rel=1e-12
    )
    assert 2.0 * chi2._inverse(a, p, upper=True) == pytest.approx(
        2.0 * special.gammainccinv(a, p), rel=1e-12
    )


@pytest.mark.parametrize("a", [a for a in SHAPES if a <= 1000.0])
def test_gamma_p_and_q_agree_with_scipy(a: float) -> None:
    # (Beyond a = 1000 the prefactor's exponent, hundreds in size, costs digits: 1e-11 at
    # 3000 far out in a tail; the quantiles above keep 1e-12.)
    for x in (1e-3 * a, 0.5 * a, a, a + 1.0, 2.0 * a + 5.0):
        assert chi2.gamma_p(a, x) == pytest.approx(special.gammainc(a, x), rel=1e-12, abs=1e-300)
        assert chi2.gamma_q(a, x) == pytest.approx(special.gammaincc(a, x), rel=1e-12, abs=1e-300)


def test_the_quantiles_the_filter_and_the_detector_use() -> None:
    # Gates: chi-square of 1 to 6 dof at the gate probability; detector: the upper quantile
    # of 6w - 2 dof at its false-alarm rate.
    for dof in range(1, 7):
        assert chi2.chi2_ppf(0.9999, dof) == pytest.approx(
            2.0 * special.gammaincinv(0.5 * dof, 0.9999), rel=1e-13
        )
    assert chi2.chi2_isf(1e-3, 6 * 20 - 2) == pytest.approx(
        2.0 * special.gammainccinv(3 * 20 - 1, 1e-3), rel=1e-13
    )


@pytest.mark.parametrize(("p", "dof"), [(0.0, 3), (1.0, 3), (0.5, 0), (float("nan"), 3)])
def test_out_of_range_arguments_are_refused(p: float, dof: int) -> None:
    with pytest.raises(ValueError, match="chi2_ppf needs"):
        chi2.chi2_ppf(p, dof)
