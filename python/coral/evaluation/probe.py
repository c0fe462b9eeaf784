"""Does a policy use its LiDAR histogram? A counterfactual probe.

The probe plays an evaluation list exactly as ``coral eval`` does (same
episodes, same deterministic actions, same trajectories) and, on every
step, asks the policy two more questions about this very state: what would
it do if its histogram showed the static scene alone (the simulator's scan
from the same pose with the other road users taken out), and what if it
saw nothing at all (every bin 1.0)? The first gap is what the vehicles and
pedestrians in the histogram change in the decision, the second what the
histogram as a whole does. Both are reported by the distance to the
nearest agent ahead on the route (the simulator's ``agent_ahead_distance``,
which the policy never sees) and over the last seconds before each
collision with a vehicle: a policy that uses the histogram to keep its
distance slows down, when something is close ahead, more than it would
without the agents in view.

The speed command is ``throttle - brake`` (in [-1, 1]; negative: braking);
the steer is reported as a mean absolute difference.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import numpy.typing as npt

from coral._sim import BatchEnv, ConfigError, World
from coral.common.atomic import write_text
from coral.common.progress import Progress
from coral.evaluation.protocol import act, evaluate
from coral.evaluation.tables import Column, Table
from coral.sim.layout import ObservationLayout
from coral.sim.quantities import QUANTITY
from coral.systems.models import PolicyFn

#: Bands of the bumper distance to the nearest agent ahead on the route, m
#: (the LiDAR's range is 30 m); steps with no agent ahead (or one beyond
#: the last band) form the band "none within 30 m".
BANDS_M: tuple[tuple[float, float], ...] = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 30.0))
NONE_BAND = "none within 30 m"

#: The window before a collision with a vehicle that the probe looks at, s.
PRE_COLLISION_S = 2.0

#: The probe file's format version.
FORMAT = 1


def band_label(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} m"


def pre_collision_label() -> str:
    return f"last {PRE_COLLISION_S:g} s before hitting a vehicle"


#: The counterfactual inputs, by name: the LiDAR stream with the other road
#: users taken out (the static scene's scan from the same pose), and blind.
VARIANTS = ("no_agents", "blind")


@dataclass
class _Sums:
    """Running sums of one band: steps, the speed command as seen and under
    each counterfactual, and the mean absolute change of speed command and
    steer under each."""

    steps: int = 0
    seen: float = 0.0
    other: dict[str, float] = field(default_factory=lambda: dict.fromkeys(VARIANTS, 0.0))
    abs_speed: dict[str, float] = field(default_factory=lambda: dict.fromkeys(VARIANTS, 0.0))
    abs_steer: dict[str, float] = field(default_factory=lambda: dict.fromkeys(VARIANTS, 0.0))

    def add(self, seen: npt.NDArray[np.float64], others: Mapping[str, npt.NDArray[np.float64]]) -> None:
        """``seen`` and each of ``others``: ``(k, 3)`` actions (steer, throttle, brake)."""
        if not len(seen):
            return
        cmd = seen[:, 1] - seen[:, 2]
        self.steps += len(seen)
        self.seen += float(cmd.sum())
        for v, a in others.items():
            c = a[:, 1] - a[:, 2]
            self.other[v] += float(c.sum())
            self.abs_speed[v] += float(np.abs(cmd - c).sum())
            self.abs_steer[v] += float(np.abs(seen[:, 0] - a[:, 0]).sum())

    def row(self, band: str) -> dict[str, Any]:
        n = self.steps

        def mean(x: float) -> float:
            return x / n if n else math.nan

        out: dict[str, Any] = {"band": band, "steps": n, "speed_cmd_seen": mean(self.seen)}
        for v in VARIANTS:
            out[f"speed_cmd_{v}"] = mean(self.other[v])
            out[f"effect_{v}"] = mean(self.seen - self.other[v])
            out[f"abs_speed_cmd_diff_{v}"] = mean(self.abs_speed[v])
            out[f"abs_steer_diff_{v}"] = mean(self.abs_steer[v])
        return out


Actions = npt.NDArray[np.float64]


@dataclass
class LidarProbe:
    """The probe's step hook (:func:`coral.evaluation.protocol.evaluate`'s
    ``on_step``) and its per-band sums."""

    policy: PolicyFn
    lidar: slice
    dt_s: float
    bands: dict[str, _Sums] = field(default_factory=dict)
    #: Per playing episode (list index): its last ``PRE_COLLISION_S`` of
    #: steps' actions (seen, and under each counterfactual).
    recent: dict[int, deque[tuple[Actions, dict[str, Actions]]]] = field(default_factory=dict)
    pre_collision: _Sums = field(default_factory=_Sums)
    vehicle_collisions: int = 0

    def __post_init__(self) -> None:
        for lo, hi in BANDS_M:
            self.bands[band_label(lo, hi)] = _Sums()
        self.bands[NONE_BAND] = _Sums()
        self.window = max(1, round(PRE_COLLISION_S / self.dt_s))

    def on_step(self, env: BatchEnv, rows: Sequence[int], indices: Sequence[int], obs: npt.NDArray[np.float32],
                actions: npt.NDArray[np.float32]) -> None:
        inputs = {v: np.array(obs, dtype=np.float32, copy=True) for v in VARIANTS}
        inputs["no_agents"][:, self.lidar] = env.static_lidar(list(rows))
        inputs["blind"][:, self.lidar] = 1.0
        others = {v: act(self.policy, o).astype(np.float64) for v, o in inputs.items()}
        seen = np.asarray(actions, dtype=np.float64)
        d = env.quantities()[list(rows), QUANTITY["agent_ahead_distance"]].astype(np.float64)
        placed = np.zeros(len(rows), dtype=bool)
        for lo, hi in BANDS_M:
            m = (d >= lo) & (d < hi)
            self.bands[band_label(lo, hi)].add(seen[m], {v: a[m] for v, a in others.items()})
            placed |= m
        self.bands[NONE_BAND].add(seen[~placed], {v: a[~placed] for v, a in others.items()})
        for k, i in enumerate(indices):
            buf = self.recent.setdefault(i, deque(maxlen=self.window))
            buf.append((seen[k], {v: a[k] for v, a in others.items()}))

    def on_result(self, r: Mapping[str, Any]) -> None:
        buf = self.recent.pop(int(r["index"]), deque())
        if r.get("reason") == "collision" and r.get("collision_kind") == "vehicle" and buf:
            self.vehicle_collisions += 1
            self.pre_collision.add(np.array([b[0] for b in buf]),
                                   {v: np.array([b[1][v] for b in buf]) for v in VARIANTS})

    def rows(self) -> list[dict[str, Any]]:
        out = [s.row(b) for b, s in self.bands.items()]
        out.append({**self.pre_collision.row(pre_collision_label()), "collisions": self.vehicle_collisions})
        return out


def probe_lidar(policy: PolicyFn, world: World, episodes: Sequence[str], *, config: Mapping[str, Any],
                stage: Mapping[str, Any] | None = None, n_envs: int = 16, threads: int = 0,
                progress: Progress | None = None) -> dict[str, Any]:
    """Plays ``episodes`` with ``policy`` (as :func:`evaluate`) and returns
    the probe's rows (one per distance band, then the pre-collision window)
    and the episodes' results."""
    if getattr(policy, "observer", None) is not None:
        raise ConfigError("probe: the policy builds its own observations (a camera baseline); the LiDAR probe "
                          "needs a policy on the simulator's vector (CORAL)")
    layout = ObservationLayout.for_env({**getattr(policy, "env_config", {}), **dict(config)})
    if layout.n_lidar == 0:
        raise ConfigError("probe: the policy has no LiDAR stream (lidar.n_bins = 0)")
    dt_s = float(json.loads(_default_config())["vehicle"]["dt_s"])
    probe = LidarProbe(policy, layout.stream("lidar"), dt_s)
    results = evaluate(policy, world, episodes, stage=stage, n_envs=n_envs, config=config, threads=threads,
                       on_step=probe.on_step, on_result=probe.on_result,
                       progress=progress)
    return {"rows": probe.rows(), "results": results}


