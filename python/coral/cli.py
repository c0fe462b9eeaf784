"""The `coral` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from coral._sim import DEFAULT_PRESET, ConfigError, CoralError, town_presets
from coral.systems import SYSTEMS


def _demo(args: argparse.Namespace) -> int:
    from coral.evaluation.autopilot import demo

    demo(args.town, args.town_seed, args.episodes, args.envs, args.seed)
    return 0


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _parse_override(text: str) -> tuple[str, object]:
    import tomllib

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set expects key=value, got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    return key.strip(), parsed


def traffic_table(pairs: list[tuple[str, object]] | None) -> dict[str, Any]:
    """The env config's ``traffic`` table from ``--traffic KEY=VALUE`` pairs
    (dotted keys reach nested tables: ``idm.time_headway_s=1.2``). Keys are
    checked against the simulator's traffic table, so a typo names itself
    here; values are checked by the simulator (``check_config``)."""
    from coral._sim import default_config

    known = json.loads(default_config())["traffic"]
    out: dict[str, Any] = {}
    for key, value in pairs or []:
        node, ref = out, known
        *parents, last = key.split(".")
        for depth, part in enumerate([*parents, last]):
            if not isinstance(ref, dict) or part not in ref:
                where = ".".join(["traffic", *key.split(".")[:depth]])
                keys = ", ".join(sorted(ref)) if isinstance(ref, dict) else "none (not a table)"
                raise ConfigError(f"--traffic {key}: {where} has no key {part!r} (keys: {keys})")
            ref = ref[part]
        for part in parents:
            node = node.setdefault(part, {})
        if isinstance(ref, dict):
            raise ConfigError(f"--traffic {key}: traffic.{key} is a table; set its keys ({', '.join(sorted(ref))})")
        node[last] = value
    return out


def default_run_dir(system: str, config: str | None, map_spec: str, seed: int) -> Path:
    """``runs/<system>-<map>-seed<seed>`` for the paper's config; another
    config's name joins the system's (``runs/coral-governor-Town05-seed0``
    for configs/coral-governor.toml), so a tuned run does not land in the
    paper run's directory."""
    from coral.config import DEFAULT_CONFIG

    name = system
    if config is not None and Path(config).resolve() != DEFAULT_CONFIG.resolve():
        stem = Path(config).stem
        name = stem if stem.startswith(f"{system}-") else f"{system}-{stem}"
    return Path("runs") / f"{name}-{Path(map_spec).stem}-seed{seed}"


def _train(args: argparse.Namespace) -> int:
    from coral.config import load_config
    from coral.training.train import RunSpec, resume_spec, train

    system = args.system if args.system is not None else "coral"
    map_spec = args.map if args.map is not None else DEFAULT_PRESET
    seed = args.seed if args.seed is not None else 0
    out = Path(args.out) if args.out else default_run_dir(system, args.config, map_spec, seed)
    vae = Path(args.vae) if args.vae else None
    given_config = args.config is not None or bool(args.set)
    cfg = load_config(args.config, dict(args.set or [])) if given_config or not args.resume else None
    if args.resume:
        # The run's own settings; any given here must equal them.
        spec = resume_spec(out, map=args.map, seed=args.seed, system=args.system, n_envs=args.envs,
                           total_steps=args.steps, config=cfg, vae=vae, progress=not args.quiet)
    else:
        assert cfg is not None
        spec = RunSpec(config=cfg, map=map_spec, out=out, seed=seed, total_steps=args.steps, n_envs=args.envs,
                       progress=not args.quiet, system=system, vae=vae)
    final = train(spec)
    print(f"model: {final}")
    return 0


# -- policies ---------------------------------------------------------------------


def find_run_json(model_dir: Path) -> Path | None:
    """The run.json of the training run a model directory belongs to: in
    the directory itself, its parent (RUN/final) or grandparent
    (RUN/checkpoints/STEP)."""
    for d in (model_dir, model_dir.parent, model_dir.parent.parent):
        if (d / "run.json").is_file():
            return d / "run.json"
    return None


def model_lidar_bins(model_dir: Path, run_json: Path | None) -> int:
    """LiDAR bins a saved model expects: run.json's ``lidar_bins``, else its
    observation size minus the 35 non-LiDAR dimensions."""
    if run_json is not None:
        try:
            bins = json.loads(run_json.read_text(encoding="utf-8")).get("lidar_bins")
        except json.JSONDecodeError as e:
            raise CoralError(f"{run_json}: not JSON ({e.msg})") from None
        if isinstance(bins, int) and bins >= 0:
            return bins
    from stable_baselines3.common.save_util import load_from_zip_file

    from coral.systems.models import MODEL_FILE

    data, _, _ = load_from_zip_file(model_dir / MODEL_FILE, load_data=True, device="cpu")
    space = (data or {}).get("observation_space")
    shape = getattr(space, "shape", None)
    if not shape:
        raise CoralError(f"{model_dir / MODEL_FILE}: no observation space recorded; pass --lidar-bins")
    return int(shape[0]) - 35


