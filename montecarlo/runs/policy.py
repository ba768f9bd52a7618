"""Which episodes of a campaign are recorded (``--log none|violations|sample:K|all``)."""
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError

__all__ = ["LogPolicy", "parse_log_policy"]


@dataclass(frozen=True)
class LogPolicy:
    """Which episodes are recorded: ``mode`` in none/violations/sample/all; ``sample`` the indices
    (mode "sample")."""

    mode: str = "none"
    k: int = 0
    sample: frozenset = frozenset()

    @property
    def spec(self):
        return f"sample:{self.k}" if self.mode == "sample" else self.mode

    def maybe(self, index):
        """Could episode ``index`` be recorded (known before it runs)?"""
        return self.mode in ("all", "violations") or (self.mode == "sample" and int(index) in self.sample)

    def wants(self, result):
        """Record this finished episode?"""
        if self.mode == "none" or not result.steps:
            return False
        if self.mode == "violations":
            return bool(result.any_violation or result.any_collision)
        return self.maybe(result.index)


def parse_log_policy(spec, episodes, seed, drawn=None):
    """`LogPolicy` of a ``--log`` value; a bad value is a usage error naming the flag.  ``sample:K`` draws K
    of the ``episodes`` with the ``seed``, or keeps the indices ``drawn`` when the run drew them already
    (a resume, even one with more episodes, records no others: K in all)."""
    spec = str(spec).strip()
    if spec in ("none", "violations", "all"):
        return LogPolicy(spec)
    if spec.startswith("sample:"):
        raw = spec[len("sample:"):]
        try:
            k = int(raw)
        except ValueError:
            k = None
        if k is None or k < 1:
            raise UsageError(f"--log sample:K: K must be an integer >= 1, got {raw!r}")
        if k > episodes:
            raise UsageError(f"--log sample:{k}: K must not exceed the {episodes} episodes per method")
        idx = np.random.default_rng(seed).choice(episodes, k, replace=False) if drawn is None else drawn
        return LogPolicy("sample", k, frozenset(int(i) for i in idx))
    raise UsageError(f"--log: expected none, violations, sample:K or all, got {spec!r}")
