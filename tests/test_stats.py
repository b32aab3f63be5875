"""The χ² helpers of server.core.stats (moved here with them from test_ekf_slam.py)."""

import numpy as np
import pytest

from server.core.stats import chi2_interval, chi2_quantile


def test_chi2_quantiles() -> None:
    lo, hi = chi2_interval(3)
    assert lo == pytest.approx(0.2158, abs=1e-4) and hi == pytest.approx(9.3484, abs=1e-4)
    assert chi2_quantile(0.99, 2) == pytest.approx(-2 * np.log(0.01), rel=1e-9)
    assert chi2_quantile(0.5, 200) == pytest.approx(199.33, abs=0.01)