def _policy(args: argparse.Namespace) -> tuple[Any, str, Path | None, Path | None, int | None]:
    """(policy, label, model dir, run.json, lidar bins) from the policy flags."""
    if args.autopilot:
        return "autopilot", "autopilot", None, None, None
    if args.random:
        return "random", "random", None, None, None
    if getattr(args, "constant", None) is not None:
        from coral.evaluation.protocol import ConstantPolicy

        const = ConstantPolicy(args.constant)
        return const, const.label, None, None, None
    if getattr(args, "onnx", None):
        from coral.export.runtime import load_onnx_policy

        onnx = load_onnx_policy(args.onnx)
        return onnx, f"onnx {Path(args.onnx).resolve()}", None, None, onnx.lidar_bins
    import torch

    from coral.systems.models import load_policy, resolve_model_dir

    # A small MLP on a batch of at most --envs rows runs fastest on one
    # thread; more would compete with the simulator's stepping threads.
    torch.set_num_threads(1)
    d = resolve_model_dir(args.model).resolve()
    run_json = find_run_json(d)
    bins = args.lidar_bins if args.lidar_bins is not None else model_lidar_bins(d, run_json)
    return load_policy(d), f"model {d}", d, run_json, bins


#: Said wherever a model directory is loaded: PPO.load and vecnormalize.pkl unpickle.
UNPICKLE_WARNING = ("loading it unpickles model.zip and vecnormalize.pkl, which runs any code they hold: load "
                    "only models you trust (`coral export` + --onnx plays one without pickle)")


def _add_policy_flags(p: argparse.ArgumentParser, onnx: bool = False) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--autopilot", action="store_true", help="the simulator's reference autopilot")
    g.add_argument("--random", action="store_true", help="uniform random actions (seeded by --seed)")
    g.add_argument("--constant", nargs="?", type=float, const=0.5, default=None, metavar="THROTTLE",
                   help="one fixed action: steer 0, throttle THROTTLE (default 0.5), brake 0 (a trivial baseline)")
    g.add_argument("--model", metavar="RUN_OR_CHECKPOINT_DIR",
                   help="a trained model: a run directory (its final/) or a directory holding model.zip; "
                        + UNPICKLE_WARNING.replace("%", "%%"))
    if onnx:
        g.add_argument("--onnx", metavar="POLICY.onnx",
                       help="a policy exported by `coral export`, played with onnxruntime (no pickle, no torch; "
                            "needs the 'onnx' extra)")
    p.add_argument("--lidar-bins", type=int, default=None,
                   help="LiDAR bins of the environment (default: the model's run.json or observation size; 64)")


def _add_traffic_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--traffic", action="append", type=_parse_override, metavar="KEY=VALUE",
                   help="a key of the env config's traffic table, e.g. --traffic vehicles_per_km=20 (repeatable; "
                        "dotted keys for nested ones: --traffic idm.time_headway_s=1.2; default: no traffic, "
                        "the paper's static world); each episode's traffic replays from its spec's traffic_seed")


def _stage(args: argparse.Namespace) -> dict[str, Any]:
    from coral.evaluation.protocol import stage_params

    return stage_params(args.stage, args.config)


# -- coral eval ---------------------------------------------------------------------


def _eval(args: argparse.Namespace) -> int:
    from coral.evaluation.runs import EvalRequest, map_spec_of_world_name, run_eval
    from coral.evaluation.protocol import episode_info, load_episode_list

    stage = _stage(args)
    maps = [m.strip() for m in args.maps.split(",") if m.strip()] if args.maps else []
    if not maps:
        if args.episodes:
            world_name = episode_info(load_episode_list(args.episodes)[0])["map"]
            spec = map_spec_of_world_name(world_name)
            if spec is None:
                raise CoralError(f"{args.episodes}: episodes of map {world_name!r}; name the map with --maps")
            maps = [spec]
        else:
            maps = [DEFAULT_PRESET]
    policy, label, model_dir, run_json, bins = _policy(args)
    config: dict[str, Any] = {}
    if bins is not None:
        config["lidar"] = {"n_bins": bins}
    if args.traffic:
        config["traffic"] = traffic_table(args.traffic)
    req = EvalRequest(
        policy=policy, policy_label=label, maps=maps, out=Path(args.out), stage=args.stage, stage_params=stage,
        config=config, episodes_file=Path(args.episodes) if args.episodes else None, n=args.n,
        d_min_m=args.d_min if args.d_min is not None else stage["d_min_m"],
        d_max_m=args.d_max if args.d_max is not None else stage["d_max_m"],
        seed=args.seed, n_envs=args.envs, threads=args.threads, redo=args.redo, model=model_dir,
        run_json=run_json, quiet=args.quiet)
    summary = run_eval(req)
    if not args.quiet:
        from coral.evaluation.runs import cross_town_table

        print(cross_town_table(summary).to_markdown("#"))
        print(f"wrote {req.out / 'summary.md'}, summary.csv, summary.json and <map>/results.jsonl")
    return 0


