"""The report's document model (`Doc`: blocks rendered as Markdown or as one self-contained HTML page)
and the formatting of its cells (`fmt_num`, `fmt_band`, `fmt_rate`, `verdict_text`, and which
stopping rule produced a verdict: `stopping_text`, `decided_text`, `undersampled_text`; how many
workers ran at once while the solves were timed: `timed_with_text`)."""
import html as _html
import re

import numpy as np

from ..results.sequential import UNTIL_SETTLED
from ..results.store import run_values, worker_counts, worker_text

__all__ = ["Doc", "fmt_num", "fmt_band", "fmt_rate", "verdict_text", "is_sequential", "stopping_text",
           "decided_text", "undersampled_text", "timed_with_text"]


# ============================================================================ cells
def fmt_num(x, nd=4):
    """``x`` with ``nd`` decimals, ``—`` for None / not finite."""
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def fmt_band(b, nd=2):
    """``[lo, hi]`` with ``nd`` decimals, ``—`` for None."""
    return "—" if b is None else f"[{b[0]:.{nd}f}, {b[1]:.{nd}f}]"


def fmt_rate(k, n, rate, lo, hi, weighted=False):
    """``"k/n = rate [lo, hi]"`` as printed in the verdicts table; ``weighted`` (importance sampling):
    ``"rate [lo, hi] (weighted; k of n episodes violated)"``, the raw count apart from the weighted rate."""
    if rate is None:
        return "—"
    if weighted:
        return f"{rate:.4f} [{lo:.4f}, {hi:.4f}] (weighted; {k} of {n} episodes violated)"
    return f"{k}/{n} = {rate:.4f} [{lo:.4f}, {hi:.4f}]"


def verdict_text(s):
    """The verdict cell: ``holds``, ``violated``, or ``inconclusive (~N episodes to settle)``."""
    v = s["verdict"]
    if v is None:
        return f"no verdict: {s.get('no_verdict', 'no measured episode')}"
    settle = s["verdict_detail"].get("episodes_to_settle")
    if v == "inconclusive":
        return f"inconclusive (~{settle} episodes to settle)" if settle else "inconclusive"
    return v


def is_sequential(s):
    """True if the summary's verdict comes from the until-settled (anytime-valid) test."""
    return (s.get("stopping") or {}).get("rule") == UNTIL_SETTLED


def stopping_text(s):
    """The stopping rule that produced the verdict and its test's interval kind, in a few words (the
    correction over the pairs is the family-wise bound's cell; the text under the table explains)."""
    vd = s["verdict_detail"]
    if is_sequential(s):
        return "until settled, anytime-valid (mixture martingale)"
    if vd.get("interval") == "asymptotic":
        return "fixed n, importance sampling (asymptotic, CLT)"
    return f"fixed n, Clopper–Pearson ({vd.get('interval')})"


def decided_text(s):
    """The episode the verdict was reached at, or ``not settled at N`` (the episodes looked at)."""
    n = (s.get("stopping") or {}).get("decided_at_episode")
    if n is not None:
        return str(n) if is_sequential(s) else f"{n} (fixed in advance)"
    return f"not settled at {s['episodes'] + s['failed_episodes']}"


def undersampled_text(s):
    """The under-sampled pairs, left out of "holds" (``u of m``; until settled: from which step; fixed n:
    the trials a pair needs, `stats.min_trials`)."""
    vd = s["verdict_detail"]
    if not is_sequential(s):
        n = vd.get("min_trials")
        return "—" if n is None else f"{vd['undersampled']} of {vd['pairs']} (< {n} trials)"
    u, m, k = vd["undersampled"], vd["pairs"], vd.get("undersampled_from_step")
    if u == m:
        return f"all {m}"
    return f"{u} of {m}" + (f" (steps k ≥ {k})" if u and k is not None else "")


def timed_with_text(meta):
    """The sentence that says under how many concurrent workers the solve times were taken."""
    counts = worker_counts(meta)
    known = [c for c in counts if c is not None]
    if not known:
        return ("The store does not say how many workers ran at once (a run made before that was recorded); "
                "workers that share cores slow each other's solves.")
    cores = (meta.get("machine") or {}).get("cpu_count")
    resumes = len(counts) - 1
    runs = "this run" + (f" and its {resumes} resume{'s' if resumes > 1 else ''}" if resumes else "")
    if len(known) < len(counts):
        runs += "; ? = not recorded"
    dask = "dask" in run_values(meta, "backend")
    on = " on the Dask cluster's machines" if dask else (f" on a {cores}-core machine" if cores else "")
    shared = max(known) > 1
    text = f"Timed with {worker_text(counts)} worker process{'es' if shared else ''} at once ({runs}){on}."
    if shared:
        text += (" Workers that share the cores slow each other's solves, so these times are those of a loaded "
                 "machine: `cilqg bench --replans` times replans alone, and a `--jobs 1` campaign times the same "
                 "episodes with one worker.")
    return text


