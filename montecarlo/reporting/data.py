"""What the report reads: a campaign's metadata and, per method, its arrays and summary.

Everything comes through `montecarlo.results.store.Store` (opened ``readonly=True``: the report
never writes the store, and works on a live campaign or read-only media) and the summaries
``cilqg validate --json`` prints, so the report's numbers and the command line's always agree:

* a method of a fixed-n campaign: `montecarlo.results.stats.summarize` over its stored episodes,
  labelled by `montecarlo.results.stats.label_crude` and `montecarlo.results.sequential.mark_fixed_n`;
* a method of an until-settled campaign (its entry in the run metadata's ``sequential`` state,
  `montecarlo.results.sequential.STATE_KEY`, with at least one look): `montecarlo.results.sequential.prefix_summary`
  over the episodes ``0 .. n-1`` its test looked at, with ``stopping = {rule: "until-settled",
  decided_at_episode}``.  Its arrays and episode rows are cut to those episodes too, so that every
  section describes the episodes behind the verdict (episodes stored after the last look, from an
  interrupted batch, are left out and counted in `MethodData.unlooked`);
* a method of an importance-sampled campaign (``--estimator is``):
  `montecarlo.results.weighted.method_weighted_summary` over its stored episodes and weights.
"""
import sqlite3
from pathlib import Path

import numpy as np

from scenarios.loader import loads

from ..errors import UsageError
from ..results.sequential import STATE_KEY, mark_fixed_n, sequential_summary
from ..results.stats import SUMMARIZE_KEYS, label_crude, summarize
from ..results.store import Store, store_path
from ..results.weighted import is_weighted, method_weighted_summary
from .style import method_color, method_label

__all__ = ["MethodData", "load_campaign", "constraint_names", "stored_scenario", "sequential_state"]


class MethodData:
    """One method's arrays (`Store.arrays`), summary (see the module docstring) and episode rows;
    ``seq`` its entry of the until-settled state (None for a fixed-n verdict) and ``unlooked`` the
    stored episodes its test has not looked at (left out of ``arrays`` and ``rows``)."""

    def __init__(self, name, arrays, summary, rows, seq=None, unlooked=0):
        self.name = name
        self.a = arrays
        self.s = summary
        self.rows = rows
        self.seq = seq
        self.unlooked = unlooked
        self.margins = arrays["state_margins"]   # (E, K, C) true state margins [m], NaN where not valid
        self.ok = np.asarray(arrays["episodes_ok"], bool)

    @property
    def label(self):
        return method_label(self.name)

    @property
    def color(self):
        return method_color(self.name)


def _store_file(run_dir):
    """``(run_dir, store file)``, absolute (the report's commands work from any folder), of a run
    directory or of a store file given directly."""
    raw = str(run_dir)
    run_dir = Path(run_dir).absolute()
    if run_dir.suffix in (".sqlite", ".sqlite3", ".db") and run_dir.is_file():
        return run_dir.parent, run_dir
    if not run_dir.exists():
        raise UsageError(f"report: {raw!r} does not exist")
    if not run_dir.is_dir():
        raise UsageError(f"report: {raw!r} is not a directory")
    store_file = store_path(run_dir)
    if not store_file.is_file():
        raise UsageError(f"report: no campaign store in {raw!r} (expected {str(store_file)!r}; "
                         "run `cilqg validate ... --out DIR` first)")
    return run_dir, store_file


def load_campaign(run_dir):
    """``(run_dir, store_file, meta, [MethodData])`` of a run directory (or its store file), methods
    in the run's order; `UsageError` if there is no readable store with episodes."""
    run_dir, store_file = _store_file(run_dir)
    try:
        with Store(store_file, readonly=True) as st:
            meta = st.run_meta()
            stored = st.methods()
            order = [m for m in (meta.get("methods") or []) if m in stored]
            methods = order + [m for m in stored if m not in order]
            if not methods:
                raise UsageError(f"report: the campaign store {str(store_file)!r} holds no episodes yet")
            if meta.get("p") is None:
                raise UsageError(f"report: the campaign store {str(store_file)!r} has no run metadata (p)")
            data = [_method_data(st, m, meta) for m in methods]
    except sqlite3.DatabaseError as exc:   # what the store raises on a file that is not one
        raise UsageError(f"report: {str(store_file)!r} is not a readable campaign store ({exc})") from None
    return run_dir, store_file, meta, data


def sequential_state(meta):
    """The run's until-settled state (`montecarlo.runs.sequential`), None for a fixed-n campaign."""
    state = meta.get(STATE_KEY)
    return state if isinstance(state, dict) and state.get("methods") else None


def _method_data(st, m, meta):
    """``m``'s `MethodData`: its until-settled test's episodes and verdict if it has looked, else
    the fixed-n summary of every stored episode (module docstring)."""
    p = float(meta["p"])
    a, rows = st.arrays(m), st.episode_rows(m)
    C = a["state_viol"].shape[2]
    state = sequential_state(meta)
    ms = (state or {}).get("methods", {}).get(m)
    if is_weighted(meta):
        return MethodData(m, a, method_weighted_summary(st, m, meta, p=p, state_names=constraint_names(meta, C),
                                                        arrays=a), rows)
    if not ms or not ms.get("history"):
        names = meta.get("state_names")
        s = summarize(**{key: a[key] for key in SUMMARIZE_KEYS}, p=p,
                      state_names=names if names is not None and len(names) == C else None)
        return MethodData(m, a, mark_fixed_n(label_crude(s)), rows)
    n = int(ms["episodes"])
    s = sequential_summary(st, m, state, p, constraint_names(meta, C), arrays=a)
    keep = np.asarray(a["index"]) < n
    a = {key: v[keep] for key, v in a.items()}
    return MethodData(m, a, s, [r for r in rows if int(r["idx"]) < n], seq=ms, unlooked=int((~keep).sum()))


def constraint_names(meta, C):
    """The run's names of its ``C`` state constraints (``state0``... when they are not stored)."""
    names = meta.get("state_names")
    return list(names) if names is not None and len(names) == C else [f"state{i}" for i in range(C)]


def stored_scenario(meta):
    """The scenario rebuilt from its stored text (None if it cannot be)."""
    text = meta.get("scenario_text")
    if not text:
        return None
    try:
        return loads(text, meta.get("scenario_source") or "<stored scenario>")
    except Exception:
        return None
