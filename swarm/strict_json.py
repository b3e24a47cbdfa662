"""JSON as RFC 8259 has it: what every summary.json, report body and results file is written
with. Python's json writes NaN and Infinity, which no other JSON reader takes; here a float that
is not finite becomes null (a reading that is absent, never a number that is not one), and
numpy scalars and arrays become their Python values."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def plain(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None and numpy values made Python's."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, np.generic):
        return plain(x.item())
    return x


def dumps(x: Any, **kwargs: Any) -> str:
    """json.dumps of plain(x), refusing anything that is still not strict JSON."""
    return json.dumps(plain(x), allow_nan=False, **kwargs)
