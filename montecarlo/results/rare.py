"""Importance sampling of rare violations: a defensive mixture of mean shifts, and honest statistics.

At safety levels ``p >= 0.999`` a crude Monte Carlo estimate of a violation probability ``P`` needs
about ``z^2 (1 - P) / (P h^2)`` episodes for a relative half-width ``h`` (``P = 1e-4``, ``h = 0.1``:
about four million).  Importance sampling draws the simulator's standard normals ``xi`` (dimension
``d``) from a proposal ``q`` instead of ``phi = N(0, I_d)`` and weighs every episode by
``w(xi) = phi(xi) / q(xi)``; then ``E_q[1{fail} w] = P`` exactly.

The proposal is a *defensive mixture* (Hesterberg 1995, "Weighted average importance sampling and
defensive mixture distributions", Technometrics 37(2); Owen & Zhou 2000, "Safe and effective
importance sampling", JASA 95(449))::

    q(xi) = alpha_0 phi(xi) + sum_j alpha_j phi(xi - beta_j),       sum_j alpha_j = 1 - alpha_0,

so ``w <= 1 / alpha_0`` everywhere and the variance is never worse than ``1/alpha_0`` times crude
Monte Carlo's.  Each shift ``beta_j`` moves the mean onto the failure boundary of one near-active
(constraint, step) pair, along its linearised margin sensitivity (`shifts_for_linear_margins`).
Mixing the shifts of all pairs of an episode, with ``alpha_j`` proportional to each pair's
probability, is the estimator of a union of rare events of Owen, Maximov & Chertkov 2019
("Importance sampling the union of rare events with an application to power systems analysis",
Electronic Journal of Statistics 13(1)), so the same draws give the episode-level any-violation
probability.

All public functions return plain Python types (JSON-serialisable), ``None`` for undefined values.
"""
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp
from scipy.stats import norm

from .stats import _num

MIN_FAILURE_ESS = 100.0
MAX_RELATIVE_SE = 0.10
INSUFFICIENT = "insufficient effective sample size"


def shifts_for_linear_margins(A, c):
    """Mean shifts ``beta_j`` putting the mean of ``xi ~ N(beta_j, I)`` on the boundary ``g_j = 0``.

    For linear-Gaussian margins ``g_j(xi) = A_j . xi + c_j`` (positive = violated, ``xi ~ N(0, I)``)
    the closest point of the failure set ``{g_j >= 0}`` to the origin, the mode of ``phi`` restricted
    to it and the point a mean shift should aim at (the "design point"), is::

        beta_j = A_j max(-c_j, 0) / ||A_j||^2,            so  A_j . beta_j + c_j = 0 when c_j < 0,

    and then ``P(g_j > 0) = Phi(c_j / ||A_j||)`` exactly.  A pair already violated at the mean
    (``c_j >= 0``) is not rare and gets no shift (``beta_j = 0``).  ``A`` is ``(m, d)`` (one row per
    margin, a single ``(d,)`` row allowed), ``c`` is ``(m,)``; returns ``(m, d)``.  A zero row is a
    margin that does not depend on ``xi`` and has no direction: ``ValueError`` naming the row.
    """
    A = np.atleast_2d(np.asarray(A, float))
    c = np.atleast_1d(np.asarray(c, float))
    if c.shape != (A.shape[0],):
        raise ValueError(f"c must have one entry per row of A ({A.shape[0]}), got shape {c.shape}")
    norm2 = np.einsum("ij,ij->i", A, A)
    flat = np.flatnonzero(~(norm2 > 0))
    if flat.size:
        raise ValueError(f"margin row {int(flat[0])} of A is zero: it has no sensitivity to shift along")
    return A * (np.maximum(-c, 0.0) / norm2)[:, None]


def linear_margin_probability(A, c):
    """Exact ``P(A_j . xi + c_j > 0) = Phi(c_j / ||A_j||)`` for ``xi ~ N(0, I)`` (``norm.sf`` form)."""
    A = np.atleast_2d(np.asarray(A, float))
    return norm.sf(-np.atleast_1d(np.asarray(c, float)) / np.linalg.norm(A, axis=1))


