"""CILQG-CL in closed loop (notes N27): its one-step prediction means what it says, CILQG's does not."""
import pytest
from scipy.stats import chi2

from montecarlo.reporting.derived import calibration
from montecarlo.results.store import Store
from montecarlo.runs.campaign import run_campaign

from conftest import short_two_static

pytestmark = pytest.mark.slow  # two small campaigns


@pytest.fixture(scope="module")
def open_road_run(tmp_path_factory):
    """40 episodes of 25 steps on two-static's road and noise with its obstacles far ahead."""
    folder = tmp_path_factory.mktemp("road-cl")
    out = folder / "run"
    path = short_two_static(folder, steps=25)
    run_campaign(str(path), "cilqg,cilqg-cl", 40, 1, 0, out, progress=False)
    with Store(out, readonly=True) as st:
        return {m: calibration(st.arrays(m)) for m in ("cilqg", "cilqg-cl")}


def test_cilqg_cl_one_step_prediction_is_calibrated(open_road_run):
    # r^T P^-1 r of the true next position against the plan's (x_1, Sigma_1): chi-square with 2 DOF
    # when Sigma_1 is the covariance the true state has given the replan's information
    cal = open_road_run["cilqg-cl"]
    n = cal["n"]
    assert n > 500
    lo, hi = chi2.ppf([0.0005, 0.9995], 2 * n) / n   # the mean of n independent chi2(2), two-sided 99.9 %
    assert lo < cal["mean"] < hi, (cal["mean"], lo, hi)


def test_cilqg_one_step_prediction_is_over_confident(open_road_run):
    # CILQG predicts with the posterior Sigma^m_1, which has the measurement at step 1 the replan lacks
    cal = open_road_run["cilqg"]
    hi = chi2.ppf(0.9995, 2 * cal["n"]) / cal["n"]
    assert cal["mean"] > hi, (cal["mean"], hi)
    assert cal["mean"] > open_road_run["cilqg-cl"]["mean"]
