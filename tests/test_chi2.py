"""Chi-square CDF and quantiles against SciPy (installed with evo) and tabulated values."""

import itertools

import pytest
from vislam.core import chi2


def test_quantiles_match_scipy():
    stats = pytest.importorskip("scipy.stats")
    for p, dof in itertools.product([1e-4, 0.025, 0.5, 0.95, 0.975, 0.999], [1, 2, 3, 4, 6, 12, 150, 1000]):
        assert chi2.quantile(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-10)
        x = stats.chi2.ppf(p, dof)
        assert chi2.cdf(x, dof) == pytest.approx(p, rel=1e-10)


def test_tabulated_values_and_anees_bounds():
    assert chi2.quantile(0.999, 4) == pytest.approx(18.46682695290317, rel=1e-12)  # the EKF's default gate
    assert chi2.quantile(0.95, 6) == pytest.approx(12.591587243743977, rel=1e-12)
    lo, hi = chi2.mean_bounds(6, 25)  # DESIGN.md: dof 6, N = 25 -> [4.72, 7.43]
    assert (round(lo, 2), round(hi, 2)) == (4.72, 7.43)
    with pytest.raises(ValueError):
        chi2.quantile(1.0, 4)