# -- coral report ---------------------------------------------------------------------


def _report(args: argparse.Namespace) -> int:
    from coral.evaluation.report import build_report

    written = build_report(args.sources, Path(args.out), factorial=args.factorial or [], lidar=args.lidar or [],
                           config=args.config)
    for p in written:
        print(p)
    return 0


# -- coral probe ----------------------------------------------------------------------


def _probe_run(args: argparse.Namespace) -> int:
    from coral.common.atomic import file_sha256
    from coral.common.progress import Progress
    from coral.evaluation.metrics import summarize
    from coral.evaluation.probe import FORMAT, probe_policy, probe_table, write_probe
    from coral.evaluation.protocol import episode_info, load_episode_list
    from coral.evaluation.runs import list_sha256, map_spec_of_world_name
    from coral.sim.maps import load_world
    from coral.systems.models import MODEL_FILE

    eps = load_episode_list(args.episodes)
    map_arg = args.map
    if map_arg is None:
        world_name = episode_info(eps[0])["map"]
        map_arg = map_spec_of_world_name(world_name)
        if map_arg is None:
            raise CoralError(f"{args.episodes}: episodes of map {world_name!r}; name the map with --map")
    world = load_world(map_arg)
    policy, label, model_dir, _, bins = _policy(args)
    assert model_dir is not None
    config: dict[str, Any] = {"lidar": {"n_bins": bins}} if bins is not None else {}
    if args.traffic:
        config["traffic"] = traffic_table(args.traffic)
    out = Path(args.out)
    got = probe_policy(args.kind, policy, world, eps, config=config, stage=_stage(args), n_envs=args.envs,
                       threads=args.threads, progress=Progress(f"probe {world.name}", args.quiet))
    doc = {"format": FORMAT, "kind": args.kind, "policy": label, "model_sha256": file_sha256(model_dir / MODEL_FILE),
           "map": map_arg, "world": world.name, "episodes_file": str(args.episodes), "list_sha256": list_sha256(eps),
           "stage": args.stage, "config": config, "metrics": summarize(got["results"]), "rows": got["rows"]}
    write_probe(out, doc)
    table = probe_table([(out.name, doc)])
    table.write(out)
    if not args.quiet:
        print(table.to_markdown("#"))
    print(f"wrote {out / 'probe.json'} and {out / (table.name + '.md')}")
    return 0


def _probe_report(args: argparse.Namespace) -> int:
    from coral.evaluation.probe import probe_table, read_probe

    docs = [(Path(d).name, read_probe(Path(d))) for d in args.probes]
    for p in probe_table(docs, args.band).write(Path(args.out)):
        print(p)
    return 0


def _add_probe_parser(sub: Any) -> None:
    """``coral probe run|report``: what a policy does with an input (its LiDAR, a red light)."""
    pr = sub.add_parser("probe", help="what a policy does with an input: its actions with the input changed")
    psub = pr.add_subparsers(dest="probe_command", required=True)
    r = psub.add_parser(
        "run", help="play an episode list as coral eval does, asking the policy about changed inputs too",
        description="Plays every episode of an episode list once, as `coral eval` plays it (the same trajectories "
                    "and results), and on every step also asks the policy for its action at the same state with "
                    "an input changed. --kind lidar: the LiDAR histogram without the other road users and blind, "
                    "by the distance to the nearest agent ahead on the route and before each collision with a "
                    "vehicle; --kind light: a red light shown green, by the distance to its stop line and before "
                    "each red light run. Writes OUT/probe.json and OUT/<kind>_probe.md (the speed command, "
                    "throttle - brake, as played and its change). " + UNPICKLE_WARNING.capitalize() + ".")
    r.add_argument("--kind", choices=("lidar", "light"), default="lidar", help="what to change (default lidar)")
    r.add_argument("--model", required=True, metavar="RUN_OR_CHECKPOINT_DIR", help="a trained CORAL model")
    r.add_argument("--lidar-bins", type=int, default=None, help="LiDAR bins (default: the model's)")
    r.add_argument("--episodes", required=True, metavar="FILE", help="the episode list (JSON Lines) to play")
    r.add_argument("--map", default=None, help="map of the episodes (default: from their map name)")
    r.add_argument("--stage", type=int, default=4, help="stage whose off-route criterion applies (default 4)")
    r.add_argument("--config", default=None, help="CORAL config with the [[stage]] tables")
    _add_traffic_flag(r)
    r.add_argument("--envs", type=int, default=16, help="parallel environments")
    r.add_argument("--threads", type=int, default=0, help="stepping threads (0 = all cores)")
    r.add_argument("--out", required=True, help="probe directory")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.set_defaults(func=_probe_run, autopilot=False, random=False)
    t = psub.add_parser("report", help="one table over several probe directories")
    t.add_argument("probes", nargs="+", metavar="PROBE_DIR", help="directories written by `coral probe run`")
    t.add_argument("--band", action="append", default=None, metavar="BAND",
                   help="only this band (repeatable); lidar: 0-5, 5-10, 10-20, 20-30 (m to the agent ahead), none, "
                        "pre-collision; light: 0-5, 5-10, 10-20, 20-50 (m to the red light's line), pre-violation "
                        "(default: all)")
    t.add_argument("--out", required=True, help="report directory (<kind>_probe.md, .csv, .json)")
    t.set_defaults(func=_probe_report)


