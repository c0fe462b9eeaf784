"""What does a policy do with an input? Counterfactual probes.

A probe plays an evaluation list exactly as ``coral eval`` does (same
episodes, same deterministic actions, same trajectories) and, on every
step, asks the policy again about this very state with one of its inputs
changed: the answer as played minus the counterfactual one is what that
input changes in the decision. The gaps are reported by bands of a
simulator quantity the policy does not observe, and over the last seconds
before an event it should have avoided.

- ``lidar``: the histogram with the other road users taken out (the
  simulator's scan of the static scene from the same pose, a stream the
  policy meets in every static episode) and blind (every bin 1.0, a state
  it never met); bands: the bumper distance to the nearest agent ahead on
  the route (``agent_ahead_distance``); event: hitting a vehicle. A policy
  that keeps its distance because of what the histogram shows slows down,
  with an agent close ahead, more than without the agents in view.
- ``light``: the rules block with the light ahead shown green instead of
  red (light state one-hot and stop-zone flag; the distance to the light
  stays); bands: the distance to the red light's stop line
  (``stop_line_distance``, red steps only); event: running a red light. A
  policy that stops because the light is red slows down, near the line,
  more than it would on green.

The speed command is ``throttle - brake`` (in [-1, 1]; negative: braking);
the steer is reported as a mean absolute difference.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
import numpy.typing as npt

from coral._sim import BatchEnv, ConfigError, World, default_config
from coral.common.atomic import write_text
from coral.common.progress import Progress
from coral.evaluation.protocol import act, evaluate
from coral.evaluation.tables import Column, Table
from coral.sim.layout import ObservationLayout
from coral.sim.quantities import QUANTITY
from coral.systems.models import PolicyFn

#: The window before an event (a collision, a red light run), s.
PRE_EVENT_S = 2.0

#: The probe file's format version.
FORMAT = 2

Actions = npt.NDArray[np.float64]
Obs = npt.NDArray[np.float32]


def band_label(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} m"


#: The LiDAR probe's bands: bumper distance to the agent ahead, m (the
#: LiDAR's range is 30 m; farther, or none, is the band "none").
AGENT_BANDS_M: tuple[tuple[float, float], ...] = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 30.0))
#: The light probe's bands: distance to a red light's stop line, m.
STOP_BANDS_M: tuple[tuple[float, float], ...] = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 50.0))


@dataclass
class _Sums:
    """Running sums of one band: steps, the speed command as played and
    under each counterfactual, and the absolute changes of speed command
    and steer under each."""

    variants: tuple[str, ...]
    steps: int = 0
    seen: float = 0.0
    other: dict[str, float] = field(default_factory=dict)
    abs_speed: dict[str, float] = field(default_factory=dict)
    abs_steer: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for d in (self.other, self.abs_speed, self.abs_steer):
            d.update(dict.fromkeys(self.variants, 0.0))

    def add(self, seen: Actions, others: Mapping[str, Actions]) -> None:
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
        for v in self.variants:
            out[f"speed_cmd_{v}"] = mean(self.other[v])
            out[f"effect_{v}"] = mean(self.seen - self.other[v])
            out[f"abs_speed_cmd_diff_{v}"] = mean(self.abs_speed[v])
            out[f"abs_steer_diff_{v}"] = mean(self.abs_steer[v])
        return out


class Probe:
    """One kind of counterfactual probe: its changed inputs (``VARIANTS``,
    with the table's words for each), its bands and its event. The step
    hook (:func:`coral.evaluation.protocol.evaluate`'s ``on_step``) and
    ``on_result`` accumulate the per-band sums."""

    KIND: ClassVar[str]
    TITLE: ClassVar[str]
    #: Counterfactual name -> (what the effect column is the effect of, its short name).
    VARIANTS: ClassVar[dict[str, tuple[str, str]]]
    #: Short band names (``coral probe report --band``) -> labels, in table order.
    BANDS: ClassVar[dict[str, str]]
    #: Short name and label of the window before the event.
    EVENT: ClassVar[tuple[str, str]]
    NOTE: ClassVar[str]

    def __init__(self, policy: PolicyFn, layout: ObservationLayout, dt_s: float) -> None:
        self.policy = policy
        names = tuple(self.VARIANTS)
        self.sums = {label: _Sums(names) for label in self.BANDS.values()}
        self.pre_event = _Sums(names)
        self.events = 0
        self.window = max(1, round(PRE_EVENT_S / dt_s))
        #: Per playing episode (list index): its last PRE_EVENT_S of actions.
        self.recent: dict[int, deque[tuple[Actions, dict[str, Actions]]]] = {}

    # -- what a kind defines ---------------------------------------------

    def inputs(self, env: BatchEnv, rows: Sequence[int], obs: Obs) -> dict[str, Obs]:
        raise NotImplementedError

    def band_of(self, q: npt.NDArray[np.float32]) -> list[str | None]:
        """Each row's band label (None: in none of them) from its quantities."""
        raise NotImplementedError

    def event_on_step(self, q: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
        """Rows whose last step was the event (seen in the quantities)."""
        return np.zeros(len(q), dtype=bool)

    def event_on_result(self, r: Mapping[str, Any]) -> bool:
        """Whether an episode ended by the event."""
        return False

    # -- the hooks -----------------------------------------------------------

    def on_step(self, env: BatchEnv, rows: Sequence[int], indices: Sequence[int], obs: Obs,
                actions: npt.NDArray[np.float32]) -> None:
        q = env.quantities()[list(rows)]
        for row in np.flatnonzero(self.event_on_step(q)):
            self._event(self.recent.pop(indices[int(row)], deque()))
        others = {v: act(self.policy, o).astype(np.float64) for v, o in self.inputs(env, rows, obs).items()}
        seen = np.asarray(actions, dtype=np.float64)
        bands = self.band_of(q)
        for label, s in self.sums.items():
            m = np.array([b == label for b in bands], dtype=bool)
            s.add(seen[m], {v: a[m] for v, a in others.items()})
        for k, i in enumerate(indices):
            buf = self.recent.setdefault(i, deque(maxlen=self.window))
            buf.append((seen[k], {v: a[k] for v, a in others.items()}))

    def on_result(self, r: Mapping[str, Any]) -> None:
        buf = self.recent.pop(int(r["index"]), deque())
        if self.event_on_result(r):
            self._event(buf)

    def _event(self, buf: deque[tuple[Actions, dict[str, Actions]]]) -> None:
        if buf:
            self.events += 1
            self.pre_event.add(np.array([b[0] for b in buf]), {v: np.array([b[1][v] for b in buf]) for v in self.VARIANTS})

    def rows(self) -> list[dict[str, Any]]:
        out = [s.row(label) for label, s in self.sums.items()]
        out.append({**self.pre_event.row(self.EVENT[1]), "events": self.events})
        return out


class LidarProbe(Probe):
    KIND = "lidar"
    TITLE = "LiDAR probe: the action with the histogram and without it"
    VARIANTS = {"no_agents": ("the agents", "agents"), "blind": ("the histogram", "histogram")}
    BANDS = {**{f"{lo:g}-{hi:g}": band_label(lo, hi) for lo, hi in AGENT_BANDS_M}, "none": "none within 30 m"}
    EVENT = ("pre-collision", f"last {PRE_EVENT_S:g} s before hitting a vehicle")
    NOTE = ("The LiDAR probe (`coral probe run --kind lidar`): the evaluation list played as `coral eval` plays "
            "it; on every step the policy is also asked for its action at the same state with two other LiDAR "
            "streams: the static scene's scan from the same pose (the other road users taken out) and a blind "
            "one (every bin 1.0: nothing within the 30 m range, a state it never met in training). Speed cmd: "
            "throttle − brake, mean over the band's steps (negative: braking). Effect of the agents: the speed "
            "command as played minus the one without the road users in the histogram (negative: seeing them "
            "makes it slow down); effect of the histogram: as played minus blind. |Δ|: mean absolute change of "
            "the speed command and of the steer. Bands: bumper distance to the nearest agent ahead on the route "
            "(vehicle or pedestrian; the policy does not observe it); the last row is the last "
            f"{PRE_EVENT_S:g} s of every episode that ended by hitting a vehicle.")

    def __init__(self, policy: PolicyFn, layout: ObservationLayout, dt_s: float) -> None:
        if layout.n_lidar == 0:
            raise ConfigError("probe: the policy has no LiDAR stream (lidar.n_bins = 0)")
        super().__init__(policy, layout, dt_s)
        self.lidar = layout.stream("lidar")

    def inputs(self, env: BatchEnv, rows: Sequence[int], obs: Obs) -> dict[str, Obs]:
        out = {v: np.array(obs, dtype=np.float32, copy=True) for v in self.VARIANTS}
        out["no_agents"][:, self.lidar] = env.static_lidar(list(rows))
        out["blind"][:, self.lidar] = 1.0
        return out

    def band_of(self, q: npt.NDArray[np.float32]) -> list[str | None]:
        d = q[:, QUANTITY["agent_ahead_distance"]].astype(np.float64)
        out: list[str | None] = [self.BANDS["none"]] * len(d)
        for (lo, hi), label in zip(AGENT_BANDS_M, self.BANDS.values()):
            for k in np.flatnonzero((d >= lo) & (d < hi)):
                out[int(k)] = label
        return out

    def event_on_result(self, r: Mapping[str, Any]) -> bool:
        return r.get("reason") == "collision" and r.get("collision_kind") == "vehicle"


class LightProbe(Probe):
    KIND = "light"
    TITLE = "Red-light probe: the action at a red light and as if it were green"
    VARIANTS = {"as_green": ("the red light", "red")}
    BANDS = {f"{lo:g}-{hi:g}": f"red, {band_label(lo, hi)} to the line" for lo, hi in STOP_BANDS_M}
    EVENT = ("pre-violation", f"last {PRE_EVENT_S:g} s before running a red light")
    #: The quantity's code of a red light.
    RED = 3
    NOTE = ("The red-light probe (`coral probe run --kind light`): the evaluation list played as `coral eval` "
            "plays it; on every step with a red light ahead the policy is also asked for its action at the same "
            "state with the light shown green (the rules block's light state and stop-zone flag; the distance "
            "to the light unchanged). Speed cmd: throttle − brake, mean over the band's steps (negative: "
            "braking). Effect of the red light: the speed command as played minus the one on green (negative: "
            "the red makes it slow down). |Δ|: mean absolute change of the speed command and of the steer. "
            "Bands: distance to the red light's stop line (the policy observes the distance to the light's "
            "trigger region, which ends 6 m before it); the last row is the last "
            f"{PRE_EVENT_S:g} s before every red light run.")

    def __init__(self, policy: PolicyFn, layout: ObservationLayout, dt_s: float) -> None:
        super().__init__(policy, layout, dt_s)
        self.light = layout.field("light_state")
        self.zone = layout.field("stop_zone")

    def inputs(self, env: BatchEnv, rows: Sequence[int], obs: Obs) -> dict[str, Obs]:
        green = np.array(obs, dtype=np.float32, copy=True)
        green[:, self.light] = np.array([0.0, 0.0, 1.0], dtype=np.float32)  # red, yellow, green
        green[:, self.zone] = 0.0
        return {"as_green": green}

    def band_of(self, q: npt.NDArray[np.float32]) -> list[str | None]:
        red = q[:, QUANTITY["light_state"]] == self.RED
        d = q[:, QUANTITY["stop_line_distance"]].astype(np.float64)
        out: list[str | None] = [None] * len(d)
        for (lo, hi), label in zip(STOP_BANDS_M, self.BANDS.values()):
            for k in np.flatnonzero(red & (d >= lo) & (d < hi)):
                out[int(k)] = label
        return out

    def event_on_step(self, q: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
        return np.asarray(q[:, QUANTITY["red_violation"]] > 0.5)


#: The probes by kind.
PROBES: dict[str, type[Probe]] = {p.KIND: p for p in (LidarProbe, LightProbe)}


def probe_policy(kind: str, policy: PolicyFn, world: World, episodes: Sequence[str], *, config: Mapping[str, Any],
                 stage: Mapping[str, Any] | None = None, n_envs: int = 16, threads: int = 0,
                 progress: Progress | None = None) -> dict[str, Any]:
    """Plays ``episodes`` with ``policy`` (as :func:`evaluate`) under probe
    ``kind`` and returns its rows (one per band, then the pre-event window)
    and the episodes' results."""
    if kind not in PROBES:
        raise ConfigError(f"probe kind {kind!r}: expected one of {', '.join(PROBES)}")
    if getattr(policy, "observer", None) is not None:
        raise ConfigError("probe: the policy builds its own observations (a camera baseline); a probe needs a "
                          "policy on the simulator's vector (CORAL)")
    layout = ObservationLayout.for_env({**getattr(policy, "env_config", {}), **dict(config)})
    dt_s = float(json.loads(default_config())["vehicle"]["dt_s"])
    probe = PROBES[kind](policy, layout, dt_s)
    results = evaluate(policy, world, episodes, stage=stage, n_envs=n_envs, config=config, threads=threads,
                       on_step=probe.on_step, on_result=probe.on_result, progress=progress)
    return {"kind": kind, "rows": probe.rows(), "results": results}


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
    if doc.get("kind") not in PROBES:
        raise ConfigError(f"{p}: probe kind {doc.get('kind')!r} is not one of {', '.join(PROBES)}")
    return doc


def _signed(v: float) -> str:
    return f"{v:+.3f}" if math.isfinite(v) else "—"


def probe_table(docs: Sequence[tuple[str, Mapping[str, Any]]], bands: Sequence[str] | None = None) -> Table:
    """One row per (policy, band) of the probe files ``docs`` (label, doc),
    all of one kind; ``bands``: only these (short names of the kind's
    ``BANDS`` and its ``EVENT``), in the files' order."""
    kinds = {doc["kind"] for _, doc in docs}
    if len(kinds) != 1:
        raise ConfigError(f"probe report: probes of several kinds ({', '.join(sorted(kinds))}); one table is one kind")
    probe = PROBES[kinds.pop()]
    keys = {**probe.BANDS, probe.EVENT[0]: probe.EVENT[1]}
    unknown = [b for b in bands or [] if b not in keys]
    if unknown:
        raise ConfigError(f"probe bands {unknown}: expected some of {', '.join(keys)}")
    keep = {keys[b] for b in bands} if bands else set(keys.values())
    cols = [Column("policy", "Policy", align="left"), Column("band", "Band", align="left"), Column("steps", "Steps"),
            Column("speed_cmd_seen", "Speed cmd", fmt=_signed)]
    for v, (what, _) in probe.VARIANTS.items():
        cols.append(Column(f"effect_{v}", f"Effect of {what}", fmt=_signed))
    for v, (_, short) in probe.VARIANTS.items():
        cols.append(Column(f"abs_speed_cmd_diff_{v}", f"|Δ speed cmd|, {short}", 3))
    for v, (_, short) in probe.VARIANTS.items():
        cols.append(Column(f"abs_steer_diff_{v}", f"|Δ steer|, {short}", 3))
    rows = []
    for label, doc in docs:
        for r in doc["rows"]:
            if r["band"] not in keep:
                continue
            band = r["band"] if "events" not in r else f"{r['band']} ({r['events']} times)"
            rows.append({**r, "policy": label, "band": band})
    return Table(f"{probe.KIND}_probe", probe.TITLE, cols, rows, [probe.NOTE])
