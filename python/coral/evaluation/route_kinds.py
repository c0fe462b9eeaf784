"""Episodes by route kind, as the CoRL2017 CARLA benchmark splits its tasks
(Dosovitskiy et al. 2017, "CARLA: An open urban driving simulator":
Straight / One turn / Navigation).

An episode spec's route (``World.sample_episodes``) is a list of waypoints,
each with a road option (CARLA's ``RoadOption``): ``lane_follow`` and
``change_lane_left/right`` outside junctions; inside a junction the
connector's ``left``, ``right`` or ``straight`` (by its total heading
change). A *turn* is one junction connector driven with ``left`` or
``right``: a maximal run of consecutive waypoints on one lane with that
option. Crossing a junction straight on and changing lanes are no turns.

* ``straight``: no turn;
* ``one_turn``: exactly one turn;
* ``more``: two turns or more (CoRL2017's "navigation" is any route; ours
  keeps the kinds disjoint).
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Sequence

from coral.evaluation.metrics import summarize

#: The kinds, in table order.
ROUTE_KINDS = ("straight", "one_turn", "more")

#: Display names.
ROUTE_KIND_LABELS = {"straight": "Straight", "one_turn": "One turn", "more": "Two+ turns"}

_TURNS = ("left", "right")


def _waypoints(spec: str | Mapping[str, Any]) -> list[Mapping[str, Any]]:
    doc = json.loads(spec) if isinstance(spec, str) else spec
    try:
        wps = doc["route"]["waypoints"]
    except (KeyError, TypeError):
        raise ValueError("episode spec has no route.waypoints") from None
    if not isinstance(wps, list):
        raise ValueError("episode spec: route.waypoints is not a list")
    return wps


def route_turns(spec: str | Mapping[str, Any]) -> list[str]:
    """The turns of an episode's route in driving order (``"left"`` /
    ``"right"``), one per junction connector driven with that option."""
    out: list[str] = []
    prev: tuple[Any, Any] | None = None
    for k, w in enumerate(_waypoints(spec)):
        if "option" not in w:
            raise ValueError(f"episode spec: route waypoint {k} has no road option")
        key = (w["option"], w.get("lane"))
        if w["option"] in _TURNS and key != prev:
            out.append(str(w["option"]))
        prev = key
    return out


def route_kind(spec: str | Mapping[str, Any]) -> str:
    """``straight``, ``one_turn`` or ``more`` (see the module docstring)."""
    n = len(route_turns(spec))
    return ROUTE_KINDS[min(n, 2)]


def summarize_by_route_kind(results: Sequence[Mapping[str, Any]], episodes: Sequence[str]) -> dict[str, Any]:
    """:func:`coral.evaluation.metrics.summarize` per route kind: ``{kind:
    metrics}`` for every kind in :data:`ROUTE_KINDS` (a kind with no
    episode gets the zero-episode summary). ``results[k]["index"]`` (or the
    position k when absent) names the result's entry in ``episodes``."""
    kinds = [route_kind(e) for e in episodes]
    groups: dict[str, list[Mapping[str, Any]]] = {k: [] for k in ROUTE_KINDS}
    for pos, r in enumerate(results):
        i = r.get("index", pos)
        if not isinstance(i, int) or not 0 <= i < len(kinds):
            raise ValueError(f"result {pos}: index {i!r} is not in the episode list (0..{len(kinds) - 1})")
        groups[kinds[i]].append(r)
    return {k: summarize(rs) for k, rs in groups.items()}