def fit_linear_margins(xi, g, ridge=0.0):
    """Least-squares linearisation ``g_j ~ A_j . xi + c_j`` of margins observed on pilot draws.

    ``xi`` is ``(n, d)`` (standard normals of ``n`` pilot episodes), ``g`` is ``(n,)`` or ``(n, m)``
    (their margins); returns ``A`` ``(m, d)`` and ``c`` ``(m,)`` minimising
    ``sum_i (g_ij - A_j . xi_i - c_j)^2 + ridge ||A_j||^2`` (the intercept is not penalised), the
    sensitivity `shifts_for_linear_margins` aims along.  Exact when the margins are linear and
    ``n > d``; ``ridge > 0`` makes it defined for ``n <= d``: the ridge fit gives the direction
    ``u_j``, and a one-dimensional least-squares fit of ``g_j`` on ``u_j . xi`` its slope (the ridge
    shrinks the slope, which would aim the shift beyond the boundary).  The estimator stays unbiased whatever
    the fit: a poor direction only costs effective sample size, which `is_estimate` reports.
    """
    xi = np.atleast_2d(np.asarray(xi, float))
    g = np.asarray(g, float)
    g = g[:, None] if g.ndim == 1 else g
    if g.shape[0] != xi.shape[0]:
        raise ValueError(f"xi and g must have one row per draw, got {xi.shape[0]} and {g.shape[0]}")
    xm, gm = xi.mean(axis=0), g.mean(axis=0)
    X, G = xi - xm, g - gm
    A = np.linalg.solve(X.T @ X + float(ridge) * np.eye(xi.shape[1]), X.T @ G).T
    if ridge > 0:   # keep the ridge direction u_j, refit the slope along it: g ~ b_j (u_j . xi) + c_j
        S = X @ A.T
        ss = np.einsum("ij,ij->j", S, S)
        A = A * np.where(ss > 0, np.einsum("ij,ij->j", S, G) / np.where(ss > 0, ss, 1.0), 0.0)[:, None]
    return A, gm - A @ xm


@dataclass(frozen=True)
class MixtureProposal:
    """``q = alpha_0 N(0, I) + sum_j alpha_j N(beta_j, I)``; build it with `mixture_proposal`."""

    shifts: np.ndarray   # (J, d) the means beta_j
    alphas: np.ndarray   # (J + 1,) component weights, alphas[0] = alpha_0 for the unshifted phi

    @property
    def dim(self):
        return self.shifts.shape[1]

    def log_weight(self, xi):
        """``log w(xi) = log phi(xi) - log q(xi)`` for ``xi`` of shape ``(n, d)``, computed stably.

        ``phi(xi - beta) / phi(xi) = exp(beta . xi - ||beta||^2 / 2)``, so::

            log w = -logsumexp([log alpha_0, log alpha_j + beta_j . xi - ||beta_j||^2 / 2]_j)

        (never overflows, and ``log w <= -log alpha_0``).
        """
        xi = np.atleast_2d(np.asarray(xi, float))
        if xi.shape[1] != self.dim:
            raise ValueError(f"xi must have {self.dim} columns, got {xi.shape[1]}")
        expo = xi @ self.shifts.T - 0.5 * np.einsum("ij,ij->i", self.shifts, self.shifts)
        terms = np.concatenate([np.zeros((xi.shape[0], 1)), expo], axis=1)
        with np.errstate(divide="ignore"):
            return -logsumexp(terms + np.log(self.alphas), axis=1)

    def components(self, rng, n):
        """The mixture component of each of ``n`` draws (0 = unshifted), from ``rng``."""
        return rng.choice(len(self.alphas), size=int(n), p=self.alphas)

    def sample(self, rng, n):
        """``(xi, log_w)``: ``n`` draws ``(n, d)`` from ``q`` and their log-weights ``(n,)``.

        Component first (`components`), then ``xi = z + beta_component`` with ``z ~ N(0, I)`` from
        the same ``rng``: reproducible from the generator's seed.
        """
        comp = self.components(rng, n)
        xi = rng.standard_normal((int(n), self.dim))
        shifted = comp > 0
        xi[shifted] += self.shifts[comp[shifted] - 1]
        return xi, self.log_weight(xi)


def mixture_proposal(shifts, alpha0=0.1, weights=None):
    """The defensive mixture with means ``shifts`` ``(J, d)`` and unshifted weight ``alpha0``.

    The shifted components share ``1 - alpha0`` in proportion to ``weights`` (``(J,)``, e.g. each
    pair's estimated probability for a union, Owen, Maximov & Chertkov 2019), equally by default.
    ``alpha0`` in ``(0, 1]`` bounds every weight by ``1 / alpha0`` (Owen & Zhou 2000); 0.1-0.2 is
    the usual choice.
    """
    shifts = np.atleast_2d(np.asarray(shifts, float))
    if not 0.0 < float(alpha0) <= 1.0:
        raise ValueError(f"alpha0 must lie in (0, 1], got {alpha0}")
    J = shifts.shape[0]
    weights = np.ones(J) if weights is None else np.asarray(weights, float)
    if weights.shape != (J,) or np.any(weights < 0) or not np.all(np.isfinite(weights)) or weights.sum() <= 0:
        raise ValueError(f"weights must be {J} finite non-negative numbers, not all zero")
    alphas = np.concatenate([[float(alpha0)], (1.0 - float(alpha0)) * weights / weights.sum()])
    return MixtureProposal(shifts=shifts, alphas=alphas)


