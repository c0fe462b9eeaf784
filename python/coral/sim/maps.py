"""Resolving map arguments: a built-in town preset name (optionally
``name:seed``) or a path to an OpenDRIVE ``.xodr`` file."""

from __future__ import annotations

from pathlib import Path

from coral._sim import ConfigError, World, town_presets


def load_world(spec: str) -> World:
    """`grid`, `grid:3` (preset and town seed) or a path to a .xodr file."""
    name, _, seed = spec.partition(":")
    if name in town_presets():
        try:
            return World.town(name, int(seed) if seed else 0)
        except ValueError:
            raise ConfigError(f"map {spec!r}: town seed {seed!r} is not an integer") from None
    path = Path(spec)
    if path.suffix.lower() == ".xodr":
        return World.from_xodr(path)
    raise ConfigError(f"map {spec!r}: not a built-in town ({', '.join(town_presets())}) nor a .xodr file")