# -- coral render ---------------------------------------------------------------------


def _render(args: argparse.Namespace) -> int:
    from coral.evaluation.protocol import episode_info, load_episode_list
    from coral.sim.maps import load_world
    from coral.viz.replay import render_episode

    if args.episode:
        try:
            spec = json.dumps(json.loads(Path(args.episode).read_text(encoding="utf-8")), separators=(",", ":"))
        except FileNotFoundError:
            raise CoralError(f"{args.episode}: episode file not found") from None
        except json.JSONDecodeError as e:
            raise CoralError(f"{args.episode}: not JSON ({e.msg})") from None
        what = args.episode
    else:
        eps = load_episode_list(args.episodes)
        if not 0 <= args.index < len(eps):
            raise CoralError(f"--index {args.index}: {args.episodes} holds episodes 0..{len(eps) - 1}")
        spec = eps[args.index]
        what = f"{args.episodes} #{args.index}"
    map_arg = args.map
    if map_arg is None:
        from coral.evaluation.runs import map_spec_of_world_name

        world_name = episode_info(spec)["map"]
        map_arg = map_spec_of_world_name(world_name)
        if map_arg is None:
            raise CoralError(f"{what}: episode of map {world_name!r}; name the map with --map")
    world = load_world(map_arg)
    policy, label, _, _, bins = _policy(args)
    config: dict[str, Any] = {"lidar": {"n_bins": bins}} if bins is not None else {}
    if args.traffic:
        config["traffic"] = traffic_table(args.traffic)
    out = render_episode(world, spec, policy, Path(args.out), stage=_stage(args), config=config, every=args.every,
                         size_px=args.size, view_m=args.view_m, overview=args.overview, gif=args.gif, mp4=args.mp4,
                         title=f"{label} | {what}", seed=args.seed, quiet=args.quiet)
    print(f"{out['frames']} frames in {args.out} ({out['reason']} after {out['steps']} steps)")
    for p in out["files"]:
        print(p)
    return 0


def _map_info(args: argparse.Namespace) -> int:
    from coral.sim.maps import load_world

    w = load_world(args.map)
    info = w.info()
    (x0, y0), (x1, y1) = info["bounds_m"]
    print(f"map {info['name']}  ({args.map})")
    print(f"  size            {x1 - x0:.0f} m x {y1 - y0:.0f} m")
    print("  lanes           " + ", ".join(f"{k} {v}" for k, v in info["lanes"].items() if v))
    print(f"  junctions       {info['junctions']}")
    print(f"  traffic lights  {info['traffic_lights']} ({info['light_controllers']} controllers)")
    print(f"  obstacles       {info['obstacles']}")
    print(f"  load time       {w.load_time_s * 1000:.0f} ms")
    return 0


def _map_render(args: argparse.Namespace) -> int:
    from coral.sim.maps import load_world
    from coral.viz.replay import render_map

    out = args.out
    if args.legacy_out is not None:
        if out is not None:
            raise ConfigError("coral map render: give the output once, as --out PNG")
        print("[coral] `coral map render MAP OUT` is deprecated: use `coral map render MAP --out OUT`", file=sys.stderr)
        out = args.legacy_out
    if out is None:
        raise ConfigError("coral map render: --out PNG is required")
    render_map(load_world(args.map), Path(out))
    print(f"wrote {out}")
    return 0


# -- coral vae ------------------------------------------------------------------------


def _vae_collect(args: argparse.Namespace) -> int:
    import numpy as np

    from coral.vae import collect_frames, save_frame_grid

    out = Path(args.out)
    fs = collect_frames(args.map, args.frames, args.seed, out / "frames.npz", n_envs=args.envs,
                        every_steps=args.every, threads=args.threads, overwrite=args.force, progress=not args.quiet)
    save_frame_grid(fs.frames, fs.classes, out / "frames.png")
    pf = fs.per_frame
    lat, speed = np.abs(pf["lateral_deviation_m"]), pf["speed_mps"]
    print(f"{len(fs.frames)} frames of {fs.frames.shape[2]}x{fs.frames.shape[1]} px from {fs.meta['town']} "
          f"({fs.meta['batch_steps']} steps of {fs.meta['n_envs']} envs, {int(pf['episode'].max()) + 1} episodes "
          f"per env at most)")
    print(f"  speed m/s: median {np.median(speed):.1f}, 10-90 % {np.percentile(speed, 10):.1f}-"
          f"{np.percentile(speed, 90):.1f}; |lateral deviation| m: median {np.median(lat):.2f}, "
          f"90 % {np.percentile(lat, 90):.2f}, max {lat.max():.2f}")
    print(f"wrote {out / 'frames.npz'} and {out / 'frames.png'}")
    return 0