def _ess(v):
    """Kish's effective sample size ``(sum v)^2 / sum v^2`` (0 when all ``v`` are 0)."""
    s2 = float(np.sum(v * v))
    return float(np.sum(v)) ** 2 / s2 if s2 > 0 else 0.0


def is_estimate(indicators, log_w, confidence=0.95, min_failure_ess=MIN_FAILURE_ESS, max_rel_se=MAX_RELATIVE_SE):
    """Importance-sampling estimate of ``P = E_phi[1{fail}]`` from ``n`` weighted draws of ``q``.

    With ``f_i = 1{fail_i} w_i`` (``w_i = exp(log_w_i)``; Owen, *Monte Carlo theory, methods and
    examples*, 2013, ch. 9, eqs. 9.3 and 9.6)::

        P_hat = mean(f)                      (unbiased: E_q[f] = P)
        se    = std(f, ddof=1) / sqrt(n)
        interval = P_hat -/+ z se,  z = Phi^-1((1 + confidence) / 2),  clipped to [0, 1]
                                    (kind "asymptotic": the CLT, not an exact bound)
        weight ESS  = (sum w)^2 / sum w^2                 (Kish; Owen ch. 9.3)
        failure ESS = (sum f)^2 / sum f^2                 (the ESS of the weights that count)
        relative se = se / P_hat

    A probability's bounds lie in [0, 1]; the estimate itself is left unclipped (unbiased), and with
    weights up to ``1 / alpha_0`` a handful of draws can put it above 1.

    The plain weight ESS stays near ``n`` for a defensive mixture even when the few failures carry
    wildly unequal weights, so it says little about ``P_hat``.  The interval is accepted
    (``usable``) only when ``failure ESS >= min_failure_ess`` and ``relative se <= max_rel_se``;
    otherwise ``reason`` is "insufficient effective sample size" and no verdict should be drawn.

    ``variance_ratio = P_hat (1 - P_hat) / (n se^2)`` is how many crude episodes one weighted episode
    is worth at the same precision; ``episodes_needed(h)`` of crude MC and of this estimator follow
    from `crude_episodes_needed` and `is_episodes_needed`.
    """
    ind = np.asarray(indicators, bool).ravel()
    log_w = np.asarray(log_w, float).ravel()
    if ind.shape != log_w.shape:
        raise ValueError(f"indicators and log_w must have the same length, got {ind.size} and {log_w.size}")
    n = ind.size
    if n < 2:
        raise ValueError(f"need at least 2 draws, got {n}")
    w = np.exp(log_w)
    f = np.where(ind, w, 0.0)
    est = float(f.mean())
    se = float(f.std(ddof=1) / np.sqrt(n))
    z = float(norm.ppf(0.5 + 0.5 * confidence))
    rel = se / est if est > 0 else None
    fess = _ess(f)
    usable = bool(rel is not None and fess >= min_failure_ess and rel <= max_rel_se)
    return {
        "estimate": est, "se": se, "interval": np.clip([est - z * se, est + z * se], 0.0, 1.0).tolist(),
        "kind": "asymptotic", "confidence": float(confidence), "n": int(n), "failures": int(ind.sum()),
        "weight_ess": _ess(w), "failure_ess": fess, "relative_se": _num(rel),
        "variance_ratio": _num(est * (1.0 - est) / (n * se * se)) if se > 0 else None,
        "usable": usable, "reason": None if usable else INSUFFICIENT,
    }


def crude_episodes_needed(p, rel_half_width, confidence=0.95):
    """Crude Monte Carlo episodes for a relative half-width ``h``: ``n = z^2 (1 - p) / (p h^2)``."""
    z = norm.ppf(0.5 + 0.5 * confidence)
    return float(z * z * (1.0 - p) / (p * rel_half_width ** 2))


def is_episodes_needed(estimate, se, n, rel_half_width, confidence=0.95):
    """Weighted episodes for the same relative half-width: ``n' = z^2 (n se^2) / (P_hat^2 h^2)``
    (the per-draw variance ``n se^2`` of ``f`` is the estimator's, `is_estimate`)."""
    z = norm.ppf(0.5 + 0.5 * confidence)
    return float(z * z * n * se * se / (estimate * rel_half_width) ** 2)
