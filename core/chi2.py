"""Chi-square quantiles and the bounds the consistency checks derive from them (SciPy's distributions)."""

from __future__ import annotations

from scipy import stats


def quantile(p: float, dof: float) -> float:
    """``x`` with ``P(chi2_dof <= x) = p`` for ``0 < p < 1``."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi-square probability must be in (0, 1), got {p}")
    return float(stats.chi2.ppf(p, dof))


def cdf(x: float, dof: float) -> float:
    """``P(chi2_dof <= x)``."""
    return float(stats.chi2.cdf(x, dof))


def mean_bounds(dof: int, runs: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the average of ``runs`` independent chi2(dof) values (the ANEES of one
    instant over ``runs`` Monte Carlo runs): ``chi2(runs dof)`` quantiles over ``runs`` (Bar-Shalom,
    Li and Kirubarajan 2001, 5.4.2)."""
    a = (1.0 - level) / 2.0
    return quantile(a, dof * runs) / runs, quantile(1.0 - a, dof * runs) / runs