def _vae_train(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from coral.vae import VaeParams, load_frames, load_vae, resumable_params, save_reconstruction_grid, train_vae

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.resume and args.force:
        raise CoralError("coral vae train: --resume continues the run in --out, --force replaces it; pick one")
    fs = load_frames(args.data)
    out = Path(args.out)
    given = {"latent_dim": args.latent, "seed": args.seed, "max_epochs": args.max_epochs,
             "patience_epochs": args.patience, "batch_size": args.batch_size}
    # A resumed run keeps its own settings; what is given must agree with
    # them (train_vae says which does not), except a new epoch limit.
    base = resumable_params(out).to_dict() if args.resume else {}
    settings = {**base, **{k: v for k, v in given.items() if v is not None}, **dict(args.set or [])}
    params = VaeParams.from_dict(settings, where="coral vae train")
    res = train_vae(fs, params, out, progress=not args.quiet, overwrite=args.force, resume=args.resume)
    pick = res.val_indices[np.linspace(0, len(res.val_indices) - 1, min(8, len(res.val_indices))).astype(int)]
    save_reconstruction_grid(load_vae(res.model_path), fs.frames[pick], out / "recon.png")
    how = "early stop" if res.stopped_early else "epoch limit"
    print(f"best epoch {res.best_epoch} of {res.epochs} ({how}): validation loss {res.best_val_loss:.1f} "
          "nats per image")
    print(f"wrote {res.model_path}, {res.log_path} and {out / 'recon.png'}")
    return 0


def _add_vae_parser(sub: Any) -> None:
    """``coral vae collect|train``: the camera baselines' VAE."""
    v = sub.add_parser("vae", help="the camera baselines' VAE: collect semantic camera frames, train the VAE")
    vsub = v.add_subparsers(dest="vae_command", required=True)
    c = vsub.add_parser(
        "collect", help="drive the noisy reference autopilot and record semantic camera frames",
        description="Drives the reference autopilot with a random steering offset and varied speed caps on "
                    "several envs of the training town and records 160x80 semantic camera frames (every N-th step "
                    "of each env, once it has moved 1 m) into OUT/frames.npz, with a preview in OUT/frames.png.")
    c.add_argument("--map", default=DEFAULT_PRESET, help="built-in town (name or name:seed) or .xodr path")
    c.add_argument("--frames", type=int, default=10_000, help="frames to record (default 10000)")
    c.add_argument("--seed", type=int, default=0, help="episode and driving-noise seed")
    c.add_argument("--envs", type=int, default=16, help="parallel environments (default 16)")
    c.add_argument("--every", type=int, default=10, help="record an env at most every N steps (default 10: 0.5 s)")
    c.add_argument("--threads", type=int, default=0, help="stepping threads (0 = all cores)")
    c.add_argument("--out", required=True, help="output directory (frames.npz, frames.png)")
    c.add_argument("--force", action="store_true", help="replace an existing OUT/frames.npz")
    c.add_argument("--quiet", action="store_true", help="no progress output")
    c.set_defaults(func=_vae_collect)
    t = vsub.add_parser(
        "train", help="train the VAE on collected frames",
        description="Trains the convolutional VAE (one-hot classes in, categorical reconstruction + KL) with a "
                    "seeded 10 % validation split and early stopping; writes OUT/vae.pt (the best epoch), "
                    "OUT/train_log.csv, OUT/train_state.pt (to --resume from) and OUT/recon.png (validation "
                    "frames above their reconstructions).")
    t.add_argument("--data", required=True, help="frame set from `coral vae collect` (DIR/frames.npz)")
    t.add_argument("--latent", type=int, default=None,
                   help="latent size (default 64, the CuRLA-inspired baseline's; 95 for E2E PPO)")
    t.add_argument("--max-epochs", type=int, default=None, help="epoch limit (default 100)")
    t.add_argument("--patience", type=int, default=None, help="epochs without improvement before stopping "
                                                              "(default 10)")
    t.add_argument("--batch-size", type=int, default=None, help="frames per step (default 100)")
    t.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    t.add_argument("--set", action="append", type=_parse_override, metavar="KEY=VALUE",
                   help="any other VAE setting, e.g. --set beta=0.5 or --set hflip=false")
    t.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default, all cores)")
    t.add_argument("--out", required=True, help="output directory (vae.pt, train_log.csv, recon.png)")
    t.add_argument("--force", action="store_true", help="replace an earlier run in OUT")
    t.add_argument("--resume", action="store_true",
                   help="continue the run in OUT after its last finished epoch (its train_state.pt), with its "
                        "settings; only --max-epochs may change")
    t.add_argument("--quiet", action="store_true", help="no progress output")
    t.set_defaults(func=_vae_train)


