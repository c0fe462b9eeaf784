"""The paper's evaluation metrics over per-episode results, and the
statistics its tables use (Fisher's exact test, mean and 95 % CI over seeds).

A *result* is one finished episode: the simulator's episode summary
(``BatchEnv.summaries()``), optionally with ``index``, ``map`` and
``episode_seed`` added by :func:`coral.evaluation.protocol.evaluate`. The keys used here:

* ``reason`` (str): why the episode ended (``coral.sim.quantities.REASONS`` values);
* ``steps`` (int): simulation steps taken (20 Hz);
* ``success``, ``collision`` (bool);
* ``collision_kind`` (optional; ``"static"``, ``"vehicle"``,
  ``"pedestrian"`` or None; ``coral.sim.quantities.COLLISION_KINDS``): what
  a collision hit. A collision result without it (written before traffic
  existed) counts as static: the world had nothing else to hit;
* ``collision_ego_fault`` (optional bool): whether the ego caused its
  collision (the simulator's rule, ``env::ego_caused``: a static obstacle
  always; another road user when the moving ego had left its route lane,
  drove into one in line ahead, or closed in sideways faster than it).
  Absent (written before the rule): counted as the ego's;
* ``route_completion`` (float in [0, 1]): ``clip(1 - d_final/d0, 0, 1)``;
* ``mean_lateral_m`` (float, m): mean |e_lat| over the episode's steps;
* ``lane_invasions``, ``off_route_steps``, ``red_encounters``,
  ``red_violations`` (int).

Definitions (Section "Evaluation protocol and metrics" of the paper):

* ``success_pct`` P_succ: 100 x episodes that reached the goal / episodes.
* ``collision_pct`` P_coll: 100 x episodes ended by collision / episodes;
  ``collisions_by_kind`` splits the count by what was hit (every kind,
  zeros included) and ``collision_<kind>_pct`` the rate;
  ``collisions_ego_fault`` counts those the ego caused.
* ``off_route_pct`` P_off: 100 x off-route steps / steps, over all
  evaluation timesteps pooled (long episodes weigh more).
* ``mean_lateral_m`` e_lat (m): mean of the per-step lateral deviation over
  all steps pooled, i.e. ``sum(mean_lateral_m * steps) / sum(steps)``.
* ``lane_invasion_pct`` P_lane: 100 x lane-invasion events / steps.
* ``red_encounters`` E, ``red_violations`` V: sums over episodes;
  ``red_violation_pct`` = 100 V / E.
* ``route_completion_pct`` P_comp: 100 x mean of ``route_completion``.
* ``ended``: episodes per termination reason (every reason, zeros included);
  ``stuck`` and ``timeout`` repeat those two counts.

Edge cases: with zero episodes every rate is ``None`` (undefined, JSON
null) and every count 0. Episodes with zero steps count for the episode
rates (P_succ, P_coll, P_comp) and add nothing to the step rates; when the
total step count is 0 the step rates (P_off, e_lat, P_lane) are ``None``.
An episode that ends on its first step is an ordinary one-step episode. No
red light met gives E = V = 0 and ``red_violation_pct`` ``None``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from coral.sim.quantities import COLLISION_KINDS, REASONS

#: Keys every result must have for :func:`summarize`.
REQUIRED_KEYS = (
    "reason", "steps", "success", "collision", "route_completion", "mean_lateral_m",
    "lane_invasions", "off_route_steps", "red_encounters", "red_violations",
)

#: The metrics of the paper's tables: key -> (column header, unit, decimals).
COLUMNS: dict[str, tuple[str, str, int]] = {
    "success_pct": ("P_succ", "%", 1),
    "collision_pct": ("P_coll", "%", 1),
    "off_route_pct": ("P_off", "%", 2),
    "mean_lateral_m": ("e_lat", "m", 2),
    "lane_invasion_pct": ("P_lane", "%", 2),
    "route_completion_pct": ("P_comp", "%", 2),
}


class ResultError(ValueError):
    """A result dict lacks a key or holds a value of the wrong kind."""


def _check(r: Mapping[str, Any], where: str) -> None:
    missing = [k for k in REQUIRED_KEYS if k not in r]
    if missing:
        raise ResultError(f"{where}: missing {', '.join(missing)}")
    if r["reason"] not in REASONS.values():
        raise ResultError(f"{where}: reason {r['reason']!r} is not one of {sorted(REASONS.values())}")
    steps = r["steps"]
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ResultError(f"{where}: steps {steps!r} is not an integer >= 0")
    for k in ("lane_invasions", "off_route_steps", "red_encounters", "red_violations"):
        v = r[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ResultError(f"{where}: {k} {v!r} is not an integer >= 0")
    kind = r.get("collision_kind")
    if kind is not None and kind not in COLLISION_KINDS.values():
        raise ResultError(f"{where}: collision_kind {kind!r} is not one of {sorted(COLLISION_KINDS.values())}")
    if r["off_route_steps"] > steps:
        raise ResultError(f"{where}: off_route_steps {r['off_route_steps']} exceeds steps {steps}")
    for k in ("route_completion", "mean_lateral_m"):
        v = r[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ResultError(f"{where}: {k} {v!r} is not a finite number")


def _pct(num: float, den: float) -> float | None:
    return 100.0 * num / den if den > 0 else None


def summarize(results: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """The paper's metrics over ``results`` (see the module docstring for the
    definitions, units and edge cases). Raises :class:`ResultError` naming
    the result (by position, and ``index`` where present) and the key when
    a result is malformed."""
    rs = list(results)
    for i, r in enumerate(rs):
        _check(r, f"result {i}" + (f" (index {r['index']})" if "index" in r else ""))
    n = len(rs)
    steps = sum(int(r["steps"]) for r in rs)
    successes = sum(bool(r["success"]) for r in rs)
    collisions = sum(bool(r["collision"]) for r in rs)
    by_kind = {name: 0 for name in COLLISION_KINDS.values()}
    ego_fault = 0
    for r in rs:
        if r["collision"]:
            by_kind[r.get("collision_kind") or "static"] += 1
            ego_fault += bool(r.get("collision_ego_fault", True))
    ended = {name: 0 for name in REASONS.values()}
    for r in rs:
        ended[r["reason"]] += 1
    enc = sum(int(r["red_encounters"]) for r in rs)
    vio = sum(int(r["red_violations"]) for r in rs)
    return {
        "episodes": n,
        "steps": steps,
        "successes": successes,
        "collisions": collisions,
        "success_pct": _pct(successes, n),
        "collision_pct": _pct(collisions, n),
        "collisions_by_kind": by_kind,
        "collisions_ego_fault": ego_fault,
        **{f"collision_{kind}_pct": _pct(c, n) for kind, c in by_kind.items()},
        "off_route_pct": _pct(sum(int(r["off_route_steps"]) for r in rs), steps),
        "mean_lateral_m": (sum(float(r["mean_lateral_m"]) * int(r["steps"]) for r in rs) / steps) if steps else None,
        "lane_invasion_pct": _pct(sum(int(r["lane_invasions"]) for r in rs), steps),
        "red_encounters": enc,
        "red_violations": vio,
        "red_violation_pct": _pct(vio, enc),
        "route_completion_pct": _pct(sum(float(r["route_completion"]) for r in rs), n),
        "stuck": ended["stuck"],
        "timeout": ended["timeout"],
        "ended": ended,
    }


# -- statistics ---------------------------------------------------------------


def fisher_exact_p(successes_a: int, n_a: int, successes_b: int, n_b: int) -> float:
    """Two-sided p-value of Fisher's exact test on two success counts
    (``successes_a`` of ``n_a`` episodes against ``successes_b`` of ``n_b``),
    as the paper compares success rates."""
    for name, s, n in (("a", successes_a, n_a), ("b", successes_b, n_b)):
        if not (0 <= s <= n):
            raise ValueError(f"fisher_exact_p: successes_{name} {s} not in [0, n_{name}={n}]")
    from scipy.stats import fisher_exact  # type: ignore[import-untyped]

    _, p = fisher_exact([[successes_a, n_a - successes_a], [successes_b, n_b - successes_b]], alternative="two-sided")
    return min(1.0, float(p))


@dataclass(frozen=True)
class MeanCI:
    """Mean of per-seed values with the half-width of its two-sided
    t-interval (``half`` is None for fewer than two values, ``mean`` None for
    none)."""

    mean: float | None
    half: float | None
    n: int
    level: float = 0.95

    @property
    def low(self) -> float | None:
        return None if self.mean is None or self.half is None else self.mean - self.half

    @property
    def high(self) -> float | None:
        return None if self.mean is None or self.half is None else self.mean + self.half

    def as_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "ci95": self.half, "n": self.n}


def mean_ci(values: Sequence[float | None], level: float = 0.95) -> MeanCI:
    """Mean and t-interval over seeds (``None`` values, i.e. undefined
    metrics, are left out). One value: no interval; identical values: a zero
    half-width."""
    xs = [float(v) for v in values if v is not None]
    n = len(xs)
    if n == 0:
        return MeanCI(None, None, 0, level)
    m = sum(xs) / n
    if n == 1:
        return MeanCI(m, None, 1, level)
    from scipy.stats import t  # type: ignore[import-untyped]

    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1))
    half = float(t.ppf(0.5 + level / 2.0, n - 1)) * sd / math.sqrt(n)
    return MeanCI(m, half, n, level)
