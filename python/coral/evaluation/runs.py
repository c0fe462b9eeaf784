"""`coral eval`: evaluation directories that resume.

Layout of an evaluation directory ``DIR`` (all files written atomically)::

    DIR/eval.json              settings: policy (and model path + sha256),
                               stage, environment config, maps, list source
    DIR/run.json               the training run's run.json, copied when the
                               model lives in a run directory (ablation tables
                               use it to place the evaluation)
    DIR/<map>/episodes.jsonl   the episode list played (JSON Lines; replay it
                               with --episodes)
    DIR/<map>/results.jsonl    one result per episode, sorted by index
    DIR/summary.json           settings + per-map metrics (coral.evaluation.metrics),
                               also split by route kind (coral.evaluation.route_kinds)
    DIR/summary.csv, summary.md  the cross-town table

A rerun over an existing DIR reads ``results.jsonl`` and plays only the
missing episode indices (an interrupted run resumes where its last flush
left it; results are flushed every few seconds); ``redo=True`` discards
them. A rerun with different settings (policy, model, stage, config, or an
episode list that differs) is refused unless ``redo``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from coral import __version__
from coral._sim import ConfigError, EpisodeError, World, check_config, town_presets
from coral.common.provenance import provenance, world_hash
from coral.common.atomic import file_sha256, write_bytes, write_json, write_jsonl, write_text
from coral.sim.quantities import COLLISION_KINDS, REASONS
from coral.evaluation.protocol import (ConstantPolicy, Policy, episode_info, eval_config, evaluate, load_episode_list,
                                       save_episode_list, sample_episode_list)
from coral.sim.maps import load_world
from coral.evaluation.metrics import COLUMNS, summarize
from coral.evaluation.route_kinds import summarize_by_route_kind
from coral.common.progress import Progress
from coral.evaluation.tables import Column, Table

EVAL_FILE = "eval.json"
SUMMARY_FILE = "summary.json"
RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
RESULTS_FILE = "results.jsonl"

#: Seconds between flushes of results.jsonl while a map is being played.
FLUSH_EVERY_S = 5.0

#: Settings that must match for finished results to be reused.
_IDENTITY_KEYS = ("policy", "model_sha256", "stage_params", "config", "policy_seed", "constant_throttle")


def map_label(spec: str) -> str:
    """Directory and table name of a map argument: ``grid``, ``grid:3`` ->
    ``grid-3``, ``../maps/Town05.xodr`` -> ``Town05``."""
    name, _, seed = spec.partition(":")
    if name in town_presets():
        return f"{name}-{seed}" if seed else name
    return Path(spec).stem


def map_spec_of_world_name(world_name: str) -> str | None:
    """The map argument that rebuilds a built-in town from its world name
    (``grid-0`` -> ``grid``, ``grid-3`` -> ``grid:3``); None for other maps."""
    name, _, seed = world_name.rpartition("-")
    if name in town_presets() and seed.isdigit():
        return name if seed == "0" else f"{name}:{seed}"
    return None


def list_sha256(episodes: Sequence[str]) -> str:
    """Identity of an episode list (hash of its JSON Lines text)."""
    h = hashlib.sha256()
    for e in episodes:
        h.update(e.encode())
        h.update(b"\n")
    return h.hexdigest()


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """JSON Lines of objects; errors name the file and line."""
    out = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}:{lineno}: not JSON ({e.msg} at column {e.colno})") from None
        if not isinstance(doc, dict):
            raise ConfigError(f"{path}:{lineno}: expected a JSON object, got {type(doc).__name__}")
        out.append(doc)
    return out


@dataclass
class EvalRequest:
    """What `coral eval` was asked to do (see :func:`run_eval`)."""

    policy: Policy
    policy_label: str
    maps: list[str]
    out: Path
    stage: int = 4
    stage_params: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    episodes_file: Path | None = None
    n: int = 100
    d_min_m: float = 100.0
    d_max_m: float = 150.0
    seed: int = 0
    n_envs: int = 16
    threads: int = 0
    redo: bool = False
    model: Path | None = None
    run_json: Path | None = None
    quiet: bool = False


def _settings(req: EvalRequest) -> dict[str, Any]:
    return {
        "format": 1,
        "coral_version": __version__,
        "policy": req.policy_label,
        "model": str(req.model) if req.model is not None else None,
        # An exported policy (coral.export.runtime.OnnxPolicy) brings its file's hash.
        "model_sha256": (file_sha256(req.model / "model.zip") if req.model is not None
                         else getattr(req.policy, "sha256", None)),
        "policy_seed": req.seed if req.policy == "random" else None,
        # The constant policy's throttle (steer 0, brake 0); None for other policies.
        "constant_throttle": (req.policy.throttle if isinstance(req.policy, ConstantPolicy)
                              else ConstantPolicy.DEFAULT_THROTTLE if req.policy == "constant" else None),
        "stage": req.stage,
        "stage_params": req.stage_params,
        "config": req.config,
        # The env keys the model's system brings (its LiDAR bins, camera,
        # extra episode ends, speed governor), as the episodes were played.
        "model_env_config": getattr(req.policy, "env_config", None),
        "maps": req.maps,
        "episodes_file": str(req.episodes_file) if req.episodes_file is not None else None,
        "n": req.n if req.episodes_file is None else None,
        "d_min_m": req.d_min_m if req.episodes_file is None else None,
        "d_max_m": req.d_max_m if req.episodes_file is None else None,
        "seed": req.seed,
    }


def _check_settings(out: Path, settings: dict[str, Any]) -> None:
    """Refuses to mix results of different policies/criteria in one DIR."""
    p = out / EVAL_FILE
    if not p.is_file():
        return
    try:
        old = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: not JSON ({e.msg}); remove it or pass --redo") from None
    for k in _IDENTITY_KEYS:
        if old.get(k) != settings.get(k):
            raise ConfigError(
                f"{out}: holds results for {k} = {json.dumps(old.get(k))}, this run has {json.dumps(settings.get(k))}; "
                "use another --out or pass --redo")


def _episode_list(req: EvalRequest, world: World, spec: str) -> list[str]:
    if req.episodes_file is not None:
        eps = load_episode_list(req.episodes_file)
        for lineno, e in enumerate(eps, 1):
            m = episode_info(e)["map"]
            if m != world.name:
                raise EpisodeError(f"{req.episodes_file}: episode {lineno} was sampled on map {m!r}, "
                                   f"but --maps gives {spec!r} ({world.name})")
        return eps
    return sample_episode_list(world, req.n, req.d_min_m, req.d_max_m, req.seed)


def _load_results(path: Path, episodes: Sequence[str]) -> dict[int, dict[str, Any]]:
    """Finished results by index, checked against the list they came from."""
    done: dict[int, dict[str, Any]] = {}
    if not path.is_file():
        return done
    seeds = [episode_info(e)["seed"] for e in episodes]
    for lineno, r in enumerate(read_jsonl(path), 1):
        i = r.get("index")
        if not isinstance(i, int) or not 0 <= i < len(episodes):
            raise ConfigError(f"{path}:{lineno}: index {i!r} is not in the episode list (0..{len(episodes) - 1})")
        if r.get("episode_seed") != seeds[i]:
            raise ConfigError(f"{path}:{lineno}: episode_seed {r.get('episode_seed')!r} does not match "
                              f"episode {i} of the list ({seeds[i]}); pass --redo")
        done[i] = r
    return done


def eval_map(req: EvalRequest, spec: str, say: Progress) -> dict[str, Any]:
    """Evaluates one map into ``req.out/<label>/``; returns its summary entry."""
    label = map_label(spec)
    mapdir = req.out / label
    world = load_world(spec)
    episodes = _episode_list(req, world, spec)
    ep_path, res_path = mapdir / EPISODES_FILE, mapdir / RESULTS_FILE
    if req.redo:
        finished: dict[int, dict[str, Any]] = {}
    else:
        if ep_path.is_file() and load_episode_list(ep_path) != episodes:
            raise ConfigError(f"{ep_path}: differs from the requested episode list (changed --n, --seed, "
                              "--d-min/--d-max or --episodes?); use another --out or pass --redo")
        finished = _load_results(res_path, episodes)
    if req.redo or not ep_path.is_file():
        save_episode_list(ep_path, episodes)
    missing = [i for i in range(len(episodes)) if i not in finished]
    printer = Progress(label, req.quiet)
    if missing:
        say.say(f"{label}: {world.name}, {len(missing)} of {len(episodes)} episodes to play"
                + (f" ({len(finished)} already done)" if finished else ""))
        last_flush = [time.perf_counter()]

        def flush() -> None:
            write_jsonl(res_path, [finished[k] for k in sorted(finished)])
            last_flush[0] = time.perf_counter()

        def on_result(r: dict[str, Any]) -> None:
            finished[int(r["index"])] = r
            if time.perf_counter() - last_flush[0] > FLUSH_EVERY_S:
                flush()

        try:
            evaluate(req.policy, world, [episodes[i] for i in missing], stage=req.stage_params, n_envs=req.n_envs,
                     progress=printer, config=req.config, indices=missing, on_result=on_result, seed=req.seed,
                     threads=req.threads)
        finally:
            flush()
    else:
        say.say(f"{label}: all {len(episodes)} episodes already done")
        if not res_path.is_file():  # an empty list cannot occur; keep the file set complete
            write_jsonl(res_path, [])
    results = [finished[k] for k in range(len(episodes))]
    return {
        "map": label,
        "spec": spec,
        "world": world.name,
        "world_sha256": world_hash(world),
        "episodes_file": f"{label}/{EPISODES_FILE}",
        "results_file": f"{label}/{RESULTS_FILE}",
        "list_sha256": list_sha256(episodes),
        "metrics": summarize(results),
        "by_route_kind": summarize_by_route_kind(results, episodes),
    }


def run_eval(req: EvalRequest) -> dict[str, Any]:
    """Runs `coral eval` (see the module docstring); returns summary.json's
    content."""
    labels = [map_label(m) for m in req.maps]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ConfigError(f"--maps: several maps would share the directory {', '.join(dup)}")
    if req.episodes_file is not None and len(req.maps) != 1:
        raise ConfigError(f"--episodes replays one list on one map; --maps gives {len(req.maps)} maps")
    # A bad config (a traffic value out of range, say) fails before eval.json
    # records it, so that the corrected rerun is not refused as different.
    check_config(json.dumps(eval_config(req.stage_params, {**getattr(req.policy, "env_config", {}), **req.config})))
    req.out.mkdir(parents=True, exist_ok=True)
    settings = _settings(req)
    if not req.redo:
        _check_settings(req.out, settings)
    # What decided the floats (not part of the identity: a resumed
    # evaluation on another machine records where it was finished).
    settings["provenance"] = provenance(sim_threads=req.threads)
    write_json(req.out / EVAL_FILE, settings)
    if req.run_json is not None:
        write_bytes(req.out / RUN_FILE, req.run_json.read_bytes())
    say = Progress("", req.quiet)
    entries = [eval_map(req, spec, say) for spec in req.maps]
    summary = {**settings, "maps": entries}
    write_json(req.out / SUMMARY_FILE, summary)
    table = cross_town_table(summary)
    write_text(req.out / "summary.md", table.to_markdown("#"))
    write_text(req.out / "summary.csv", table.to_csv())
    return summary


def metric_columns(with_comp: bool = True, with_counts: bool = True) -> list[Column]:
    """The paper's cross-town columns (+ P_comp, stuck, timeout)."""
    cols = [Column(k, f"{h} ({u})", d) for k, (h, u, d) in COLUMNS.items() if k != "route_completion_pct"]
    cols += [Column("red_ev", "Red (E/V)", data=False),
             Column("red_encounters", "E", markdown=False), Column("red_violations", "V", markdown=False)]
    if with_comp:
        h, u, d = COLUMNS["route_completion_pct"]
        cols.append(Column("route_completion_pct", f"{h} ({u})", d))
    if with_counts:
        cols += [Column("stuck", "Stuck"), Column("timeout", "Timeout"), Column("episodes", "Episodes"),
                 Column("steps", "Steps", markdown=False), Column("successes", "successes", markdown=False),
                 Column("collisions", "collisions", markdown=False)]
        kinds = list(COLLISION_KINDS.values())
        cols += [Column("collisions_by_kind", f"Coll ({'/'.join(kinds)})", data=False)]
        cols += [Column(f"collisions_{k}", f"collisions {k}", markdown=False) for k in kinds]
        cols += [Column("collisions_ego_fault", "collisions ego-caused", markdown=False)]
        cols += [Column(f"ended_{r}", f"ended {r}", markdown=False) for r in REASONS.values()]
    return cols