# -- coral export ---------------------------------------------------------------------


def _export(args: argparse.Namespace) -> int:
    from coral.export.onnx import export_onnx
    from coral.systems.models import resolve_model_dir

    d = resolve_model_dir(args.model).resolve()
    bins = args.lidar_bins
    if bins is None and not (d / "system.json").is_file():
        bins = model_lidar_bins(d, find_run_json(d))
    meta = export_onnx(d, Path(args.onnx), lidar_bins=bins)
    ins = ", ".join(f"{i['name']} {i['dtype']} {i['shape']}" for i in meta["coral.inputs"])
    print(f"wrote {args.onnx}: {meta['coral.system']} policy, inputs {ins} -> actions (steer, throttle, brake)")
    return 0


def _add_export_parser(sub: Any) -> None:
    x = sub.add_parser(
        "export", help="export a trained model's deterministic policy to ONNX",
        description="Writes one ONNX graph of the model's deterministic actor: the observation normalization of "
                    "vecnormalize.pkl baked in, actions clipped to the action box, and for a camera baseline the "
                    "VAE encoder inside (inputs: camera class ids and the non-image observation). Its metadata "
                    "holds what playing it needs (`coral eval --onnx`, or onnxruntime alone). Security (--model): "
                    + UNPICKLE_WARNING.replace("%", "%%") + "; the ONNX file written holds no code.")
    x.add_argument("--model", required=True, metavar="RUN_OR_CHECKPOINT_DIR",
                   help="a trained model: a run directory (its final/) or a directory holding model.zip; "
                        + UNPICKLE_WARNING.replace("%", "%%"))
    x.add_argument("--onnx", required=True, metavar="POLICY.onnx", help="output file")
    x.add_argument("--lidar-bins", type=int, default=None,
                   help="LiDAR bins, for a CORAL model saved without system.json (default: run.json or the "
                        "observation size)")
    x.set_defaults(func=_export)


# -- coral study ----------------------------------------------------------------------


