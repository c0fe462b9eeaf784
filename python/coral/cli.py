"""The `coral` command line."""

from __future__ import annotations

import argparse
import sys

from coral._sim import DEFAULT_PRESET, CoralError, town_presets


def _demo(args: argparse.Namespace) -> int:
    from coral.autopilot import demo

    demo(args.town, args.town_seed, args.episodes, args.envs, args.seed)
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
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CoralError as e:
        print(f"coral: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("coral: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
