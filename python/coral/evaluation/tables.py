"""Result tables written three ways: Markdown (for reading), CSV and JSON
(for tools). All writes are atomic (:mod:`coral.common.atomic`).

A cell is a str, int, float, None (undefined, shown as an em dash) or a
:class:`coral.evaluation.metrics.MeanCI` (a mean over seeds with its 95 % CI, shown
``mean ± half``; CSV gives it a ``<key>_ci95`` and ``<key>_n`` column
beside ``<key>``, JSON an object ``{"mean", "ci95", "n"}``), or a list/dict
of such values (data columns only; CSV writes it as compact JSON).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from coral.common.atomic import write_json, write_text
from coral.evaluation.metrics import MeanCI

#: Shown for undefined values.
DASH = "—"


@dataclass(frozen=True)
class Column:
    """A table column: ``key`` into the row dicts, ``header`` for Markdown,
    ``decimals`` for numbers (None: as is). ``markdown=False`` keeps a column
    out of the Markdown table (raw data), ``data=False`` out of CSV/JSON (a
    display-only combination such as "E/V")."""

    key: str
    header: str
    decimals: int | None = None
    markdown: bool = True
    data: bool = True
    align: str = "right"
    #: Markdown formatting of a plain number (instead of ``decimals``).
    fmt: Callable[[float], str] | None = None


@dataclass
class Table:
    """Rows of dicts under named columns, with a title and notes (caption)."""

    name: str
    title: str
    columns: list[Column]
    rows: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    # -- Markdown ---------------------------------------------------------

    def to_markdown(self, heading: str = "##") -> str:
        cols = [c for c in self.columns if c.markdown]
        out = [f"{heading} {self.title}", ""]
        out.append("| " + " | ".join(c.header for c in cols) + " |")
        out.append("|" + "|".join(":---" if c.align == "left" else "---:" for c in cols) + "|")
        for r in self.rows:
            out.append("| " + " | ".join(_md_cell(r.get(c.key), c) for c in cols) + " |")
        if self.notes:
            out.append("")
            out.extend(self.notes)
        return "\n".join(out) + "\n"

    # -- CSV / JSON ---------------------------------------------------------

    def _data_columns(self) -> list[tuple[Column, bool]]:
        return [(c, any(isinstance(r.get(c.key), MeanCI) for r in self.rows)) for c in self.columns if c.data]

    def to_csv(self) -> str:
        cols = self._data_columns()
        header: list[str] = []
        for c, ci in cols:
            header += [c.key, f"{c.key}_ci95", f"{c.key}_n"] if ci else [c.key]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(header)
        for r in self.rows:
            line: list[Any] = []
            for c, ci in cols:
                v = r.get(c.key)
                if ci:
                    m = v if isinstance(v, MeanCI) else MeanCI(_num(v), None, 0 if v is None else 1)
                    line += [_csv(m.mean), _csv(m.half), m.n]
                else:
                    line.append(_csv(v))
            w.writerow(line)
        return buf.getvalue()

    def to_json(self) -> dict[str, Any]:
        cols = [c for c in self.columns if c.data]
        return {
            "name": self.name,
            "title": self.title,
            "columns": [{"key": c.key, "header": c.header} for c in cols],
            "rows": [{c.key: _json(r.get(c.key)) for c in cols} for r in self.rows],
            "notes": self.notes,
        }

    def write(self, out_dir: str | Path, stem: str | None = None) -> list[Path]:
        """Writes ``<stem>.md``, ``<stem>.csv`` and ``<stem>.json`` (stem
        defaults to the table's name) into ``out_dir``; returns the paths."""
        d = Path(out_dir)
        s = stem or self.name
        paths = [d / f"{s}.md", d / f"{s}.csv", d / f"{s}.json"]
        write_text(paths[0], self.to_markdown("#"))
        write_text(paths[1], self.to_csv())
        write_json(paths[2], self.to_json())
        return paths


def _md_cell(v: Any, c: Column) -> str:
    if c.fmt is not None and isinstance(v, (int, float)) and not isinstance(v, bool):
        return c.fmt(float(v))
    return format_cell(v, c.decimals)


def format_p(p: float) -> str:
    """A p-value as the paper prints them (two decimals), small ones bounded."""
    if p < 0.001:
        return "< 0.001"
    if p < 0.01:
        return f"{p:.3f}"
    return f"{p:.2f}"


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def format_number(v: float | None, decimals: int | None) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return DASH
    if decimals is None:
        # Counts as they are; a mean over seeds, or its interval, with one decimal.
        return f"{v:.1f}" if isinstance(v, float) and not v.is_integer() else str(v)
    return f"{v:.{decimals}f}"


def format_cell(v: Any, decimals: int | None = None) -> str:
    """A cell as Markdown text."""
    if v is None:
        return DASH
    if isinstance(v, MeanCI):
        if v.mean is None:
            return DASH
        m = format_number(v.mean, decimals)
        return m if v.half is None else f"{m} ± {format_number(v.half, decimals)}"
    if isinstance(v, bool):
        return "✓" if v else "–"
    if isinstance(v, float):
        return format_number(v, decimals)
    return str(v).replace("|", "\\|")


def _csv(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"), allow_nan=False)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def _json(v: Any) -> Any:
    if isinstance(v, MeanCI):
        return v.as_dict()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
