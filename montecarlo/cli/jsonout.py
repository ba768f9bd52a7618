"""What every ``--json`` flag prints: strict JSON, whatever the numbers are.

Python's `json` writes ``Infinity`` and ``NaN`` for non-finite floats, which no JSON reader accepts
(a plan with no state constraint has a chance margin of ``-inf``).  `json_text` writes them as
``null``, the way the tables print ``-``, and numpy's scalars and arrays as plain numbers and lists.
"""
import json
import math

import numpy as np


def strict(value):
    """``value`` with every non-finite float replaced by None, numpy scalars and arrays by Python
    numbers and lists, tuples by lists (dict keys are kept)."""
    if isinstance(value, dict):
        return {k: strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_text(value, indent=None):
    """``value`` as strict JSON text (`strict`)."""
    return json.dumps(strict(value), indent=indent, allow_nan=False)
