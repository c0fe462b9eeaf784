"""Type stubs of the compiled simulator module (crates/coral-py)."""

from typing import Any

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_PRESET: str
N_QUANTITIES: int

class CoralError(Exception):
    """Base class of every error raised by coral."""

class ConfigError(CoralError):
    """A configuration value is missing, unknown or out of range."""

class MapError(CoralError):
    """A road map is invalid or an unknown map was requested."""

class EpisodeError(CoralError):
    """An episode could not be sampled, or an episode spec is invalid."""

class NoRouteError(EpisodeError):
    """No route joins the requested start and goal."""

class InputError(CoralError):
    """A per-step input (actions, buffers) is invalid."""

class ParseError(CoralError):
    """A JSON document (config, episode) could not be parsed."""

class World:
    """A road map with its static scene, shared by environments."""

    @staticmethod
    def town(preset: str = ..., seed: int = 0) -> World:
        """A built-in procedural town (see `town_presets()`)."""
    @property
    def name(self) -> str: ...
    def info(self) -> dict[str, Any]:
        """Lanes by type, junctions, lights, obstacles and bounds of the map."""
    def sample_episodes(self, n: int, d_min_m: float, d_max_m: float, seed: int = 0) -> list[str]:
        """`n` episode specs (JSON) with route lengths in [d_min_m, d_max_m]."""

class BatchEnv:
    """N environments stepped in parallel in Rust.

    The arrays returned by `obs()`, `terminal_obs()`, `quantities()`, `done()`
    and `reasons()` are allocated once and overwritten by every step: copy
    what you keep.
    """

    def __init__(
        self,
        world: World,
        n_envs: int,
        config: str = "{}",
        seed: int = 0,
        threads: int = 0,
        episodes: list[str] | None = None,
    ) -> None: ...
    @property
    def n_envs(self) -> int: ...
    @property
    def obs_dim(self) -> int: ...
    def reset(self, seed: int | None = None) -> None:
        """Restarts every env (from base seed `seed` when given)."""
    def step(self, actions: npt.NDArray[np.float32]) -> None:
        """Steps every env with a C-contiguous float32 (n_envs, 3) array."""
    def obs(self) -> npt.NDArray[np.float32]: ...
    def terminal_obs(self) -> npt.NDArray[np.float32]: ...
    def quantities(self) -> npt.NDArray[np.float32]: ...
    def done(self) -> npt.NDArray[np.uint8]: ...
    def reasons(self) -> npt.NDArray[np.uint8]: ...
    def active(self) -> list[bool]: ...
    def summaries(self) -> list[dict[str, Any] | None]: ...
    def episode(self, i: int) -> str | None: ...
    def set_stage(self, stage: str) -> None:
        """Sets the curriculum stage parameters (JSON) of every env."""
    def autopilot_actions(self) -> npt.NDArray[np.float32]:
        """The reference autopilot's (n_envs, 3) actions for the current state."""

def town_presets() -> list[str]: ...
def quantity_names() -> list[str]: ...
def termination_reasons() -> list[tuple[int, str]]: ...
def observation_layout(n_lidar: int = 64) -> list[dict[str, Any]]: ...
def default_config() -> str: ...