def metric_row(m: dict[str, Any]) -> dict[str, Any]:
    """Table row of one summarize() dict."""
    row = {k: m.get(k) for k in (*COLUMNS, "red_encounters", "red_violations", "stuck", "timeout", "episodes",
                                  "steps", "successes", "collisions")}
    row["red_ev"] = f"{m['red_encounters']}/{m['red_violations']}"
    # Results summarized before traffic have no split: every collision was static.
    by_kind = m.get("collisions_by_kind") or {"static": m.get("collisions", 0)}
    counts = [int(by_kind.get(k, 0)) for k in COLLISION_KINDS.values()]
    row["collisions_by_kind"] = "/".join(str(c) for c in counts)
    for k, c in zip(COLLISION_KINDS.values(), counts):
        row[f"collisions_{k}"] = c
    # Summarized before the fault rule: the static world's were all the ego's.
    row["collisions_ego_fault"] = m.get("collisions_ego_fault", m.get("collisions"))
    for r, count in (m.get("ended") or {}).items():
        row[f"ended_{r}"] = count
    return row


def cross_town_table(summary: dict[str, Any]) -> Table:
    """The paper's generalization table for one evaluation directory."""
    rows = [{"map": e["map"], "world": e["world"], **metric_row(e["metrics"])} for e in summary["maps"]]
    stage = summary.get("stage")
    sp = summary.get("stage_params") or {}
    if summary.get("episodes_file"):
        what = f"episode list {summary['episodes_file']}"
    else:
        what = (f"{summary.get('n')} episodes per map, {summary.get('d_min_m'):g}–{summary.get('d_max_m'):g} m routes, "
                f"seed {summary.get('seed')}")
    notes = [f"Policy: {summary['policy']}; {what}; off-route criterion of stage {stage} "
             f"(margin {sp.get('off_route', {}).get('margin_m', '?')} m); evaluation-mode termination "
             "(goal, collision, 600-step stuck, 5000-step timeout). Rates in %, e_lat in m, red lights as "
             "encounters/violations, collisions by what was hit."]
    traffic = (summary.get("config") or {}).get("traffic")
    notes.append(f"Traffic: {json.dumps(traffic, sort_keys=True)} (each episode's from its spec's traffic_seed)."
                 if traffic else "Traffic: none (the paper's static world).")
    return Table("summary", f"Evaluation of {summary['policy']}",
                 [Column("map", "Town", align="left"), Column("world", "World", markdown=False)] + metric_columns(),
                 rows, notes)