def _default_config() -> str:
    from coral._sim import default_config

    return default_config()


# -- the probe file and its table --------------------------------------------------


def write_probe(out: Path, doc: Mapping[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "probe.json", json.dumps(doc, indent=1, sort_keys=True) + "\n")


def read_probe(d: Path) -> dict[str, Any]:
    p = d / "probe.json" if d.is_dir() else d
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no probe file (write one with `coral probe run`)") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: not JSON ({e.msg})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("rows"), list):
        raise ConfigError(f"{p}: not a probe file of format {FORMAT}")
    return doc


def _signed(v: float) -> str:
    return f"{v:+.3f}" if math.isfinite(v) else "—"


def band_keys() -> dict[str, str]:
    """Short names of the bands (``coral probe report --band``) -> their labels."""
    keys = {f"{lo:g}-{hi:g}": band_label(lo, hi) for lo, hi in BANDS_M}
    return {**keys, "none": NONE_BAND, "pre-collision": pre_collision_label()}


def probe_table(docs: Sequence[tuple[str, Mapping[str, Any]]], bands: Sequence[str] | None = None) -> Table:
    """One row per (policy, band) of the probe files ``docs`` (label, doc);
    ``bands``: only these (short names of :func:`band_keys`), in the files'
    order."""
    keys = band_keys()
    unknown = [b for b in bands or [] if b not in keys]
    if unknown:
        raise ConfigError(f"probe bands {unknown}: expected some of {', '.join(keys)}")
    keep = {keys[b] for b in bands} if bands else set(keys.values())
    cols = [Column("policy", "Policy", align="left"), Column("band", "Agent ahead", align="left"),
            Column("steps", "Steps"),
            Column("speed_cmd_seen", "Speed cmd", fmt=_signed),
            Column("effect_no_agents", "Effect of the agents", fmt=_signed),
            Column("effect_blind", "Effect of the histogram", fmt=_signed),
            Column("abs_speed_cmd_diff_no_agents", "|Δ speed cmd|, agents", 3),
            Column("abs_speed_cmd_diff_blind", "|Δ speed cmd|, histogram", 3),
            Column("abs_steer_diff_no_agents", "|Δ steer|, agents", 3),
            Column("abs_steer_diff_blind", "|Δ steer|, histogram", 3)]
    rows = []
    for label, doc in docs:
        for r in doc["rows"]:
            if r["band"] not in keep:
                continue
            band = r["band"] if "collisions" not in r else f"{r['band']} ({r['collisions']} collisions)"
            rows.append({**r, "policy": label, "band": band})
    notes = [
        "The LiDAR probe (`coral probe run`): the evaluation list played as `coral eval` plays it; on every "
        "step the policy is also asked for its action at the same state with two other LiDAR streams: the "
        "static scene's scan from the same pose (the other road users taken out) and a blind one (every bin "
        "1.0: nothing within the 30 m range, a state it never met in training). Speed cmd: throttle − brake, "
        "mean over the band's steps (negative: braking). Effect of the agents: the speed command as played "
        "minus the one without the road users in the histogram (negative: seeing them makes it slow down); "
        "effect of the histogram: as played minus blind. |Δ|: mean absolute change of the speed command and "
        "of the steer. Bands: bumper distance to the nearest agent ahead on the route (vehicle or pedestrian; "
        f"the policy does not observe it); the last row is the last {PRE_COLLISION_S:g} s of every episode "
        "that ended by hitting a vehicle.",
    ]
    return Table("lidar_probe", "LiDAR probe: the action with the histogram and without it", cols, rows, notes)