# ============================================================================ document
class Doc:
    """Blocks rendered as markdown or html: ("h", level, text), ("p", text), ("table", head, rows),
    ("img", relpath, alt), ("pre", text), ("ul", [items]), ("details", summary, text).

    Inline markup in text: ```code``` and ``**bold**``.  A ``details`` block is folded away (HTML
    ``<details>``; in Markdown the same element around a fenced block, which GitHub renders folded).
    """

    def __init__(self):
        self.blocks = []

    def h(self, level, text):
        self.blocks.append(("h", level, text))

    def p(self, text):
        self.blocks.append(("p", text))

    def table(self, head, rows):
        self.blocks.append(("table", list(head), [list(r) for r in rows]))

    def img(self, rel, alt):
        self.blocks.append(("img", rel, alt))

    def pre(self, text):
        self.blocks.append(("pre", text))

    def ul(self, items):
        self.blocks.append(("ul", list(items)))

    def details(self, summary, text):
        """Preformatted ``text`` folded under a one-line ``summary`` (plain text)."""
        self.blocks.append(("details", summary, text))

    # ------------------------------------------------------------------ markdown
    def markdown(self):
        out = []
        for b in self.blocks:
            kind = b[0]
            if kind == "h":
                out.append("#" * b[1] + " " + b[2])
            elif kind == "p":
                out.append(b[1])
            elif kind == "table":
                cell = lambda c: str(c).replace("|", "\\|").replace("\n", " ")
                out.append("| " + " | ".join(cell(c) for c in b[1]) + " |")
                out.append("|" + "|".join(" --- " for _ in b[1]) + "|")
                out += ["| " + " | ".join(cell(c) for c in r) + " |" for r in b[2]]
            elif kind == "img":
                out.append(f"![{b[2]}]({b[1]})")
            elif kind == "pre":
                out.append(_fenced(b[1]))
            elif kind == "ul":
                out += [f"- {item}" for item in b[1]]
            elif kind == "details":   # blank lines around the fence: GitHub renders markdown inside
                out.append(f"<details>\n<summary>{_html.escape(b[1], quote=False)}</summary>\n\n"
                           f"{_fenced(b[2])}\n\n</details>")
            out.append("")
        return "\n".join(out)

    # ------------------------------------------------------------------ html
    @staticmethod
    def _inline(text):
        t = _html.escape(str(text), quote=False)
        t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
        return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)

    def html(self, title):
        body = []
        for b in self.blocks:
            kind = b[0]
            if kind == "h":
                body.append(f"<h{b[1]}>{self._inline(b[2])}</h{b[1]}>")
            elif kind == "p":
                body.append(f"<p>{self._inline(b[1])}</p>")
            elif kind == "table":
                head = "".join(f"<th>{self._inline(c)}</th>" for c in b[1])
                rows = "\n".join("<tr>" + "".join(f"<td>{self._inline(c)}</td>" for c in r) + "</tr>" for r in b[2])
                body.append(f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{rows}\n</tbody>\n</table>")
            elif kind == "img":
                body.append(f'<figure><img src="{_html.escape(b[1])}" alt="{_html.escape(b[2])}">'
                            f"<figcaption>{self._inline(b[2])}</figcaption></figure>")
            elif kind == "pre":
                body.append(f"<pre>{_html.escape(b[1])}</pre>")
            elif kind == "ul":
                body.append("<ul>" + "".join(f"<li>{self._inline(i)}</li>" for i in b[1]) + "</ul>")
            elif kind == "details":
                body.append(f"<details>\n<summary>{_html.escape(b[1], quote=False)}</summary>\n"
                            f"<pre>{_html.escape(b[2])}</pre>\n</details>")
        style = ("body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1250px;"
                 "margin:2em auto;padding:0 1em;color:#222;line-height:1.45}"
                 "table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.9em}"
                 "th,td{border:1px solid #ccc;padding:.25em .55em;text-align:left;vertical-align:top}"
                 "th{background:#f2f2f2}tr:nth-child(even) td{background:#fafafa}"
                 "code,pre{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.9em}"
                 "pre{background:#f6f6f6;padding:.7em;overflow-x:auto}"
                 "details{margin:.6em 0 1.2em}summary{cursor:pointer;color:#444}"
                 "figure{margin:1em 0}img{max-width:100%;border:1px solid #ddd}"
                 "figcaption{font-size:.85em;color:#555}h2{border-bottom:1px solid #ddd;padding-bottom:.2em}")
        return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
                f"<title>{_html.escape(title)}</title>\n<style>{style}</style>\n</head>\n<body>\n"
                + "\n".join(body) + "\n</body>\n</html>\n")


def _fenced(text):
    """``text`` as a fenced Markdown code block."""
    return "```\n" + text.rstrip("\n") + "\n```"