def _add_study_parser(sub: Any) -> None:
    """``coral study run|status|report|collect``: a whole study from one study file (coral.studies)."""
    import os

    def run(args: argparse.Namespace) -> int:
        import signal

        from coral.studies.driver import run_study
        from coral.studies.spec import load_study

        study = load_study(args.study)
        backend: Any
        if args.ray is not None:
            from coral.studies.ray_backend import RayBackend

            backend = RayBackend(None if args.ray == "local" else args.ray)
        else:
            from coral.studies.local import LocalPool

            backend = LocalPool(args.jobs or os.cpu_count() or 1)
        # A terminated driver stops its jobs as Ctrl-C does.
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        try:
            counts = run_study(study, Path(args.out), backend, only=args.only,
                               log=None if args.quiet else lambda m: print(f"[study] {m}", file=sys.stderr, flush=True))
        finally:
            backend.close()
        print(", ".join(f"{n} {s}" for s, n in counts.items() if n))
        return 0 if counts["failed"] == counts["blocked"] == 0 else 1

    def status(args: argparse.Namespace) -> int:
        from coral.studies.collect import status_text

        print(status_text(Path(args.dir)))
        return 0

    def report(args: argparse.Namespace) -> int:
        from coral.studies.collect import study_report

        for p in study_report(Path(args.dir), Path(args.out)):
            print(p)
        return 0

    def collect(args: argparse.Namespace) -> int:
        from coral.studies.collect import collect as copy_small
        from coral.studies.jobs import load_jobs

        into = Path(args.into) if args.into else Path("results") / str(load_jobs(Path(args.dir))[0]["name"])
        files = copy_small(Path(args.dir), into, only=args.only or None)
        print(f"copied {len(files)} files into {into}")
        return 0

    s = sub.add_parser("study", help="run a whole study (arms x seeds, evaluations) from a study file, resumably",
                       description="A study file (configs/studies/*.toml) names arms, the training map, seeds and "
                                   "evaluations; `run` expands it into coral train / eval / vae jobs in DIR and runs "
                                   "those not done yet (see README, Studies).")
    ssub = s.add_subparsers(dest="study_command", required=True)
    r = ssub.add_parser("run", help="run the study's jobs that are not done (a rerun resumes)")
    r.add_argument("study", metavar="STUDY.toml", help="study file, e.g. configs/studies/paper.toml")
    r.add_argument("--out", required=True, metavar="DIR", help="study directory (runs/, evals/, vae/, jobs/)")
    r.add_argument("--jobs", type=_positive_int, default=None, help="jobs at once (default: the number of cores)")
    r.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the jobs as Ray tasks on the cluster at ADDRESS ('auto': the running one, 'local': a "
                        "new one on this machine); DIR must be a shared path; needs the 'ray' extra")
    r.add_argument("--only", action="append", default=[], metavar="GLOB",
                   help="run only the jobs whose names match GLOB (repeatable; e.g. 'train-coral-*' "
                        "'eval-coral-*'), and the jobs they depend on; `coral study status DIR` lists the names")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.set_defaults(func=run)
    st = ssub.add_parser("status", help="every job's status, attempts and wall time")
    st.add_argument("dir", metavar="DIR", help="study directory")
    st.set_defaults(func=status)
    rp = ssub.add_parser("report", help="the paper's tables over the study's runs and evaluations (coral report)")
    rp.add_argument("dir", metavar="DIR", help="study directory, or a copy made by `coral study collect`")
    rp.add_argument("--out", required=True, help="report directory")
    rp.set_defaults(func=report)
    c = ssub.add_parser("collect", help="copy the small files the report needs (no models, frames, logs)")
    c.add_argument("dir", metavar="DIR", help="study directory")
    c.add_argument("--into", default=None, help="destination (default: results/<study name>)")
    c.add_argument("--only", action="append", default=[], metavar="GLOB",
                   help="copy only the jobs whose names match GLOB (repeatable; not the jobs they depend on), "
                        "with the study's own files: what a second directory of the same study ran")
    c.set_defaults(func=collect)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="coral", description="CORAL on the coral driving simulator")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="drive the reference autopilot on a built-in town and print its metrics")
    d.add_argument("--town", default=DEFAULT_PRESET, choices=town_presets(), help="built-in town preset")
    d.add_argument("--town-seed", type=int, default=0, help="seed of the town generator")
    d.add_argument("--episodes", type=int, default=200, help="episodes to drive")
    d.add_argument("--envs", type=int, default=16, help="parallel environments")
    d.add_argument("--seed", type=int, default=0, help="episode sampling seed")
    d.set_defaults(func=_demo)

    t = sub.add_parser("train", help="train a CORAL policy (PPO, stage-aware reward, five-stage curriculum)")
    t.add_argument("--config", default=None, help="TOML config (default: configs/coral.toml, the paper's)")
    t.add_argument("--map", default=None, help=f"built-in town (name or name:seed) or .xodr path (default "
                   f"{DEFAULT_PRESET}; with --resume: the run's)")
    t.add_argument("--steps", type=_positive_int, default=None, help="total environment steps (default: config, 500k)")
    t.add_argument("--seed", type=int, default=None, help="training seed (default 0; with --resume: the run's)")
    t.add_argument("--envs", type=int, default=None, help="parallel environments (must divide 2048)")
    t.add_argument("--out", default=None, help="run directory (default: runs/<system>-<map>-seed<seed>; a config "
                   "other than configs/coral.toml adds its name: runs/coral-governor-<map>-seed<seed>)")
    t.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its newest checkpoint, with the run's settings (run.json, "
                        "config.json): options given must equal them")
    t.add_argument("--system", default=None, choices=SYSTEMS,
                   help="coral (default), or a camera baseline of the paper: e2e_ppo, curla_ppo")
    t.add_argument("--vae", default=None, metavar="VAE.pt",
                   help="frozen VAE of a camera baseline (`coral vae train`; latent 95 for e2e_ppo, 64 for curla_ppo)")
    t.add_argument("--set", action="append", type=_parse_override, metavar="KEY=VALUE",
                   help="override a config value, e.g. --set curriculum.reward_schedule=false")
    t.add_argument("--quiet", action="store_true", help="no progress output")
    t.set_defaults(func=_train)

    m = sub.add_parser("map", help="inspect a map: a built-in town or an OpenDRIVE file")
    msub = m.add_subparsers(dest="map_command", required=True)
    mi = msub.add_parser("info", help="roads, lanes by type, junctions, lights, size, load time")
    mi.add_argument("map", help="built-in town (name or name:seed) or .xodr path")
    mi.set_defaults(func=_map_info)
    mr = msub.add_parser("render", help="top-down picture of lanes, sidewalks, marks, lights and obstacles")
    mr.add_argument("map", help="built-in town (name or name:seed) or .xodr path")
    mr.add_argument("--out", default=None, help="output PNG")
    # coral 0.1 took the output as a second positional argument.
    mr.add_argument("legacy_out", nargs="?", default=None, help=argparse.SUPPRESS)
    mr.set_defaults(func=_map_render)

    e = sub.add_parser(
        "eval", help="evaluate a policy on fixed episode lists (the paper's protocol)",
        description="Plays each episode of a list once with a deterministic policy under the evaluation-mode "
                    "termination (goal, collision, 600-step stuck, 5000-step timeout) and writes per-episode "
                    "results and the paper's metrics. Reruns resume: finished episodes are not replayed.")
    _add_policy_flags(e, onnx=True)
    e.add_argument("--maps", default=None,
                   help=f"comma-separated maps: built-in towns ({', '.join(town_presets())}, NAME:SEED) or .xodr "
                        f"paths (default: {DEFAULT_PRESET}, or the map of --episodes)")
    src = e.add_mutually_exclusive_group()
    src.add_argument("--episodes", metavar="FILE", help="replay this episode list (JSON Lines) instead of sampling")
    src.add_argument("--n", type=int, default=100, help="episodes to sample per map (default 100)")
    e.add_argument("--d-min", type=float, default=None, help="shortest route, m (default: the stage's, 100 at Stage 4)")
    e.add_argument("--d-max", type=float, default=None, help="longest route, m (default: the stage's, 150 at Stage 4)")
    e.add_argument("--stage", type=int, default=4, help="curriculum stage whose off-route criterion and route "
                                                         "lengths apply (default 4)")
    e.add_argument("--config", default=None, help="CORAL config with the [[stage]] tables (default configs/coral.toml)")
    _add_traffic_flag(e)
    e.add_argument("--seed", type=int, default=0, help="episode sampling seed (and random-policy seed)")
    e.add_argument("--envs", type=int, default=16, help="parallel environments")
    e.add_argument("--threads", type=int, default=0, help="stepping threads (0 = all cores)")
    e.add_argument("--out", required=True, help="evaluation directory")
    e.add_argument("--redo", action="store_true", help="replay every episode, discarding earlier results")
    e.add_argument("--quiet", action="store_true", help="no progress output")
    e.set_defaults(func=_eval)

    r = sub.add_parser(
        "report", help="the paper's tables and learning curves from run and evaluation directories",
        description="SOURCES are training run directories (run.json; stage_evals/, progress.csv), evaluation "
                    "directories (summary.json) or RUN:EVAL pairs naming the run an evaluation belongs to. Runs "
                    "give the per-stage table and learning curves, evaluations the cross-town table. --factorial "
                    "and --lidar take evaluations of final models on one replayed list (EVAL with a run.json "
                    "inside, as `coral eval --model RUN` copies it, or RUN:EVAL) and give the ablation tables.")
    r.add_argument("sources", nargs="*", metavar="SOURCE", help="RUN, EVAL or RUN:EVAL")
    r.add_argument("--factorial", nargs="+", metavar="RUN:EVAL", help="reward x distance schedule ablation")
    r.add_argument("--lidar", nargs="+", metavar="RUN:EVAL", help="LiDAR bins ablation")
    r.add_argument("--config", default=None, help="CORAL config for the stage route lengths (default configs/coral.toml)")
    r.add_argument("--out", required=True, help="report directory")
    r.set_defaults(func=_report)

    v = sub.add_parser(
        "render", help="replay one episode with a policy and draw top-down frames",
        description="Replays an episode on one environment (evaluation mode) and writes PNG frames of a "
                    "vehicle-centred top-down view (lanes, marks, obstacles, lights, route, LiDAR sectors, HUD), "
                    "an overview.png of the whole route, and optionally a GIF and an MP4.")
    what = v.add_mutually_exclusive_group(required=True)
    what.add_argument("--episode", metavar="SPEC.json", help="one episode spec (JSON)")
    what.add_argument("--episodes", metavar="FILE", help="an episode list (JSON Lines); pick one with --index")
    v.add_argument("--index", type=int, default=0, help="episode of --episodes to replay (default 0)")
    v.add_argument("--map", default=None, help="map of the episode (default: from the episode's map name)")
    _add_policy_flags(v)
    v.add_argument("--stage", type=int, default=4, help="stage whose off-route criterion applies (default 4)")
    v.add_argument("--config", default=None, help="CORAL config with the [[stage]] tables")
    _add_traffic_flag(v)
    v.add_argument("--seed", type=int, default=0, help="random-policy seed")
    v.add_argument("--out", required=True, help="output directory (frames/, overview.png, replay.gif, replay.mp4)")
    v.add_argument("--every", type=int, default=4, help="draw every N-th step (default 4: 5 frames per second "
                                                         "of driving)")
    v.add_argument("--size", type=int, default=640, help="frame size, pixels (default 640)")
    v.add_argument("--view-m", type=float, default=60.0, help="width of the vehicle-centred view, m (default 60)")
    v.add_argument("--overview", action="store_true", help="frames show the whole route instead of following "
                                                           "the vehicle")
    v.add_argument("--gif", action="store_true", help="also write replay.gif")
    v.add_argument("--mp4", action="store_true", help="also write replay.mp4 (imageio-ffmpeg)")
    v.add_argument("--quiet", action="store_true", help="no progress output")
    v.set_defaults(func=_render)

    _add_vae_parser(sub)
    _add_probe_parser(sub)
    _add_export_parser(sub)
    _add_study_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from coral.evaluation.metrics import ResultError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (CoralError, FileNotFoundError, FileExistsError, ResultError) as e:
        print(f"coral: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("coral: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
