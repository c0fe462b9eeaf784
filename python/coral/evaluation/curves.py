"""Learning curves from a training run's ``progress.csv`` (matplotlib, Agg).

Expected ``RUN/progress.csv``: a header row, then one row per log point;
the columns used (any may be missing, then its panel is left out):

* ``global_step``: environment steps so far (x axis);
* ``stage``: curriculum stage (0-4) at that step (drawn as shaded bands);
* ``ep_rew_mean``: mean episode return over recent episodes;
* ``success_rate``: fraction (0..1) of recent episodes that reached the
  goal, plotted in % (values above 1 are taken as % already);
* ``ep_len_mean``: mean episode length over recent episodes, steps.

stable-baselines3's CSV logger names (``time/total_timesteps``,
``rollout/ep_rew_mean``, ``rollout/success_rate``, ...) are accepted too:
a column matches by its last ``/`` segment. Empty cells are skipped.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

from coral._sim import ConfigError
from coral.common.atomic import atomic_path

#: Panels: column -> (y label, scale to apply when values are fractions).
PANELS = {
    "ep_rew_mean": "mean episode return",
    "success_rate": "success rate (%)",
    "ep_len_mean": "mean episode length (steps)",
}

_ALIASES = {"global_step": ("global_step", "total_timesteps")}


@dataclass
class Curves:
    """The columns of one progress.csv, as aligned float lists (NaN where a
    row lacked the value)."""

    path: Path
    columns: dict[str, list[float]] = field(default_factory=dict)

    @property
    def steps(self) -> list[float]:
        return self.columns.get("global_step", [])


def _match(header: list[str], name: str) -> int | None:
    names = _ALIASES.get(name, (name,))
    for i, h in enumerate(header):
        if h.strip() in names or h.strip().rsplit("/", 1)[-1] in names:
            return i
    return None


def read_progress(path: str | Path) -> Curves:
    """Reads the used columns of a progress.csv; raises ConfigError naming
    the file and line of a non-numeric value."""
    p = Path(path)
    with open(p, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        return Curves(p)
    header = rows[0]
    cols = {name: _match(header, name) for name in ("global_step", "stage", *PANELS)}
    out = Curves(p)
    for name, i in cols.items():
        if i is None:
            continue
        vals: list[float] = []
        for lineno, row in enumerate(rows[1:], 2):
            cell = row[i].strip() if i < len(row) else ""
            if cell == "":
                vals.append(math.nan)
                continue
            try:
                vals.append(float(cell))
            except ValueError:
                raise ConfigError(f"{p}:{lineno}: column {header[i]!r}: {cell!r} is not a number") from None
        out.columns[name] = vals
    return out


def _stage_bands(steps: list[float], stages: list[float]) -> list[tuple[float, float, int]]:
    bands: list[tuple[float, float, int]] = []
    for x, s in zip(steps, stages):
        if math.isnan(x) or math.isnan(s):
            continue
        if bands and bands[-1][2] == int(s):
            bands[-1] = (bands[-1][0], x, int(s))
        else:
            if bands:
                bands[-1] = (bands[-1][0], x, bands[-1][2])
            bands.append((x, x, int(s)))
    return bands


def plot_curves(runs: list[tuple[str, Curves]], path: str | Path, title: str = "Learning curves") -> Path | None:
    """One PNG with a panel per metric present in any run, one line per run
    (``runs``: (label, curves)); stage bands from the first run with a stage
    column. Returns the path, or None when no run has a plottable column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [c for c in PANELS if any(c in cv.columns and cv.steps for _, cv in runs)]
    if not panels:
        return None
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.6 * len(panels) + 0.6), sharex=True, squeeze=False)
    band_src = next((cv for _, cv in runs if "stage" in cv.columns and cv.steps), None)
    shades = ["#f2f2f2", "#e2e2e2"]
    for ax, col in zip(axes[:, 0], panels):
        if band_src is not None:
            for a, b, s in _stage_bands(band_src.steps, band_src.columns["stage"]):
                ax.axvspan(a, b, color=shades[s % 2], zorder=0, lw=0)
                if col == panels[0]:
                    ax.text((a + b) / 2, 1.0, f"stage {s}", transform=ax.get_xaxis_transform(), ha="center",
                            va="bottom", fontsize=8, color="#555555")
        for label, cv in runs:
            if col not in cv.columns or not cv.steps:
                continue
            pts = [(x, y) for x, y in zip(cv.steps, cv.columns[col]) if not (math.isnan(x) or math.isnan(y))]
            if not pts:
                continue
            xs, ys = zip(*pts)
            if col == "success_rate" and max(ys) <= 1.0:
                ys = tuple(100.0 * y for y in ys)
            ax.plot(xs, ys, label=label, lw=1.4)
        ax.set_ylabel(PANELS[col], fontsize=9)
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("global step")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if labels:
        axes[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(title, fontsize=11, y=0.995)
    fig.tight_layout()
    dest = Path(path)
    with atomic_path(dest, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return dest
