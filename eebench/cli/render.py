"""Printing for people (rich tables) and machines (JSON), shared by the results-reading commands."""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd


def _plain(value: Any) -> Any:
    """JSON-safe scalars: NaN -> None, numpy scalars -> Python, tuples -> lists."""
    if hasattr(value, "item") and not isinstance(value, (list, tuple, dict)):
        value = value.item()
    if isinstance(value, float) and math.isnan(value):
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


def print_json(doc: Any) -> None:
    print(json.dumps(doc, indent=2, default=str, allow_nan=False))


def _fmt(value: Any, col: str) -> str:
    value = _plain(value)
    if value is None:
        return "-"
    if isinstance(value, float):
        if col in ("rate", "ci_low", "ci_high") or col.endswith("_success"):
            return f"{value * 100:.1f}%"
        return f"{value:.2f}"
    if isinstance(value, list):
        return "(" + ",".join(map(str, value)) + ")"
    return str(value)


def print_table(df: pd.DataFrame, title: str | None = None, columns: list[str] | None = None) -> None:
    """A rich table of ``df`` (selected ``columns``); rates shown as percentages."""
    from rich.console import Console
    from rich.table import Table

    columns = columns or list(df.columns)
    table = Table(title=title, header_style="bold")
    for col in columns:
        table.add_column(col, justify="right" if df[col].dtype.kind in "iuf" else "left")
    for row in df[columns].itertuples(index=False):
        table.add_row(*(_fmt(v, c) for v, c in zip(row, columns)))
    console = Console()
    if not console.is_terminal:
        # piped or captured output has no width to respect; 80 columns would truncate every cell
        console = Console(width=200)
    console.print(table)
