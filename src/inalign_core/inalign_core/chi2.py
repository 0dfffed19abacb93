"""Chi-square quantiles on Python floats, through the regularised incomplete gamma function.

The filter's gates and the static detector's threshold need two quantiles once per filter
or detector; scipy.special answers them too, but importing it costs a few tenths of a second
at every start of a node or command. Here: ``P(a, x)`` and ``Q(a, x) = 1 - P(a, x)`` by
their power series (x < a + 1) or continued fraction (otherwise), each computed directly
where it is small, and their inverses by Newton steps kept inside a bracket (on the
logarithm of the tail being matched, so that probabilities down to 1e-300 keep their
relative precision). Agreement with scipy.special.gammaincinv / gammainccinv is tested to
1e-12 relative for shapes from 0.5 to 3000 (the detector uses 3w - 1 for a window of w
samples); P and Q themselves keep 1e-12 up to a = 1000.
"""

from __future__ import annotations

import functools
import math

_EPS = 1e-16
_TINY = 1e-300


def _prefactor_log(a: float, x: float) -> float:
    """``log(x^a e^-x / Gamma(a))``."""
    return a * math.log(x) - x - math.lgamma(a)


def _series(a: float, x: float) -> float:
    """``P(a, x)`` by its power series (converges fast for x < a + 1)."""
    term = 1.0 / a
    total = term
    n = a
    while True:
        n += 1.0
        term *= x / n
        total += term
        if abs(term) < abs(total) * _EPS:
            break
    return total * math.exp(_prefactor_log(a, x))


def _continued_fraction(a: float, x: float) -> float:
    """``Q(a, x)`` by its continued fraction, modified Lentz (for x >= a + 1)."""
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    i = 0
    while True:
        i += 1
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        if abs(d) < _TINY:
            d = _TINY
        c = b + an / c
        if abs(c) < _TINY:
            c = _TINY
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return h * math.exp(_prefactor_log(a, x))


def gamma_p(a: float, x: float) -> float:
    """The regularised lower incomplete gamma function ``P(a, x)``, a > 0, x >= 0."""
    if x <= 0.0:
        return 0.0
    return _series(a, x) if x < a + 1.0 else 1.0 - _continued_fraction(a, x)


def gamma_q(a: float, x: float) -> float:
    """The regularised upper incomplete gamma function ``Q(a, x) = 1 - P(a, x)``."""
    if x <= 0.0:
        return 1.0
    return 1.0 - _series(a, x) if x < a + 1.0 else _continued_fraction(a, x)


def _inverse(a: float, target: float, upper: bool) -> float:
    """The x where ``P(a, x)`` (``Q(a, x)`` if ``upper``) equals ``target`` in (0, 1).

    The smaller of the two tails is matched, on its logarithm and in ``log x``: Newton steps
    on ``log tail(x) - log tail_target`` (the tail's derivative in x is ``x^(a-1) e^-x /
    Gamma(a)``), bisection when a step leaves the bracket.
    """
    lower = not upper
    if target > 0.5:
        lower = not lower
        target = 1.0 - target
    log_target = math.log(target)

    def tail(x: float) -> float:
        if x <= 0.0:
            return 0.0 if lower else 1.0
        if lower:
            return _series(a, x) if x < a + 1.0 else 1.0 - _continued_fraction(a, x)
        return 1.0 - _series(a, x) if x < a + 1.0 else _continued_fraction(a, x)

    # A bracket [lo, hi]: the lower tail grows with x, the upper one shrinks.
    lo, hi = 0.0, max(a, 1.0)
    while (tail(hi) < target) if lower else (tail(hi) > target):
        lo, hi = hi, 2.0 * hi
    x = 0.5 * (lo + hi)
    for _ in range(200):
        t = tail(x)
        if not t > 0.0:
            # Underflow far out in a tail: back towards the other side of the bracket.
            if lower:
                lo = x
            else:
                hi = x
            x = 0.5 * (lo + hi)
            continue
        error = math.log(t) - log_target
        if error == 0.0:
            return x
        if (error < 0.0) == lower:
            lo = x
        else:
            hi = x
        # d log tail / d log x
        slope = math.exp(_prefactor_log(a, x)) / t
        step = -error / (slope if lower else -slope)
        new = x * math.exp(min(max(step, -50.0), 50.0))
        if not lo < new < hi:
            new = 0.5 * (lo + hi)
        if abs(new - x) <= 4.0 * _EPS * new:
            return new
        x = new
    return x


@functools.lru_cache(maxsize=256)
def chi2_ppf(probability: float, dof: float) -> float:
    """The chi-square quantile: the x with ``P(chi2_dof <= x) = probability``."""
    if not 0.0 < probability < 1.0 or not dof > 0.0:
        raise ValueError(
            f"chi2_ppf needs 0 < probability < 1 and dof > 0, got {probability}, {dof}"
        )
    return 2.0 * _inverse(0.5 * dof, probability, upper=False)


@functools.lru_cache(maxsize=256)
def chi2_isf(tail: float, dof: float) -> float:
    """The chi-square upper quantile: the x with ``P(chi2_dof > x) = tail``."""
    if not 0.0 < tail < 1.0 or not dof > 0.0:
        raise ValueError(f"chi2_isf needs 0 < tail < 1 and dof > 0, got {tail}, {dof}")
    return 2.0 * _inverse(0.5 * dof, tail, upper=True)
