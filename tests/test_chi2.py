"""Chi-square quantiles: tabulated values, the ANEES bounds of DESIGN.md, and the range check."""

import pytest
from vislam.core import chi2


def test_tabulated_values_and_anees_bounds():
    assert chi2.quantile(0.999, 4) == pytest.approx(18.46682695290317, rel=1e-12)  # the EKF's default gate
    assert chi2.quantile(0.95, 6) == pytest.approx(12.591587243743977, rel=1e-12)
    assert chi2.cdf(9.0, 3) == pytest.approx(0.970709, abs=1e-6)  # DESIGN.md: landmarks with d2 <= 9
    lo, hi = chi2.mean_bounds(6, 25)  # DESIGN.md: dof 6, N = 25 -> [4.72, 7.43]
    assert (round(lo, 2), round(hi, 2)) == (4.72, 7.43)
    with pytest.raises(ValueError):
        chi2.quantile(1.0, 4)
