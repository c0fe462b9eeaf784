"""`coral report`: the paper's tables, with our numbers, from training run
and evaluation directories.

Inputs
------
*Run directory* ``RUN`` (written by training)::

    RUN/run.json        {"system": "coral" | "e2e_ppo" | "curla_ppo", "seed": int,
                         "map": str, "total_steps": int, "reward_schedule": bool,
                         "distance_schedule": bool, "lidar_bins": int, "config": str}
    RUN/stage_evals/stage{k}_{mid|end}.jsonl
                        during-training evaluations at stage k (mid-stage and
                        end of stage): one result dict per line, the keys of
                        coral.evaluation.protocol.evaluate's results plus "stage" (int),
                        "when" ("mid" | "end") and "global_step" (int)
    RUN/progress.csv    learning curves (see coral.evaluation.curves)

*Evaluation directory* ``EVAL``: what ``coral eval`` writes (summary.json;
see coral.evaluation.runs), optionally with the run's ``run.json`` inside (``coral
eval --model RUN`` copies it).

*Association*: ``RUN:EVAL`` names the run an evaluation belongs to
explicitly; a bare ``EVAL`` uses its own ``run.json`` if it has one.

Tables (each as .md, .csv and .json in the output directory)
-------------------------------------------------------------
* ``per_stage``: system x stage, from the runs' stage_evals (mid + end
  pooled: 20 episodes per cell at 10 + 10);
* ``cross_town``: policy x map, from evaluation directories;
* ``factorial``: reward x distance schedule (``--factorial``), P_succ and
  P_comp, Fisher's exact p of P_succ against the full configuration;
* ``lidar``: LiDAR bins (``--lidar``), P_succ, P_coll, e_lat, Fisher's
  exact p against 64 bins.

Runs whose run.json agree on everything but ``seed`` are one configuration;
with several seeds a cell shows the mean over seeds with its 95 %
t-interval (``mean ± half-width``), Fisher's test then pools the seeds'
episodes. ``report.md`` collects every table and the learning-curve PNGs
(``curves/``).
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from coral.systems import REGISTRY
from coral._sim import ConfigError
from coral.common.atomic import write_text
from coral.evaluation.runs import RUN_FILE, SUMMARY_FILE, metric_columns, read_jsonl
from coral.evaluation.metrics import COLUMNS, MeanCI, fisher_exact_p, mean_ci, summarize
from coral.evaluation.stage_evals import STAGE_EVALS
from coral.evaluation.tables import Column, Table, format_p

#: Display names of the systems (run.json "system").
#: Row labels of the registered systems.
SYSTEMS = {name: s.display_name for name, s in REGISTRY.items()}

#: run.json fields and their types.
RUN_FIELDS: dict[str, type] = {
    "system": str, "seed": int, "map": str, "total_steps": int, "reward_schedule": bool,
    "distance_schedule": bool, "lidar_bins": int, "config": str,
}

PROGRESS = "progress.csv"


# -- inputs ----------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """A training run directory and its run.json."""

    path: Path
    info: dict[str, Any]

    @property
    def config_key(self) -> tuple[Any, ...]:
        """Everything but the seed: runs with equal keys are seeds of one
        configuration."""
        return tuple((k, self.info[k]) for k in sorted(RUN_FIELDS) if k != "seed")

    @property
    def seed(self) -> int:
        return int(self.info["seed"])


def read_run_json(path: Path) -> dict[str, Any]:
    """run.json, checked field by field."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: not found") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(info, dict):
        raise ConfigError(f"{path}: expected a JSON object")
    for k, t in RUN_FIELDS.items():
        if k not in info:
            raise ConfigError(f"{path}: missing {k!r}")
        v = info[k]
        if (t is int and isinstance(v, bool)) or not isinstance(v, t):
            raise ConfigError(f"{path}: {k} = {v!r} is not a{'n' if t is int else ''} {t.__name__}")
    return info


def read_run(path: str | Path) -> Run:
    p = Path(path)
    return Run(p, read_run_json(p / RUN_FILE))


