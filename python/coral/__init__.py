"""coral: CORAL (curriculum-optimized reward adaptation for LiDAR-based
goal-directed urban driving) on a fast Rust driving simulator.

The compiled core lives in :mod:`coral._sim`; this package re-exports its
public names.
"""

from coral._sim import (
    DEFAULT_PRESET,
    N_QUANTITIES,
    BatchEnv,
    ConfigError,
    CoralError,
    EpisodeError,
    InputError,
    MapError,
    NoRouteError,
    ParseError,
    World,
    __version__,
    default_config,
    observation_layout,
    quantity_names,
    termination_reasons,
    town_presets,
)

__all__ = [
    "DEFAULT_PRESET",
    "N_QUANTITIES",
    "BatchEnv",
    "ConfigError",
    "CoralError",
    "EpisodeError",
    "InputError",
    "MapError",
    "NoRouteError",
    "ParseError",
    "World",
    "__version__",
    "default_config",
    "observation_layout",
    "quantity_names",
    "termination_reasons",
    "town_presets",
]
