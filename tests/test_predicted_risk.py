"""The violations the plans expect (`montecarlo.reporting.derived.predicted_risk`), against an analytic
case and sampled positions (the report's table of them: `tests/test_report.py`)."""
import numpy as np
import pytest
from scipy.stats import binom, norm

from cilqg.geometry import signed_distance, signed_distances
from montecarlo.reporting.derived import predicted_risk
from scenarios.scenario import StaticObstacle

BOX = np.array([[25.0, -6.0], [31.0, -6.0], [31.0, -2.0], [25.0, -2.0]])
KITE = np.array([[0.0, 0.0], [4.0, 1.0], [3.0, 4.0], [-1.0, 2.0]])


@pytest.mark.parametrize("poly", [BOX, KITE])
def test_the_signed_distances_of_many_points_are_each_points(poly):
    pts = np.random.default_rng(3).uniform(poly.min(0) - 4.0, poly.max(0) + 4.0, size=(2000, 2))
    phi, grad = signed_distances(pts, poly)
    exact = [signed_distance(p, poly) for p in pts]
    assert np.max(np.abs(phi - [d for d, _ in exact])) < 1e-12
    assert np.max(np.abs(grad - [g for _, g in exact])) < 1e-12
    assert 0.05 < np.mean(phi < 0.0) < 0.5  # inside and outside both tested


def _arrays(mean, cov, viol):
    E, K = mean.shape[:2]
    valid = np.ones((E, K), bool)
    valid[:, 0] = False  # column 0 holds no step
    return {"episodes_ok": np.ones(E, bool), "valid": valid, "pred_mean": mean, "pred_cov": cov,
            "state_viol": viol}


def test_a_prediction_beside_an_edge_expects_the_normal_tail_probability():
    # the predicted position 0.5 m above the box's top edge (y = -2), sigma 0.2 m, margin 0.8 m:
    # the margin is violated when the distance falls below 0.8, with probability Phi((0.8 - 0.5) / 0.2)
    E, K = 3, 4
    mean = np.tile([28.0, -1.5], (E, K, 1))
    cov = np.tile(np.diag([0.3 ** 2, 0.2 ** 2]), (E, K, 1, 1))
    viol = np.zeros((E, K, 1), bool)
    viol[0, 1:, 0] = True
    r = predicted_risk(_arrays(mean, cov, viol), [StaticObstacle(BOX, 0.8)])[0]
    assert r["predicted"] == pytest.approx(E * (K - 1) * norm.cdf(1.5))
    assert r["observed"] == K - 1
    assert list(r["trials"]) == [0, E, E, E]
    assert r["predicted_rate"][1:] == pytest.approx(norm.cdf(1.5))
    assert r["observed_rate"][1:] == pytest.approx(1 / 3)


def test_the_expected_violations_match_sampled_positions():
    """Positions drawn from each prediction violate the margin (exact distance) as often as expected."""
    rng = np.random.default_rng(7)
    E, K = 400, 6
    mean = np.column_stack([rng.uniform(26.0, 30.0, E * K), rng.uniform(-1.9, 0.5, E * K)]).reshape(E, K, 2)
    s = rng.uniform(0.05, 0.3, (E, K))
    cov = np.einsum("ek,ab->ekab", s ** 2, np.eye(2))
    true = mean + s[..., None] * rng.standard_normal((E, K, 2))
    phi, _ = signed_distances(true.reshape(-1, 2), BOX)
    viol = (phi < 1.2).reshape(E, K, 1)
    r = predicted_risk(_arrays(mean, cov, viol), [StaticObstacle(BOX, 1.2)])[0]
    n = E * (K - 1)
    # the edge is straight here, so the linearization is exact; the count is binomial about the expectation
    lo, hi = binom.ppf([0.0005, 0.9995], n, r["predicted"] / n)
    assert 50 < r["predicted"] < n - 50
    assert lo <= r["observed"] <= hi


def test_a_method_without_a_predicted_covariance_expects_nothing():
    E, K = 2, 3
    a = _arrays(np.full((E, K, 2), np.nan), np.full((E, K, 2, 2), np.nan), np.zeros((E, K, 1), bool))
    assert predicted_risk(a, [StaticObstacle(BOX, 1.0)]) == {}


def test_the_risk_by_replan_splits_the_expected_and_observed_violations_by_the_status_of_the_step():
    """`risk_by_replan`: each step counted under the status of the replan that led to it, the
    statuses in `REPLAN_STATUSES` order, and the parts adding up to `predicted_risk`."""
    from montecarlo.reporting.derived import risk_by_replan
    E, K = 4, 5
    mean = np.tile([28.0, -1.5], (E, K, 1))
    sigma = np.array([0.2, 0.4, 0.2, 0.4])[:, None] * np.ones((E, K))
    cov = np.einsum("ek,ab->ekab", sigma ** 2, np.eye(2))
    viol = np.zeros((E, K, 1), bool)
    viol[1, 2:, 0] = True                     # three violations after `recovered` replans
    viol[0, 3, 0] = True                      # one after a `converged` one
    a = _arrays(mean, cov, viol)
    a["status"] = np.full((E, K), "", object)
    a["status"][:, 1:] = "converged"
    a["status"][1, 2:] = "recovered"
    a["status"][3, 1:] = "infeasible"
    mean[2, 4] = np.nan                       # a fallback step: no plan, no prediction
    a["status"][2, 4] = "fallback"
    by = risk_by_replan(a, [StaticObstacle(BOX, 0.8)])
    assert list(by) == ["converged", "infeasible", "recovered"]
    assert [by[s]["steps"] for s in by] == [4 + 1 + 3, 4, 3]
    assert [by[s]["observed"] for s in by] == [1, 0, 3]
    tail = {0.2: norm.cdf(0.3 / 0.2), 0.4: norm.cdf(0.3 / 0.4)}   # Phi((margin - distance) / sigma)
    assert by["converged"]["predicted"] == pytest.approx(4 * tail[0.2] + 1 * tail[0.4] + 3 * tail[0.2])
    assert by["recovered"]["predicted"] == pytest.approx(3 * tail[0.4])
    assert by["infeasible"]["predicted"] == pytest.approx(4 * tail[0.4])
    total = predicted_risk(a, [StaticObstacle(BOX, 0.8)])[0]
    assert sum(v["observed"] for v in by.values()) == total["observed"]
    assert sum(v["predicted"] for v in by.values()) == pytest.approx(total["predicted"])
    a["pred_mean"][:] = np.nan
    assert risk_by_replan(a, [StaticObstacle(BOX, 0.8)]) == {}