@dataclass(frozen=True)
class Evaluation:
    """An evaluation directory (summary.json), with the run it belongs to."""

    path: Path
    summary: dict[str, Any]
    run: Run | None

    def single_map(self) -> dict[str, Any]:
        maps = self.summary["maps"]
        if len(maps) != 1:
            raise ConfigError(f"{self.path}: an ablation entry must evaluate one map, this one has "
                              f"{', '.join(m['map'] for m in maps)}")
        return dict(maps[0])


def read_eval(path: str | Path, run: Run | None = None) -> Evaluation:
    p = Path(path)
    f = p / SUMMARY_FILE
    try:
        summary = json.loads(f.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{f}: not found (not an evaluation directory; run `coral eval --out {p}`)") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{f}: not JSON ({e.msg})") from None
    if not isinstance(summary.get("maps"), list):
        raise ConfigError(f"{f}: no 'maps' list")
    for i, m in enumerate(summary["maps"]):
        for k in ("map", "metrics"):
            if k not in m:
                raise ConfigError(f"{f}: maps[{i}] lacks {k!r}")
    if run is None and (p / RUN_FILE).is_file():
        run = Run(p, read_run_json(p / RUN_FILE))
    return Evaluation(p, summary, run)


def parse_source(s: str) -> Run | Evaluation:
    """``RUN``, ``EVAL`` or ``RUN:EVAL``."""
    p = Path(s)
    if p.is_dir():
        if (p / SUMMARY_FILE).is_file():
            return read_eval(p)
        if (p / RUN_FILE).is_file():
            return read_run(p)
        raise ConfigError(f"{s}: neither a run directory ({RUN_FILE}) nor an evaluation directory ({SUMMARY_FILE})")
    for m in re.finditer(":", s):
        a, b = s[: m.start()], s[m.end():]
        if Path(a).is_dir() and Path(b).is_dir():
            return read_eval(b, read_run(a))
    raise ConfigError(f"{s}: not a directory, nor RUN:EVAL with two existing directories")


def read_stage_evals(run: Run) -> dict[int, list[dict[str, Any]]]:
    """Results of the run's during-training stage evaluations by stage
    (mid and end pooled); every line is checked against its file name."""
    d = run.path / STAGE_EVALS
    out: dict[int, list[dict[str, Any]]] = {}
    if not d.is_dir():
        return out
    pat = re.compile(r"^stage(\d+)_(mid|end)\.jsonl$")
    for f in sorted(d.iterdir()):
        m = pat.match(f.name)
        if not m:
            continue
        k, when = int(m.group(1)), m.group(2)
        rows = read_jsonl(f)
        for lineno, r in enumerate(rows, 1):
            if "stage" in r and r["stage"] != k:
                raise ConfigError(f"{f}:{lineno}: stage {r['stage']!r} in a stage-{k} file")
            if "when" in r and r["when"] != when:
                raise ConfigError(f"{f}:{lineno}: when {r['when']!r} in a {when!r} file")
        try:
            summarize(rows)
        except ValueError as e:
            raise ConfigError(f"{f}: {e}") from None
        out.setdefault(k, []).extend(rows)
    return out


# -- grouping ----------------------------------------------------------------------


def run_label(info: dict[str, Any], differs: set[str] | None = None) -> str:
    """Display name of a configuration: the system, qualified by the run.json
    fields that tell it from the others (``differs``)."""
    name = SYSTEMS.get(info["system"], info["system"])
    d = differs if differs is not None else set()
    quals = []
    if "reward_schedule" in d or "distance_schedule" in d:
        r, dist = info["reward_schedule"], info["distance_schedule"]
        quals.append({(True, True): "full schedule", (False, True): "distance only", (True, False): "reward only",
                      (False, False): "no curriculum"}[(r, dist)])
    if "lidar_bins" in d:
        quals.append(f"{info['lidar_bins']} bins" if info["lidar_bins"] else "no LiDAR")
    if "total_steps" in d:
        quals.append(f"{info['total_steps']:,} steps")
    if "map" in d:
        quals.append(info["map"])
    if "config" in d:
        quals.append(Path(info["config"]).stem)
    return f"{name} ({', '.join(quals)})" if quals else name


