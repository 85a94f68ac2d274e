"""Chi-square distribution: CDF and quantile, exact to double precision, with no SciPy dependency.

``P(dof/2, x/2)``, the regularised lower incomplete gamma function, by its series below ``a + 1`` and
by the Lentz continued fraction of the upper function above (Numerical Recipes, 3rd ed., 6.2);
the quantile inverts the CDF by bisection.
"""

from __future__ import annotations

import math

_EPS = 1e-16
_TINY = 1e-300


def cdf(x: float, dof: float) -> float:
    """``P(chi2_dof <= x)``."""
    if x <= 0.0:
        return 0.0
    a, y = 0.5 * dof, 0.5 * x
    log_prefactor = -y + a * math.log(y) - math.lgamma(a)
    if y < a + 1.0:
        term = total = 1.0 / a
        n = 0
        while abs(term) > abs(total) * _EPS and n < 10_000:
            n += 1
            term *= y / (a + n)
            total += term
        return min(1.0, total * math.exp(log_prefactor))
    b = y + 1.0 - a
    c, d = 1.0 / _TINY, 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1.0 / d
        h *= d * c
        if abs(d * c - 1.0) < _EPS:
            break
    return max(0.0, 1.0 - math.exp(log_prefactor) * h)


def quantile(p: float, dof: float) -> float:
    """``x`` with ``P(chi2_dof <= x) = p`` for ``0 < p < 1``."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi-square probability must be in (0, 1), got {p}")
    lo, hi = 0.0, max(1.0, float(dof))
    while cdf(hi, dof) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid, dof) < p else (lo, mid)
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


def mean_bounds(dof: int, runs: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the average of ``runs`` chi2(dof) values (ANEES): ``chi2(runs dof) quantiles / runs``."""
    a = (1.0 - level) / 2.0
    return quantile(a, dof * runs) / runs, quantile(1.0 - a, dof * runs) / runs
