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
* ``cross_town_per_seed``: P_succ per seed and map of every configuration
  with several seeds, with the red lights it ran over all maps;
* ``cross_town_route_kinds``: P_succ per route kind (straight / one turn /
  two+ turns, :mod:`coral.evaluation.route_kinds`) per policy and map, when
  the summaries carry the split (``coral eval`` writes it);
* ``factorial``: reward x distance schedule (``--factorial``), P_succ and
  P_comp, the exact McNemar p of each seed against the full configuration's
  same seed on the shared list (and pooled over seeds), and the paper's
  Fisher exact p on episodes pooled over seeds;
* ``lidar``: LiDAR bins (``--lidar``), P_succ, P_coll, e_lat, McNemar and
  Fisher p against 64 bins.

Every success rate has its 95 % Wilson interval (over the cell's episodes,
seeds pooled). Runs whose run.json agree on everything but ``seed`` are one
configuration; with several seeds a cell shows the mean over seeds with its
95 % t-interval (``mean ± half-width``) and the interquartile mean of the
per-seed P_succ (:mod:`coral.evaluation.stats`). Evaluations of the built-in
policies (autopilot, random, constant THROTTLE) with no run are reference
rows: last in the cross-town table, and in the ablation tables (given with
--factorial / --lidar, or as sources replaying the ablation's list).
``report.md`` collects every table and the learning-curve PNGs
(``curves/``).
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from coral.systems import REGISTRY
from coral._sim import ConfigError
from coral.common.atomic import write_text
from coral.evaluation.runs import RUN_FILE, SUMMARY_FILE, metric_columns, read_jsonl
from coral.evaluation.metrics import COLUMNS, MeanCI, fisher_exact_p, mean_ci, summarize
from coral.evaluation.route_kinds import ROUTE_KIND_LABELS, ROUTE_KINDS
from coral.evaluation.stats import (Paired, PairingError, bootstrap_ci, mcnemar_exact_p, pair_results,
                                    pooled_mcnemar_p, wilson_interval)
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
#: config.json keys that say how a run was executed, not what it trained,
#: and those that run.json's fields already name: never a difference
#: between configurations.
_NOT_SETTINGS = frozenset({"train.sim_threads", "train.checkpoint_every_steps", "train.stage_eval_episodes",
                           "train.stage_eval_min_steps", "curriculum.reward_schedule",
                           "curriculum.distance_schedule", "train.lidar_bins", "train.total_steps",
                           # Where the config was read from, not what it holds
                           # (run.json's config already names the file).
                           "source"})


def _flat_settings(d: Any, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat_settings(v, key + "."))
        elif key not in _NOT_SETTINGS:
            out[key] = json.dumps(v, sort_keys=True)
    return out


# -- inputs ----------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """A training run directory and its run.json."""

    path: Path
    info: dict[str, Any]
    #: config.json flattened to dotted keys (JSON-encoded values), without
    #: the keys of :data:`_NOT_SETTINGS`; empty for a run without one.
    settings: dict[str, str] = field(default_factory=dict, compare=False)

    @property
    def config_key(self) -> tuple[Any, ...]:
        """Everything but the seed: runs with equal keys are seeds of one
        configuration. The config file counts by its name: seeds trained
        from two checkouts name the same file by two paths (what the file
        held is compared key by key, :func:`_setting_keys`)."""
        return tuple((k, Path(str(self.info[k])).name if k == "config" else self.info[k])
                     for k in sorted(RUN_FIELDS) if k != "seed")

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
    settings: dict[str, str] = {}
    cfg = p / "config.json"
    if cfg.is_file():
        try:
            settings = _flat_settings(json.loads(cfg.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, AttributeError):
            raise ConfigError(f"{cfg}: not a JSON object of config tables") from None
    return Run(p, read_run_json(p / RUN_FILE), settings)


def _setting_keys(runs: Sequence[Run]) -> list[str]:
    """The config.json keys, held by every run, whose values differ between
    runs: what tells configurations apart besides run.json's fields (e.g.
    a study arm's ``set`` of PPO keys). Keys that only some runs have
    (written by newer code) are left out, so seeds recorded by two versions
    stay one configuration."""
    if not runs or any(not r.settings for r in runs):
        return []
    common = set.intersection(*(set(r.settings) for r in runs))
    return sorted(k for k in common if len({r.settings[k] for r in runs}) > 1)


def _group_key(r: Run, keys: Sequence[str]) -> tuple[Any, ...]:
    return r.config_key + tuple((k, r.settings[k]) for k in keys)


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

    @property
    def policy(self) -> str:
        return str(self.summary.get("policy", self.path.name))

    @property
    def builtin(self) -> bool:
        """A built-in reference policy (autopilot, random, constant THROTTLE)
        evaluated with no training run."""
        return self.run is None and (self.policy in ("autopilot", "random") or self.policy.startswith("constant"))

    def results(self, entry: dict[str, Any]) -> list[dict[str, Any]] | None:
        """The per-episode results of one map entry (its ``results_file``),
        None when the directory does not hold them."""
        f = entry.get("results_file")
        if not f or not (self.path / f).is_file():
            return None
        return read_jsonl(self.path / f)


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


def run_label(info: dict[str, Any], differs: set[str] | None = None, settings: dict[str, str] | None = None) -> str:
    """Display name of a configuration: the system, qualified by the run.json
    fields that tell it from the others (``differs``) and by the config
    keys that do (``"setting:KEY"`` in ``differs``, values from ``settings``)."""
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
    for k in sorted(x for x in d if x.startswith("setting:")):
        key = k.partition(":")[2]
        value = json.loads((settings or {}).get(key, "null"))
        quals.append(f"{key}={value}")
    return f"{name} ({', '.join(quals)})" if quals else name


def _group_runs(runs: Sequence[Run], check_seeds: bool = True) -> list[tuple[str, list[Run]]]:
    """Runs grouped by configuration (first-seen order), with labels; two
    runs of one configuration and seed are an error when ``check_seeds``."""
    keys = _setting_keys(runs)
    groups: dict[tuple[Any, ...], list[Run]] = {}
    for r in runs:
        groups.setdefault(_group_key(r, keys), []).append(r)
    firsts = [g[0] for g in groups.values()]
    out = []
    for g in groups.values():
        info = g[0].info
        same_system = [f for f in firsts if f.info["system"] == info["system"]]
        differs = {k for k in RUN_FIELDS if k not in ("seed", "system")
                   and len({json.dumps(f.info[k]) for f in same_system}) > 1}
        # A config key qualifies the label where runs of this config file
        # differ in it (a --set, a study arm's `set`); between two config
        # files the file's name says it, and the keys would only repeat it.
        stem = Path(str(info.get("config"))).stem
        same_file = [f for f in same_system if Path(str(f.info.get("config"))).stem == stem]
        differs |= {f"setting:{k}" for k in keys if len({f.settings[k] for f in same_file}) > 1}
        seeds = [r.seed for r in g]
        dup = sorted({s for s in seeds if seeds.count(s) > 1})
        if dup and check_seeds:
            raise ConfigError(f"runs {', '.join(str(r.path) for r in g if r.seed in dup)} share configuration and "
                              f"seed {dup[0]}")
        out.append((run_label(info, differs, g[0].settings), sorted(g, key=lambda r: r.seed)))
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
    row.update(_success_stats(row["successes"], row["episodes"], [s["success_pct"] for s in summaries]))
    return row


def _success_stats(successes: int, episodes: int, per_seed: Sequence[float | None]) -> dict[str, Any]:
    """Wilson interval of the pooled success count, IQM of the per-seed
    success rates (None for one seed)."""
    w = wilson_interval(successes, episodes).pct()
    out = {"success_wilson": f"{w[0]:.1f}–{w[1]:.1f}" if w else None,
           "success_wilson_low": w[0] if w else None, "success_wilson_high": w[1] if w else None,
           "success_iqm": None, "success_iqm_ci": None, "success_iqm_low": None, "success_iqm_high": None}
    if len(per_seed) > 1:
        b = bootstrap_ci(per_seed, statistic="iqm")
        out.update(success_iqm=b.estimate, success_iqm_low=b.low, success_iqm_high=b.high,
                   success_iqm_ci=f"{b.low:.1f}–{b.high:.1f}" if b.low is not None and b.high is not None else None)
    return out


def _wilson_columns() -> list[Column]:
    return [Column("success_wilson", "P_succ 95 % CI (Wilson)", data=False),
            Column("success_wilson_low", "success_wilson_low", markdown=False),
            Column("success_wilson_high", "success_wilson_high", markdown=False)]


def _iqm_columns() -> list[Column]:
    return [Column("success_iqm", "P_succ IQM", 1), Column("success_iqm_ci", "IQM 95 % CI (bootstrap)", data=False),
            Column("success_iqm_low", "success_iqm_low", markdown=False),
            Column("success_iqm_high", "success_iqm_high", markdown=False)]


_SEED_NOTE = ("With several seeds per configuration a cell gives the mean over seeds ± the half-width of its 95 % "
              "t-interval (Student t, n−1 degrees of freedom, over the per-seed values; kept rather than a "
              "percentile bootstrap, which cannot reach beyond the observed values and under-covers at 3–5 seeds); "
              "red lights: mean encounters/violations per seed; Episodes counts all seeds' episodes. P_succ IQM: "
              "interquartile mean of the per-seed P_succ (Agarwal et al. 2021), the middle 50 % with fractional "
              "weights at the quartiles (3 seeds: (x₁ + 4x₂ + x₃)/6; 4 seeds: (x₂ + x₃)/2), with its 95 % "
              "percentile-bootstrap interval over the seeds (10,000 resamples, as rliable reports it; it "
              "cannot reach beyond the seeds' own range).")

_WILSON_NOTE = ("P_succ 95 % CI (Wilson): Wilson score interval of the cell's successes over its episodes (%); with "
                "several seeds the episodes are pooled, so it reflects episode sampling only, not how much the "
                "seeds differ (that is the ± interval).")


# -- tables ---------------------------------------------------------------------------


def per_stage_table(runs: Sequence[Run], config: str | Path | None = None,
                    references: Sequence[Evaluation] = ()) -> Table | None:
    """The paper's per-stage comparison from the runs' stage evaluations,
    with the reference policies' evaluations at each stage's setting
    (``references``: run-less evaluations of one map, each at one stage)."""
    from coral.evaluation.protocol import load_stages

    try:
        ranges = {k: (s["d_min_m"], s["d_max_m"]) for k, s in enumerate(load_stages(config))}
    except ConfigError:
        ranges = {}

    def stage_label(k: int) -> str:
        lo_hi = ranges.get(k)
        return f"{k} ({lo_hi[0]:g}–{lo_hi[1]:g} m)" if lo_hi else str(k)

    rows = []
    multi = False
    for label, group in _group_runs(runs):
        by_run = [read_stage_evals(r) for r in group]
        stages = sorted({k for b in by_run for k in b})
        for k in stages:
            sums = [summarize(b[k]) for b in by_run if k in b]
            multi |= len(sums) > 1
            rows.append({"system": label, "stage": stage_label(k), "stage_k": k, **_metric_cells(sums)})
    if not rows:
        return None
    for e in references:  # in the order given: the study's, policy by policy
        k = int(e.summary["stage"])
        rows.append({"system": e.policy, "stage": stage_label(k), "stage_k": k,
                     **_metric_cells([m["metrics"] for m in e.summary["maps"]])})
    cols = [Column("system", "Method", align="left"), Column("stage", "Stage (route distance)", align="left"),
            Column("stage_k", "stage", markdown=False)]
    cols += [c for c in metric_columns(with_comp=False, with_counts=False)]
    cols += [Column("episodes", "Episodes"), Column("successes", "successes", markdown=False)]
    cols += _wilson_columns()
    if multi:
        cols += [Column("seeds", "Seeds"), *_iqm_columns()]
    notes = ["Each cell pools the episodes recorded during training at that stage (10 at its midpoint, 10 after "
             "its completion: RUN/stage_evals/stage{k}_{mid,end}.jsonl). P_off uses the stage's own off-route "
             "criterion, so it compares methods within a stage, not stages with each other."]
    if references:
        names = ", ".join(dict.fromkeys(e.policy for e in references))
        notes.append(_REFERENCE_NOTE.format(names=names) + " Their rows: a list of their own at each stage's "
                     "setting in the training town (" + ", ".join(str(e.path) for e in references) + ").")
    notes.append(_WILSON_NOTE)
    if multi:
        notes.append(_SEED_NOTE)
    towns = ", ".join(sorted({str(r.info["map"]) for r in runs}))
    return Table("per_stage", f"Per-stage comparison in the training town ({towns})", cols, rows, notes)


def _eval_groups(evals: Sequence[Evaluation]) -> list[tuple[str, list[Evaluation]]]:
    """Evaluations grouped by their runs' configuration; evaluations without
    a run stand alone, labelled by policy."""
    with_run = [e for e in evals if e.run is not None]
    groups: list[tuple[str, list[Evaluation]]] = []
    all_runs = [e.run for e in with_run if e.run is not None]
    keys = _setting_keys(all_runs)
    run_groups = _group_runs(all_runs, check_seeds=False)
    for label, rs in run_groups:
        members = [e for e in with_run if e.run is not None and _group_key(e.run, keys) == _group_key(rs[0], keys)]
        groups.append((label, members))
    # Reference rows (built-in policies) last.
    for e in sorted((e for e in evals if e.run is None), key=lambda e: e.builtin):
        groups.append((e.policy, [e]))
    names = [g[0] for g in groups]
    out = []
    for label, members in groups:
        if names.count(label) > 1:
            label = f"{label} [{members[0].path.name}]"
        out.append((label, members))
    return out


def _maps_of_group(label: str, members: Sequence[Evaluation]) -> dict[str, list[dict[str, Any]]]:
    """The map entries of one configuration's evaluations by map (one per seed)."""
    maps: dict[str, list[dict[str, Any]]] = {}
    seen: dict[tuple[str, int], Path] = {}
    for e in members:
        for m in e.summary["maps"]:
            if e.run is not None:
                first = seen.setdefault((m["map"], e.run.seed), e.path)
                if first != e.path:
                    raise ConfigError(f"{first} and {e.path}: both evaluate {label} seed {e.run.seed} on "
                                      f"{m['map']}; pass one of them")
            maps.setdefault(m["map"], []).append(m)
    return maps


_REFERENCE_NOTE = ("Reference rows (built-in policies, no training): {names}. The autopilot drives the planned route "
                   "(an upper reference); random draws uniform actions; constant T holds steer 0, throttle T, "
                   "brake 0 (a learned policy must beat it, not only random).")


def cross_town_table(evals: Sequence[Evaluation]) -> Table | None:
    """The paper's generalization table: one row per policy and map."""
    if not evals:
        return None
    groups = _eval_groups(evals)
    rows = []
    multi = False
    for label, members in groups:
        for name, entries in _maps_of_group(label, members).items():
            sums = [m["metrics"] for m in entries]
            multi |= len(sums) > 1
            rows.append({"policy": label, "map": name, "reference": members[0].builtin, **_metric_cells(sums)})
    cols = ([Column("policy", "Policy", align="left")] if len(groups) > 1 else []) + [Column("map", "Town", align="left")]
    cols += metric_columns(with_comp=True, with_counts=False)
    cols += [Column("stuck", "Stuck"), Column("timeout", "Timeout"), Column("episodes", "Episodes"),
             Column("successes", "successes", markdown=False)]
    cols += _wilson_columns()
    if multi:
        cols += [Column("seeds", "Seeds"), *_iqm_columns()]
    cols.append(Column("reference", "reference", markdown=False))
    stages = sorted({str(e.summary.get("stage")) for e in evals})
    notes = [f"Every mission at the stage-{'/'.join(stages)} setting; rates in %, e_lat in m, red lights as "
             "encounters/violations. Sources: " + ", ".join(str(e.path) for e in evals) + "."]
    if len(groups) == 1:
        notes.insert(0, f"Policy: {groups[0][0]}.")
    refs = [label for label, members in groups if members[0].builtin]
    if refs and len(groups) > 1:
        notes.append(_REFERENCE_NOTE.format(names=", ".join(refs)))
    notes.append(_WILSON_NOTE)
    if multi:
        notes.append(_SEED_NOTE)
    return Table("cross_town", "Transfer across towns", cols, rows, notes)


def per_seed_table(evals: Sequence[Evaluation]) -> Table | None:
    """P_succ of every seed of every trained configuration on every map, and
    the red lights it ran over all of them: what the cross-town table's
    means and intervals summarize, seed by seed. None without a
    configuration of several seeds."""
    groups = [(label, members) for label, members in _eval_groups(evals) if not members[0].builtin]
    maps: list[str] = []
    for _, members in groups:
        for e in members:
            maps += [m["map"] for m in e.summary["maps"] if m["map"] not in maps]
    rows = []
    for label, members in groups:
        seeds = sorted({e.run.seed for e in members if e.run is not None})
        if len(seeds) < 2:
            continue
        for seed in seeds:
            row: dict[str, Any] = {"policy": label, "seed": seed}
            enc = vio = 0
            for e in members:
                if e.run is None or e.run.seed != seed:
                    continue
                for m in e.summary["maps"]:
                    row[f"success_pct:{m['map']}"] = float(m["metrics"]["success_pct"])
                    enc += int(m["metrics"]["red_encounters"])
                    vio += int(m["metrics"]["red_violations"])
            row["red_encounters"], row["red_violations"] = enc, vio
            row["red_run"] = f"{vio} / {enc} ({100 * vio / enc:.0f} %)" if enc else "—"
            rows.append(row)
    if not rows:
        return None
    cols = [Column("policy", "Policy", align="left"), Column("seed", "Seed")]
    cols += [Column(f"success_pct:{m}", f"{m} P_succ (%)", 0) for m in maps]
    cols += [Column("red_run", "Red lights run (all towns)", data=False),
             Column("red_encounters", "red_encounters", markdown=False),
             Column("red_violations", "red_violations", markdown=False)]
    notes = ["Each trained configuration's seeds one by one, on every map it was evaluated on; red lights: "
             "violations / encounters summed over those maps."]
    return Table("cross_town_per_seed", "Success per seed and town", cols, rows, notes)


def route_kind_table(evals: Sequence[Evaluation]) -> Table | None:
    """P_succ per route kind (CoRL2017's split) per policy and map, from the
    summaries' ``by_route_kind``; None when no summary has it."""
    if not any("by_route_kind" in m for e in evals for m in e.summary["maps"]):
        return None
    groups = _eval_groups(evals)
    rows = []
    multi = False
    for label, members in groups:
        for name, entries in _maps_of_group(label, members).items():
            if not all("by_route_kind" in m for m in entries):
                continue
            multi |= len(entries) > 1
            row: dict[str, Any] = {"policy": label, "map": name, "seeds": len(entries)}
            for k in ROUTE_KINDS:
                sums = [m["by_route_kind"][k] for m in entries]
                row[f"{k}_success_pct"] = _cell([x["success_pct"] for x in sums])
                row[f"{k}_successes"] = sum(int(x["successes"]) for x in sums)
                row[f"{k}_episodes"] = n = sum(int(x["episodes"]) for x in sums)
                w = wilson_interval(row[f"{k}_successes"], n).pct()
                row[f"{k}_wilson"] = f"{w[0]:.0f}–{w[1]:.0f}" if w else None
                row[f"{k}_n"] = f"{row[f'{k}_successes']}/{n}"
            rows.append(row)
    if not rows:
        return None
    cols = ([Column("policy", "Policy", align="left")] if len(groups) > 1 else []) + [Column("map", "Town", align="left")]
    for k in ROUTE_KINDS:
        lab = ROUTE_KIND_LABELS[k]
        cols += [Column(f"{k}_success_pct", f"{lab} P_succ (%)", 1), Column(f"{k}_n", f"{lab} k/n", data=False),
                 Column(f"{k}_wilson", f"{lab} 95 % CI", data=False),
                 Column(f"{k}_successes", f"{k}_successes", markdown=False),
                 Column(f"{k}_episodes", f"{k}_episodes", markdown=False)]
    if multi:
        cols.append(Column("seeds", "Seeds"))
    notes = ["Routes split as the CoRL2017 CARLA benchmark splits its tasks: Straight (no turn at a junction), One "
             "turn, Two+ turns (a turn: a junction connector driven left or right; crossing straight on and lane "
             "changes are none). k/n: successes of episodes of that kind (seeds pooled); 95 % CI: Wilson, %."]
    if multi:
        notes.append("P_succ: mean ± 95 % t-interval over seeds.")
    return Table("cross_town_route_kinds", "Success by route kind", cols, rows, notes)


def _list_note(entries: Sequence[tuple[Evaluation, dict[str, Any]]]) -> list[str]:
    shas = {m.get("list_sha256") for _, m in entries}
    if len(shas) > 1:
        return ["WARNING: these evaluations did not replay one episode list (their list_sha256 differ), so the "
                "rows also differ in their routes."]
    return []


def _ablation_rows(entries: Sequence[Evaluation], key: Callable[[Run], Any]) -> dict[Any, list[Evaluation]]:
    cells: dict[Any, list[Evaluation]] = {}
    if all(e.builtin for e in entries):
        raise ConfigError(f"{entries[0].path}: an ablation entry needs its run: pass RUN:EVAL or put the run's "
                          f"{RUN_FILE} into {entries[0].path} (evaluations of built-in policies are reference "
                          "rows beside those of trained models)")
    for e in entries:
        if e.builtin:
            continue  # a reference row (see _reference_entries)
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


def _reference_entries(entries: Sequence[Evaluation], extra: Sequence[Evaluation]) -> list[Evaluation]:
    """The built-in policies' evaluations among the ablation entries, and
    those of ``extra`` (the report's other sources) that replayed the
    ablation's list (same ``list_sha256``), each once."""
    refs = [e for e in entries if e.builtin]
    shas = {m.get("list_sha256") for e in entries if not e.builtin for m in e.summary["maps"]}
    paths = {e.path.resolve() for e in refs}
    for e in extra:
        if (e.builtin and len(e.summary["maps"]) == 1 and e.summary["maps"][0].get("list_sha256") in shas
                and e.path.resolve() not in paths):
            refs.append(e)
            paths.add(e.path.resolve())
    return refs


def _seed_of(e: Evaluation) -> int | None:
    return e.run.seed if e.run is not None else None


def _mcnemar_cells(es: Sequence[Evaluation], ref_es: Sequence[Evaluation] | None, is_ref: bool) -> dict[str, Any]:
    """Exact McNemar p of a row against the reference row, per seed (seed s
    against the reference's seed s; a single evaluation on each side, or a
    built-in policy's one evaluation against every reference seed, pair
    regardless of seed numbers), and pooled over the seeds' discordant
    pairs. Pairs need both sides' results.jsonl."""
    if is_ref:
        return {"p_mcnemar_text": "ref.", "mcnemar": None, "p_mcnemar_pooled": "ref."}
    none: dict[str, Any] = {"p_mcnemar_text": None, "mcnemar": None, "p_mcnemar_pooled": None}
    if not ref_es:
        return none
    ref = {_seed_of(e): e for e in ref_es}
    mine = {_seed_of(e): e for e in es}
    if len(mine) == 1 and (None in mine or len(ref) == 1):
        (only,) = mine.values()
        todo = [(s, only, r) for s, r in sorted(ref.items(), key=lambda x: (x[0] is None, x[0] or 0))]
    else:
        todo = [(s, mine[s], ref[s]) for s in sorted(k for k in mine if k is not None) if s in ref]
    found: list[tuple[int | None, Paired, float]] = []
    for seed, e, r in todo:
        ra, rb = r.results(r.single_map()), e.results(e.single_map())
        if ra is None or rb is None:
            continue
        try:
            pr = pair_results(ra, rb)
        except PairingError as err:
            raise ConfigError(f"{r.path} and {e.path}: {err}") from None
        found.append((seed, pr, mcnemar_exact_p(pr.only_a, pr.only_b)))
    if not found:
        return none
    if len(found) == 1:
        text = format_p(found[0][2])
    else:
        text = ", ".join(f"s{seed}: {format_p(p)}" for seed, _, p in found)
    pooled = pooled_mcnemar_p([pr for _, pr, _ in found]) if len(found) > 1 else None
    data = [{"seed": seed, "n": pr.n, "only_ref": pr.only_a, "only_row": pr.only_b, "p": p} for seed, pr, p in found]
    return {"p_mcnemar_text": text, "mcnemar": data, "p_mcnemar_pooled": pooled}


def _test_columns(ref_name: str, multi: bool) -> list[Column]:
    cols = [Column("p_fisher", f"Fisher p vs {ref_name} (pooled, as the paper)", 2, fmt=format_p),
            Column("p_mcnemar_text", f"McNemar p vs {ref_name} (per seed)", data=False),
            Column("mcnemar", "mcnemar", markdown=False)]
    if multi:
        cols.append(Column("p_mcnemar_pooled", "McNemar p (seeds pooled)", 2, fmt=format_p))
    return cols


def _test_note(ref_name: str, multi: bool, have_pairs: bool) -> str:
    note = (f"McNemar p: two-sided exact McNemar test (binomial on the discordant episodes) of each seed against "
            f"{ref_name}'s same seed on the shared list, episodes matched by list index"
            + ("; seeds pooled: one exact test over the discordant episodes of all seeds" if multi else "")
            + ". Fisher p (pooled, as the paper): two-sided Fisher's exact test of the success counts"
            + (", every seed's episodes pooled as if independent, which ignores the pairing and the variation "
               "between seeds and so overstates confidence" if multi else "") + ".")
    if not have_pairs:
        note += " (McNemar needs each evaluation's results.jsonl; none were found.)"
    return note


def _reference_row(e: Evaluation, ref_es: Sequence[Evaluation] | None, ref: tuple[int, int] | None) -> dict[str, Any]:
    m = e.single_map()["metrics"]
    s, n = int(m["successes"]), int(m["episodes"])
    return {"success_pct": m["success_pct"], "route_completion_pct": m["route_completion_pct"],
            "collision_pct": m["collision_pct"], "mean_lateral_m": m["mean_lateral_m"],
            "p_fisher": _fisher_cell(s, n, ref, False), **_mcnemar_cells([e], ref_es, False),
            "successes": s, "episodes": n, "seeds": 1, "reference": True,
            **_success_stats(s, n, [m["success_pct"]])}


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


def _ablation_columns(ref: str, multi: bool) -> list[Column]:
    """The columns both ablation tables end with: the tests against the
    reference row ``ref``, episode counts, Wilson, seeds and IQM."""
    cols = _test_columns(ref, multi)
    cols += [Column("episodes", "Episodes"), Column("successes", "successes", markdown=False)]
    cols += _wilson_columns()
    if multi:
        cols += [Column("seeds", "Seeds"), *_iqm_columns()]
    cols.append(Column("reference", "reference", markdown=False))
    return cols


def factorial_table(entries: Sequence[Evaluation], extra: Sequence[Evaluation] = ()) -> Table | None:
    """The factorial ablation of the reward and distance schedules; the
    built-in policies' evaluations among ``entries`` and ``extra`` (on the
    same list) become reference rows."""
    if not entries:
        return None
    cells = _ablation_rows(entries, lambda r: (bool(r.info["reward_schedule"]), bool(r.info["distance_schedule"])))
    refs = _reference_entries(entries, extra)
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
                     **_mcnemar_cells(cells[key], cells.get((True, True)), key == (True, True)),
                     "successes": s, "episodes": n, "seeds": len(sums), "reference": False,
                     **_success_stats(s, n, [m["success_pct"] for m in sums])})
    for e in refs:
        rows.append({"configuration": e.policy, "reward": None, "distance": None,
                     **_reference_row(e, cells.get((True, True)), ref)})
    cols = [Column("configuration", "Configuration", align="left"), Column("reward", "Reward", align="left"),
            Column("distance", "Distance", align="left"), Column("success_pct", "P_succ (%)", 1),
            Column("route_completion_pct", "P_comp (%)", 2), Column("collision_pct", "P_coll (%)", 1, markdown=False)]
    cols += _ablation_columns("Full", multi)
    pairs = [(e, e.single_map()) for es in [*cells.values(), refs] for e in es]
    notes = ["✓: the schedule advances through the curriculum stages; –: held at its Stage-4 setting. Final "
             "checkpoints on one replayed list (" + ", ".join(sorted({m['map'] for _, m in pairs})) + ")."]
    notes.append(_test_note("Full", multi, any(isinstance(r["mcnemar"], list) for r in rows)))
    if refs:
        notes.append(_REFERENCE_NOTE.format(names=", ".join(e.policy for e in refs)))
    notes += _list_note(pairs) + _others_differ(entries, ["system", "lidar_bins", "total_steps", "map", "config"])
    notes.append(_WILSON_NOTE)
    if multi:
        notes.append(_SEED_NOTE)
    return Table("factorial", "Factorial ablation of the training schedule", cols, rows, notes)


