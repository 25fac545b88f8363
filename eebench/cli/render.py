"""Printing for people (rich tables) and machines (JSON), shared by the results-reading commands."""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

from eebench.analysis.document import _plain, plain, records  # noqa: F401 (the CLI prints the library's documents)

if TYPE_CHECKING:
    import pandas as pd


# Short headers for wide columns, so a summary fits 80 columns (--json keeps the full names).
SHORT_HEADERS = {"successes": "ok", "ci_low": "low", "ci_high": "high", "latency_ms": "ms", "gflops": "GFLOPs",
                 "full_success": "full", "exits_id": "exits", "started_at": "started"}
# Cells people copy into the next command: names, ids, budgets.
COPIED = {"task", "policy", "budget", "best", "benchmark", "render", "exits_id", "id", "kind", "status", "name"}


def print_json(doc: Any) -> None:
    print(json.dumps(doc, indent=2, default=str, allow_nan=False))


def print_wrapped(text: str, width: int = 80) -> None:
    """A line of prose under a table, folded at spaces to ``width`` columns (never inside a word or a
    budget, so every number stays whole and copyable)."""
    import textwrap

    print(textwrap.fill(text, width, break_long_words=False, break_on_hyphens=False))


def gflops_text(value: float | None) -> str:
    """GFLOPs to 3 significant figures, never as an exponent, so a tiny policy's costs are not 0; '-' if unknown.

        >>> [gflops_text(x) for x in (0.30712, 12.43, 91.94, 9.996, 999.7, 1234.4, 0.0042, 0.0, None, float("nan"))]
        ['0.307', '12.4', '91.9', '10.0', '1000', '1234', '0.00420', '0', '-', '-']
    """
    if value is None or math.isnan(value):
        return "-"
    rounded = float(f"{value:.3g}")  # round first: 9.996 is 10.0, 999.7 is 1000
    if rounded == 0:
        return "0"
    if abs(rounded) >= 1000:
        return f"{value:.0f}"
    return f"{rounded:.{2 - math.floor(math.log10(abs(rounded)))}f}"


def _fmt(value: Any, col: str) -> str:
    value = _plain(value)
    if value is None:
        return "-"
    if isinstance(value, float):
        if "gflops" in col.lower():
            return gflops_text(value)
        if col in ("rate", "ci_low", "ci_high") or col.endswith("_success"):
            return f"{value * 100:.1f}%"
        return f"{value:.2f}"
    if isinstance(value, list):
        return "(" + ",".join(map(str, value)) + ")"
    return str(value)


def print_table(df: pd.DataFrame, title: str | None = None, columns: list[str] | None = None,
                headers: dict[str, str] | None = None, heading: str | None = None) -> None:
    """A rich table of ``df`` (selected ``columns``, optionally shown under shorter ``headers``);
    rates shown as percentages. ``heading``: a column shown not as a column but on a line of its
    own above each run of rows that share its value, in the first column (a long task name costs
    the table no width beside the others)."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    columns = columns or list(df.columns)
    # No forced width: the table takes the terminal's (80 when unknown) and long cells fold onto
    # a second line instead of being cut, so every name stays whole and copyable.
    # collapse_padding: two spaces between columns, not three (the box's blank divider plus both
    # cells' padding), so a seven-column report such as `best` fits 80 columns unfolded
    table = Table(title=title, header_style="bold", box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    cells = [[_fmt(v, c) for v, c in zip(row, columns)] for row in df[columns].itertuples(index=False)]
    for col in columns:
        numeric = df[col].dtype.kind in "iuf"
        # names, ids and budgets (what users copy) never wrap; numbers, headers and prose wrap
        # or fold instead, so rich narrows them first and nothing ends in an ellipsis
        table.add_column({**SHORT_HEADERS, **(headers or {})}.get(col, col), justify="right" if numeric else "left",
                         overflow="fold", no_wrap=col in COPIED)
    last = object()
    for value, row in zip(df[heading] if heading else [None] * len(cells), cells):
        if heading and value != last:
            table.add_row(str(value), *[""] * (len(columns) - 1), style="bold")
            last = value
        table.add_row(*row)
    Console().print(table)