def _group_runs(runs: Sequence[Run], check_seeds: bool = True) -> list[tuple[str, list[Run]]]:
    """Runs grouped by configuration (first-seen order), with labels; two
    runs of one configuration and seed are an error when ``check_seeds``."""
    groups: dict[tuple[Any, ...], list[Run]] = {}
    for r in runs:
        groups.setdefault(r.config_key, []).append(r)
    firsts = [g[0].info for g in groups.values()]
    out = []
    for g in groups.values():
        info = g[0].info
        same_system = [f for f in firsts if f["system"] == info["system"]]
        differs = {k for k in RUN_FIELDS if k not in ("seed", "system") and len({json.dumps(f[k]) for f in same_system}) > 1}
        seeds = [r.seed for r in g]
        dup = sorted({s for s in seeds if seeds.count(s) > 1})
        if dup and check_seeds:
            raise ConfigError(f"runs {', '.join(str(r.path) for r in g if r.seed in dup)} share configuration and "
                              f"seed {dup[0]}")
        out.append((run_label(info, differs), sorted(g, key=lambda r: r.seed)))
    return out


def _cell(values: Sequence[float | None]) -> float | MeanCI | None:
    """One value as is; several (seeds) as mean and 95 % CI."""
    if len(values) == 1:
        return values[0]
    return mean_ci(values)