def _pooled(es: Sequence[Evaluation]) -> tuple[int, int]:
    ms = [e.single_map()["metrics"] for e in es]
    return sum(int(m["successes"]) for m in ms), sum(int(m["episodes"]) for m in ms)


def lidar_table(entries: Sequence[Evaluation], extra: Sequence[Evaluation] = ()) -> Table | None:
    """The LiDAR ablation: bins, angular resolution, observation size; the
    built-in policies' evaluations become reference rows."""
    if not entries:
        return None
    cells = _ablation_rows(entries, lambda r: int(r.info["lidar_bins"]))
    refs = _reference_entries(entries, extra)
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
                     **_mcnemar_cells(cells[bins], cells.get(64), bins == 64),
                     "successes": s, "episodes": n, "seeds": len(sums), "reference": False,
                     **_success_stats(s, n, [m["success_pct"] for m in sums])})
    for e in refs:
        rows.append({"bins": e.policy, "n_bins": None, "ang_res": None, "ang_res_deg": None, "obs_dim": None,
                     **_reference_row(e, cells.get(64), ref)})
    cols = [Column("bins", "Bins", data=False), Column("n_bins", "bins", markdown=False),
            Column("ang_res", "Ang. Res.", data=False), Column("ang_res_deg", "ang_res_deg", markdown=False),
            Column("obs_dim", "Obs. Dim."), Column("success_pct", "P_succ (%)", 1),
            Column("collision_pct", "P_coll (%)", 1), Column("mean_lateral_m", "e_lat (m)", 2)]
    cols += _ablation_columns("64", multi)
    pairs = [(e, e.single_map()) for es in [*cells.values(), refs] for e in es]
    notes = ["Bins over the 180° forward field of view (None: no LiDAR stream, 35 observation dimensions). Final "
             "checkpoints on one replayed list."]
    notes.append(_test_note("64 bins", multi, any(isinstance(r["mcnemar"], list) for r in rows)))
    if refs:
        notes.append(_REFERENCE_NOTE.format(names=", ".join(e.policy for e in refs)))
    notes += _list_note(pairs) + _others_differ(entries, ["system", "reward_schedule", "distance_schedule",
                                                          "total_steps", "map", "config"])
    notes.append(_WILSON_NOTE)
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
                 lidar: Sequence[str] = (), config: str | Path | None = None,
                 stage_references: Sequence[str] = ()) -> list[Path]:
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
    stage_refs = [_as_eval(s, "stage reference") for s in stage_references]
    tables = [t for t in (per_stage_table(runs, config, stage_refs), cross_town_table(evals), per_seed_table(evals),
                          route_kind_table(evals), factorial_table(fac, evals), lidar_table(lid, evals))
              if t is not None]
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
