"""The `coral` command line."""

from __future__ import annotations

import argparse
import sys

from coral._sim import DEFAULT_PRESET, CoralError, town_presets


def _demo(args: argparse.Namespace) -> int:
    from coral.autopilot import demo

    demo(args.town, args.town_seed, args.episodes, args.envs, args.seed)
    return 0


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


def _train(args: argparse.Namespace) -> int:
    from pathlib import Path

    from coral.config import load_config
    from coral.train import RunSpec, train

    cfg = load_config(args.config, dict(args.set or []))
    out = Path(args.out) if args.out else Path("runs") / f"coral-{Path(args.map).stem}-seed{args.seed}"
    final = train(RunSpec(config=cfg, map=args.map, out=out, seed=args.seed, total_steps=args.steps,
                          n_envs=args.envs, resume=args.resume, progress=not args.quiet))
    print(f"model: {final}")
    return 0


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
    t.add_argument("--map", default=DEFAULT_PRESET, help="built-in town (name or name:seed) or .xodr path")
    t.add_argument("--steps", type=int, default=None, help="total environment steps (default: config, 500k)")
    t.add_argument("--seed", type=int, default=0, help="training seed")
    t.add_argument("--envs", type=int, default=None, help="parallel environments (must divide 2048)")
    t.add_argument("--out", default=None, help="run directory (default: runs/coral-<map>-seed<seed>)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    t.add_argument("--set", action="append", type=_parse_override, metavar="KEY=VALUE",
                   help="override a config value, e.g. --set curriculum.reward_schedule=false")
    t.add_argument("--quiet", action="store_true", help="no progress output")
    t.set_defaults(func=_train)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (CoralError, FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"coral: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("coral: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