def _metric_cells(summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Table cells of one configuration from its per-seed summaries."""
    row: dict[str, Any] = {}
    for k in (*COLUMNS, "red_encounters", "red_violations", "stuck", "timeout"):
        row[k] = _cell([s[k] for s in summaries])
    e, v = row["red_encounters"], row["red_violations"]
    if isinstance(e, MeanCI) and isinstance(v, MeanCI):
        row["red_ev"] = f"{e.mean:.1f}/{v.mean:.1f}" if e.mean is not None and v.mean is not None else None
    else:
        row["red_ev"] = f"{e}/{v}"
    row["episodes"] = sum(int(s["episodes"]) for s in summaries)
    row["successes"] = sum(int(s["successes"]) for s in summaries)
    row["seeds"] = len(summaries)
    return row


_SEED_NOTE = ("With several seeds per configuration a cell gives the mean over seeds ± the half-width of its 95 % "
              "t-interval (red lights: mean encounters/violations per seed); Episodes counts all seeds' episodes.")


# -- tables ---------------------------------------------------------------------------


def per_stage_table(runs: Sequence[Run], config: str | Path | None = None) -> Table | None:
    """The paper's per-stage comparison from the runs' stage evaluations."""
    from coral.evaluation.protocol import load_stages

    try:
        ranges = {k: (s["d_min_m"], s["d_max_m"]) for k, s in enumerate(load_stages(config))}
    except ConfigError:
        ranges = {}
    rows = []
    multi = False
    for label, group in _group_runs(runs):
        by_run = [read_stage_evals(r) for r in group]
        stages = sorted({k for b in by_run for k in b})
        for k in stages:
            sums = [summarize(b[k]) for b in by_run if k in b]
            multi |= len(sums) > 1
            lo_hi = ranges.get(k)
            stage = f"{k} ({lo_hi[0]:g}–{lo_hi[1]:g} m)" if lo_hi else str(k)
            rows.append({"system": label, "stage": stage, "stage_k": k, **_metric_cells(sums)})
    if not rows:
        return None
    cols = [Column("system", "Method", align="left"), Column("stage", "Stage (route distance)", align="left"),
            Column("stage_k", "stage", markdown=False)]
    cols += [c for c in metric_columns(with_comp=False, with_counts=False)]
    cols += [Column("episodes", "Episodes"), Column("successes", "successes", markdown=False)]
    if multi:
        cols.append(Column("seeds", "Seeds"))
    notes = ["Each cell pools the episodes recorded during training at that stage (10 at its midpoint, 10 after "
             "its completion: RUN/stage_evals/stage{k}_{mid,end}.jsonl). P_off uses the stage's own off-route "
             "criterion, so it compares methods within a stage, not stages with each other."]
    if multi:
        notes.append(_SEED_NOTE)
    towns = ", ".join(sorted({str(r.info["map"]) for r in runs}))
    return Table("per_stage", f"Per-stage comparison in the training town ({towns})", cols, rows, notes)


def _eval_groups(evals: Sequence[Evaluation]) -> list[tuple[str, list[Evaluation]]]:
    """Evaluations grouped by their runs' configuration; evaluations without
    a run stand alone, labelled by policy."""
    with_run = [e for e in evals if e.run is not None]
    groups: list[tuple[str, list[Evaluation]]] = []
    run_groups = _group_runs([e.run for e in with_run if e.run is not None], check_seeds=False)
    for label, rs in run_groups:
        members = [e for e in with_run if e.run is not None and e.run.config_key == rs[0].config_key]
        groups.append((label, members))
    for e in evals:
        if e.run is None:
            groups.append((str(e.summary.get("policy", e.path.name)), [e]))
    names = [g[0] for g in groups]
    out = []
    for label, members in groups:
        if names.count(label) > 1:
            label = f"{label} [{members[0].path.name}]"
        out.append((label, members))
    return out


def cross_town_table(evals: Sequence[Evaluation]) -> Table | None:
    """The paper's generalization table: one row per policy and map."""
    if not evals:
        return None
    groups = _eval_groups(evals)
    rows = []
    multi = False
    for label, members in groups:
        maps: dict[str, list[dict[str, Any]]] = {}
        seen: dict[tuple[str, int], Path] = {}
        for e in members:
            for m in e.summary["maps"]:
                if e.run is not None:
                    first = seen.setdefault((m["map"], e.run.seed), e.path)
                    if first != e.path:
                        raise ConfigError(f"{first} and {e.path}: both evaluate {label} seed {e.run.seed} on "
                                          f"{m['map']}; pass one of them")
                maps.setdefault(m["map"], []).append(m["metrics"])
        for name, sums in maps.items():
            multi |= len(sums) > 1
            rows.append({"policy": label, "map": name, **_metric_cells(sums)})
    cols = ([Column("policy", "Policy", align="left")] if len(groups) > 1 else []) + [Column("map", "Town", align="left")]
    cols += metric_columns(with_comp=True, with_counts=False)
    cols += [Column("stuck", "Stuck"), Column("timeout", "Timeout"), Column("episodes", "Episodes"),
             Column("successes", "successes", markdown=False)]
    if multi:
        cols.append(Column("seeds", "Seeds"))
    stages = sorted({str(e.summary.get("stage")) for e in evals})
    notes = [f"Every mission at the stage-{'/'.join(stages)} setting; rates in %, e_lat in m, red lights as "
             "encounters/violations. Sources: " + ", ".join(str(e.path) for e in evals) + "."]
    if len(groups) == 1:
        notes.insert(0, f"Policy: {groups[0][0]}.")
    if multi:
        notes.append(_SEED_NOTE)
    return Table("cross_town", "Transfer across towns", cols, rows, notes)


def _list_note(entries: Sequence[tuple[Evaluation, dict[str, Any]]]) -> list[str]:
    shas = {m.get("list_sha256") for _, m in entries}
    if len(shas) > 1:
        return ["WARNING: these evaluations did not replay one episode list (their list_sha256 differ), so the "
                "rows also differ in their routes."]
    return []


def _ablation_rows(entries: Sequence[Evaluation], key: Callable[[Run], Any]) -> dict[Any, list[Evaluation]]:
    cells: dict[Any, list[Evaluation]] = {}
    for e in entries:
        if e.run is None:
            raise ConfigError(f"{e.path}: an ablation entry needs its run: pass RUN:EVAL or put the run's "
                              f"{RUN_FILE} into {e.path}")
        cells.setdefault(key(e.run), []).append(e)
    for k, es in cells.items():
        seeds = [e.run.seed for e in es if e.run is not None]
        if len(set(seeds)) < len(seeds):
            raise ConfigError(f"{', '.join(str(e.path) for e in es)}: several evaluations of one configuration "
                              f"and seed")
    return cells


def _others_differ(entries: Sequence[Evaluation], fields: Sequence[str]) -> list[str]:
    out = []
    for f in fields:
        vals = {json.dumps(e.run.info[f]) for e in entries if e.run is not None}
        if len(vals) > 1:
            out.append(f"{f} ({', '.join(sorted(vals))})")
    return [f"WARNING: the runs also differ in {', '.join(out)}."] if out else []


def _fisher_cell(succ: int, n: int, ref: tuple[int, int] | None, is_ref: bool) -> str | float | None:
    if is_ref:
        return "ref."
    if ref is None or n == 0 or ref[1] == 0:
        return None
    return fisher_exact_p(succ, n, ref[0], ref[1])


def factorial_table(entries: Sequence[Evaluation]) -> Table | None:
    """The factorial ablation of the reward and distance schedules."""
    if not entries:
        return None
    cells = _ablation_rows(entries, lambda r: (bool(r.info["reward_schedule"]), bool(r.info["distance_schedule"])))
    order = [((True, True), "Full (CORAL)"), ((False, True), "Distance only"), ((True, False), "Reward only"),
             ((False, False), "No curriculum")]
    pooled = {k: _pooled(es) for k, es in cells.items()}
    ref = pooled.get((True, True))
    rows = []
    multi = False
    for key, name in order:
        if key not in cells:
            continue
        sums = [e.single_map()["metrics"] for e in sorted(cells[key], key=lambda e: e.run.seed if e.run else 0)]
        multi |= len(sums) > 1
        s, n = pooled[key]
        rows.append({"configuration": name, "reward": key[0], "distance": key[1],
                     "success_pct": _cell([m["success_pct"] for m in sums]),
                     "route_completion_pct": _cell([m["route_completion_pct"] for m in sums]),
                     "collision_pct": _cell([m["collision_pct"] for m in sums]),
                     "p_fisher": _fisher_cell(s, n, ref, key == (True, True)),
                     "successes": s, "episodes": n, "seeds": len(sums)})
    cols = [Column("configuration", "Configuration", align="left"), Column("reward", "Reward", align="left"),
            Column("distance", "Distance", align="left"), Column("success_pct", "P_succ (%)", 1),
            Column("route_completion_pct", "P_comp (%)", 2), Column("collision_pct", "P_coll (%)", 1, markdown=False),
            Column("p_fisher", "p (vs Full)", 2, fmt=format_p), Column("episodes", "Episodes"),
            Column("successes", "successes", markdown=False)]
    if multi:
        cols.append(Column("seeds", "Seeds"))
    pairs = [(e, e.single_map()) for es in cells.values() for e in es]
    notes = ["✓: the schedule advances through the curriculum stages; –: held at its Stage-4 setting. Final "
             "checkpoints on one replayed list (" + ", ".join(sorted({m['map'] for _, m in pairs})) + "). "
             "p: two-sided Fisher's exact test of the success counts against the full configuration"
             + (" (episodes of all seeds pooled)." if multi else ".")]
    notes += _list_note(pairs) + _others_differ(entries, ["system", "lidar_bins", "total_steps", "map", "config"])
    if multi:
        notes.append(_SEED_NOTE)
    return Table("factorial", "Factorial ablation of the training schedule", cols, rows, notes)


def _pooled(es: Sequence[Evaluation]) -> tuple[int, int]:
    ms = [e.single_map()["metrics"] for e in es]
    return sum(int(m["successes"]) for m in ms), sum(int(m["episodes"]) for m in ms)


def lidar_table(entries: Sequence[Evaluation]) -> Table | None:
    """The LiDAR ablation: bins, angular resolution, observation size."""
    if not entries:
        return None
    cells = _ablation_rows(entries, lambda r: int(r.info["lidar_bins"]))
    pooled = {k: _pooled(es) for k, es in cells.items()}
    ref = pooled.get(64)
    rows = []
    multi = False
    for bins in sorted(cells):
        sums = [e.single_map()["metrics"] for e in sorted(cells[bins], key=lambda e: e.run.seed if e.run else 0)]
        multi |= len(sums) > 1
        s, n = pooled[bins]
        rows.append({"bins": str(bins) if bins else "None", "n_bins": bins,
                     "ang_res": f"{180.0 / bins:.1f}°" if bins else None,
                     "ang_res_deg": 180.0 / bins if bins else None, "obs_dim": 35 + bins,
                     "success_pct": _cell([m["success_pct"] for m in sums]),
                     "collision_pct": _cell([m["collision_pct"] for m in sums]),
                     "mean_lateral_m": _cell([m["mean_lateral_m"] for m in sums]),
                     "p_fisher": _fisher_cell(s, n, ref, bins == 64),
                     "successes": s, "episodes": n, "seeds": len(sums)})
    cols = [Column("bins", "Bins", data=False), Column("n_bins", "bins", markdown=False),
            Column("ang_res", "Ang. Res.", data=False), Column("ang_res_deg", "ang_res_deg", markdown=False),
            Column("obs_dim", "Obs. Dim."), Column("success_pct", "P_succ (%)", 1),
            Column("collision_pct", "P_coll (%)", 1), Column("mean_lateral_m", "e_lat (m)", 2),
            Column("p_fisher", "p (vs 64)", 2, fmt=format_p), Column("episodes", "Episodes"),
            Column("successes", "successes", markdown=False)]
    if multi:
        cols.append(Column("seeds", "Seeds"))
    pairs = [(e, e.single_map()) for es in cells.values() for e in es]
    notes = ["Bins over the 180° forward field of view (None: no LiDAR stream, 35 observation dimensions). Final "
             "checkpoints on one replayed list. p: two-sided Fisher's exact test of the success counts against "
             "64 bins" + (" (episodes of all seeds pooled)." if multi else ".")]
    notes += _list_note(pairs) + _others_differ(entries, ["system", "reward_schedule", "distance_schedule",
                                                          "total_steps", "map", "config"])
    if multi:
        notes.append(_SEED_NOTE)
    return Table("lidar", "Ablation of the LiDAR observation", cols, rows, notes)


# -- the report ----------------------------------------------------------------------------


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "run"


def learning_curves(runs: Sequence[Run], out: Path) -> list[Path]:
    """curves/<run>.png per run with a progress.csv, and curves/all.png."""
    from coral.evaluation.curves import plot_curves, read_progress

    have = [(r, read_progress(r.path / PROGRESS)) for r in runs if (r.path / PROGRESS).is_file()]
    written = []
    labels = {id(r): f"{run_label(r.info)} seed {r.seed}" for r, _ in have}
    for r, cv in have:
        if not cv.steps:
            print(f"coral report: {r.path / PROGRESS}: no global_step column, skipped", file=sys.stderr)
            continue
        p = plot_curves([(labels[id(r)], cv)], out / "curves" / f"{_safe(r.path.name)}.png",
                        title=f"{labels[id(r)]} ({r.path.name})")
        if p is not None:
            written.append(p)
    if len(written) > 1:
        p = plot_curves([(labels[id(r)], cv) for r, cv in have if cv.steps], out / "curves" / "all.png")
        if p is not None:
            written.append(p)
    return written


def build_report(sources: Sequence[str], out: str | Path, *, factorial: Sequence[str] = (),
                 lidar: Sequence[str] = (), config: str | Path | None = None) -> list[Path]:
    """Writes every table the inputs allow into ``out`` (see the module
    docstring) and returns the written paths."""
    out = Path(out)
    runs: list[Run] = []
    evals: list[Evaluation] = []
    for s in sources:
        x = parse_source(s)
        if isinstance(x, Run):
            runs.append(x)
        else:
            evals.append(x)
    fac = [_as_eval(s, "--factorial") for s in factorial]
    lid = [_as_eval(s, "--lidar") for s in lidar]
    tables = [t for t in (per_stage_table(runs, config), cross_town_table(evals), factorial_table(fac),
                          lidar_table(lid)) if t is not None]
    curve_runs = runs + [e.run for e in (*fac, *lid) if e.run is not None and e.run.path != e.path]
    if not tables and not any((r.path / PROGRESS).is_file() for r in curve_runs):
        raise ConfigError("nothing to report: no stage evaluations, evaluation directories or progress.csv in "
                          + (", ".join([*sources, *factorial, *lidar]) or "(no sources)"))
    written: list[Path] = []
    for t in tables:
        written += t.write(out)
    unique_runs = list({r.path.resolve(): r for r in curve_runs}.values())
    curves = learning_curves(unique_runs, out)
    written += curves
    md = ["# CORAL report", ""]
    md += [t.to_markdown("##") for t in tables]
    if curves:
        md += ["## Learning curves", ""] + [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in curves] + [""]
    report = out / "report.md"
    write_text(report, "\n".join(md))
    written.append(report)
    return written


def _as_eval(s: str, flag: str) -> Evaluation:
    x = parse_source(s)
    if isinstance(x, Run):
        raise ConfigError(f"{flag} {s}: a run directory; pass RUN:EVAL (the run and its evaluation directory)")
    return x
