"""Report documents made JSON-safe: what every analysis returns and ``--json`` prints.

    >>> import math
    >>> plain({"rate": math.nan, "budget": (8, 8, 10), "rows": [{"n": 3}]})
    {'rate': None, 'budget': [8, 8, 10], 'rows': [{'n': 3}]}
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd


def _plain(value: Any) -> Any:
    """JSON-safe scalars: NaN and infinities (a difference too few pairs can detect) -> None, numpy
    scalars -> Python, tuples -> lists."""
    if hasattr(value, "item") and not isinstance(value, (list, tuple, dict)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def plain(doc: Any) -> Any:
    """A nested document (dicts, lists, scalars) made JSON-safe with :func:`_plain` at every leaf."""
    if isinstance(doc, dict):
        return {k: plain(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [plain(v) for v in doc]
    return _plain(doc)


def records(df: pd.DataFrame) -> list[dict[str, Any]]:
    """DataFrame rows as JSON-safe dicts."""
    return [{k: _plain(v) for k, v in row.items()} for row in df.to_dict("records")]
