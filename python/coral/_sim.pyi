"""Type stubs of the compiled simulator module (crates/coral-py)."""

import os
from typing import Any, Sequence, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "CoralError",
    "ConfigError",
    "MapError",
    "EpisodeError",
    "NoRouteError",
    "InputError",
    "ParseError",
    "World",
    "BatchEnv",
    "town_presets",
    "quantity_names",
    "termination_reasons",
    "camera_classes",
    "observation_layout",
    "default_config",
    "check_config",
    "benchmark_traffic",
    "derive_seed",
    "collision_kinds",
    "_after_fork_in_child",
    "DEFAULT_PRESET",
    "N_QUANTITIES",
    "__version__",
]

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

@final
class World:
    """A road map with its static scene, shared by environments."""

    @staticmethod
    def town(preset: str = ..., seed: int = 0) -> World:
        """A built-in procedural town (see `town_presets()`)."""
    @staticmethod
    def from_xodr(path: str | os.PathLike[str], options: str = "{}") -> World:
        """An OpenDRIVE map; `options` is JSON of the loader options (lights:
        auto | from_file | synthesize | off, scene_seed, synthesize_scene,
        derive_sidewalks, sample_step_m)."""
    @property
    def name(self) -> str: ...
    @property
    def load_time_s(self) -> float:
        """Seconds it took to build the map and its scene."""
    def info(self) -> dict[str, Any]:
        """Lanes by type, junctions, lights, obstacles and bounds of the map."""
    def geometry(self) -> dict[str, Any]:
        """Lanes, junction outlines, lights and obstacles (JSON) for drawing."""
    def sample_episodes(self, n: int, d_min_m: float, d_max_m: float, seed: int = 0) -> list[str]:
        """`n` episode specs (JSON) with route lengths in [d_min_m, d_max_m]."""
    def render_camera(self, x: float, y: float, yaw: float, config: str = "{}") -> npt.NDArray[np.uint8]:
        """One (height, width) semantic camera frame (class ids, see
        `camera_classes()`) of a vehicle whose body centre is at (x, y) m with
        heading `yaw` rad; `config` is JSON of the camera config section."""

@final
class BatchEnv:
    """N environments stepped in parallel in Rust.

    The arrays returned by `obs()`, `terminal_obs()`, `quantities()`, `done()`,
    `reasons()`, `camera()` and `terminal_camera()` are allocated once and
    overwritten by every step: copy what you keep.
    """

    def __new__(
        cls,
        world: World,
        n_envs: int,
        config: str = "{}",
        seed: int = 0,
        threads: int = 0,
        episodes: list[str] | None = None,
        loop: bool = False,
    ) -> BatchEnv:
        """`episodes`: episode specs (JSON) to play instead of sampling; env
        i plays a contiguous block of `(len + i) // n_envs` entries in order
        (the counts stable-baselines3's `evaluate_policy` expects), once, or
        over and over with `loop=True`."""
    @property
    def n_envs(self) -> int: ...
    @property
    def obs_dim(self) -> int: ...
    def reset(self, seed: int | None = None) -> None:
        """Starts a new episode in every env; with `seed`, restarts each env's
        episode stream (sampling from base seed `seed`, a list from the start
        of each env's block). Without, an episode not stepped yet (just
        started) is kept; the others go on to their stream's next one."""
    def step(self, actions: npt.NDArray[np.float32]) -> int:
        """Steps every env with a C-contiguous float32 (n_envs, 3) array;
        returns how many episodes ended on this step."""
    def obs(self) -> npt.NDArray[np.float32]: ...
    def terminal_obs(self) -> npt.NDArray[np.float32]: ...
    def quantities(self) -> npt.NDArray[np.float32]: ...
    def done(self) -> npt.NDArray[np.uint8]: ...
    def reasons(self) -> npt.NDArray[np.uint8]: ...
    def camera(self) -> npt.NDArray[np.uint8]:
        """(n_envs, height, width) semantic camera frames (class ids); raises
        ConfigError when the camera is disabled."""
    def terminal_camera(self) -> npt.NDArray[np.uint8]:
        """Last camera frames of the episodes that ended on the last step."""
    def active(self) -> list[bool]: ...
    def started(self) -> list[int]:
        """Per env, how many episodes it has started (its stream position)."""
    def restore(self, i: int, started: int, episode: str, actions: npt.NDArray[np.float32],
                stages: list[tuple[int, str]] = ...) -> None:
        """Puts env i back to step len(actions) of `episode`, the
        `started`-th episode of its stream, by replaying `actions` ((k, 3)
        float32, as stepped); `stages`: (replayed step, stage JSON) pairs in
        force from that step on (empty: the current stage throughout)."""
    def list_index(self) -> list[int | None]:
        """Per env, the list position of the episode it plays (None when
        sampling or idle)."""
    def summaries(self) -> list[dict[str, Any] | None]: ...
    def episode(self, i: int) -> str | None: ...
    def poses(self) -> npt.NDArray[np.float64]:
        """(n_envs, 3) vehicle poses: x, y in metres, yaw in radians."""
    def terminal_poses(self) -> npt.NDArray[np.float64]:
        """(n_envs, 3) poses the last finished episodes ended with (valid
        where `done()` is non-zero)."""
    def agent_poses(self, i: int) -> npt.NDArray[np.float64]:
        """(n_agents, 7) other road users of env i: x, y (m), yaw (rad),
        length, width (m), speed (m/s), kind (1 = vehicle, 2 = pedestrian: a
        circle of diameter length = width, yaw its walking direction)."""
    def terminal_agent_poses(self, i: int) -> npt.NDArray[np.float64]:
        """`agent_poses` at the end of env i's last finished episode (valid
        where `done()` is non-zero)."""
    def static_lidar(self, rows: Sequence[int]) -> npt.NDArray[np.float32]:
        """The LiDAR bins of each env of `rows` at its pose now against the
        static scene alone (no other road user), (len(rows), n_bins)."""
    def light_states(self, i: int) -> list[int]:
        """State of every light for env i: 1 green, 2 yellow, 3 red."""
    def set_stage(self, stage: str) -> None:
        """Sets the curriculum stage parameters (JSON) of every env."""
    def autopilot_actions(self) -> npt.NDArray[np.float32]:
        """The reference autopilot's (n_envs, 3) actions for the current state."""

def town_presets() -> list[str]: ...
def quantity_names() -> list[str]: ...
def termination_reasons() -> list[tuple[int, str]]: ...
def collision_kinds() -> list[tuple[int, str]]: ...
def camera_classes() -> list[str]: ...
def observation_layout(n_lidar: int = 64, stop_line_distance: bool = False) -> list[dict[str, Any]]: ...
def default_config() -> str: ...
def benchmark_traffic() -> str:
    """coral-traffic v1's traffic table (`TrafficConfig::benchmark()`) as
    JSON, every field."""
def check_config(config: str) -> None:
    """Parses and checks an environment config (JSON) as `BatchEnv` does;
    raises ParseError (bad JSON, unknown key) or ConfigError (a value out
    of range, naming the field)."""
def _after_fork_in_child() -> None: ...
def derive_seed(seed: int, domain: str, index: int) -> int:
    """The seed of stream `index` of `domain` (e.g. "train", "stage_eval")
    under run seed `seed`; streams of different seeds, domains or indices
    are unrelated."""
