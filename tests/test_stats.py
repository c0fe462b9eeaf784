"""coral.evaluation.stats and route_kinds on hand-computed values (and scipy
where it has the same test)."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from scipy.stats import binomtest, trim_mean

from coral import World
from coral.evaluation.route_kinds import route_kind, route_turns, summarize_by_route_kind
from coral.evaluation.stats import (
    Paired,
    PairingError,
    bootstrap_ci,
    iqm,
    mcnemar_exact_p,
    pair_results,
    pooled_mcnemar_p,
    trimmed_mean_25,
    wilson_interval,
)

# -- Wilson ------------------------------------------------------------------------------


def test_wilson_hand_computed() -> None:
    # 36 of 100, z = 1.959964, z² = 3.841459: centre = (0.36 + 0.019207)/1.038415 = 0.365179,
    # half = z/1.038415 * sqrt(0.002304 + 0.000096) = 0.092466.
    w = wilson_interval(36, 100)
    assert (w.low, w.high) == (pytest.approx(0.272713, abs=2e-6), pytest.approx(0.457645, abs=2e-6))
    # The ends: 0 of 100 -> [0, z²/(n+z²)] = [0, 0.03699]; 100 of 100 mirrors it.
    z2 = 1.959963984540054 ** 2
    assert wilson_interval(0, 100).low == 0.0 and wilson_interval(0, 100).high == pytest.approx(z2 / (100 + z2))
    assert wilson_interval(100, 100).high == 1.0 and wilson_interval(100, 100).low == pytest.approx(100 / (100 + z2))
    assert wilson_interval(0, 0).low is None and wilson_interval(0, 0).pct() is None
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (5, 10), (9, 20), (36, 100), (99, 100), (3, 7)])
def test_wilson_matches_scipy(k: int, n: int) -> None:
    ci = binomtest(k, n).proportion_ci(0.95, method="wilson")
    w = wilson_interval(k, n)
    assert w.low == pytest.approx(ci.low, abs=1e-12) and w.high == pytest.approx(ci.high, abs=1e-12)


# -- IQM and bootstrap -------------------------------------------------------------------


def test_iqm_fractional_weights() -> None:
    assert iqm([]) is None and iqm([None]) is None and iqm([7.0]) == 7.0
    assert iqm([1.0, 3.0]) == pytest.approx(2.0)
    # n = 3: (x1 + 4 x2 + x3) / 6, order does not matter.
    assert iqm([90.0, 10.0, 40.0]) == pytest.approx((10 + 4 * 40 + 90) / 6)
    # n = 4: mean of the middle two, as rliable (scipy trim_mean 0.25).
    assert iqm([1.0, 2.0, 3.0, 100.0]) == pytest.approx(2.5) == trimmed_mean_25([1.0, 2.0, 3.0, 100.0])
    # n = 5: (3 x2 + 4 x3 + 3 x4) / 10.
    assert iqm([0.0, 1.0, 2.0, 4.0, 50.0]) == pytest.approx((3 * 1 + 4 * 2 + 3 * 4) / 10)
    # n = 8 (a multiple of 4): equal to scipy's trim_mean.
    xs = [5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 6.0]
    assert iqm(xs) == pytest.approx(float(trim_mean(xs, 0.25)))


def test_trimmed_mean_25_is_rliable() -> None:
    # n = 3: scipy cuts floor(0.75) = 0 values: the plain mean.
    assert trimmed_mean_25([10.0, 40.0, 90.0]) == pytest.approx(140 / 3)
    assert trimmed_mean_25([]) is None


def test_bootstrap_deterministic_and_sane() -> None:
    xs = [80.0, 90.0, 95.0, 70.0, 85.0]
    a, b = bootstrap_ci(xs), bootstrap_ci(xs)
    assert a == b and a.estimate == pytest.approx(84.0) and a.resamples == 10_000 and a.n == 5
    assert a.low is not None and a.high is not None and min(xs) <= a.low < 84.0 < a.high <= max(xs)
    # Another generator seed, another interval (on values whose resampled means do not sit on a coarse grid).
    ys = [0.13, 0.71, 0.52, 0.94, 0.33, 0.27, 0.88]
    assert bootstrap_ci(ys, seed=1) != bootstrap_ci(ys) == bootstrap_ci(ys, seed=0)
    assert bootstrap_ci([3.0, 3.0, 3.0]).low == 3.0 == bootstrap_ci([3.0, 3.0, 3.0]).high
    one = bootstrap_ci([5.0])
    assert (one.estimate, one.low, one.high) == (5.0, None, None)
    assert bootstrap_ci([]).estimate is None
    # Two values: the resampled means are x1, (x1+x2)/2, x2 with probabilities 1/4, 1/2, 1/4,
    # so the 2.5 % and 97.5 % quantiles are the values themselves.
    two = bootstrap_ci([0.0, 10.0])
    assert (two.low, two.high) == (0.0, 10.0)
    q = bootstrap_ci(xs, statistic="iqm")
    assert q.estimate == pytest.approx(iqm(xs))
    with pytest.raises(ValueError):
        bootstrap_ci(xs, statistic="median")


# -- McNemar -----------------------------------------------------------------------------


def test_mcnemar_hand_computed() -> None:
    assert mcnemar_exact_p(0, 0) == 1.0
    # 0 vs 5 discordant: 2 * 0.5**5 = 0.0625.
    assert mcnemar_exact_p(0, 5) == pytest.approx(0.0625)
    # 1 vs 9: 2 * (1 + 10) / 1024.
    assert mcnemar_exact_p(1, 9) == pytest.approx(22 / 1024)
    assert mcnemar_exact_p(3, 3) == 1.0 and mcnemar_exact_p(9, 1) == mcnemar_exact_p(1, 9)
    with pytest.raises(ValueError):
        mcnemar_exact_p(-1, 2)


@pytest.mark.parametrize("b,c", [(0, 1), (2, 7), (10, 3), (12, 12), (0, 20), (31, 17)])
def test_mcnemar_matches_scipy_binomtest(b: int, c: int) -> None:
    assert mcnemar_exact_p(b, c) == pytest.approx(binomtest(b, b + c, 0.5).pvalue, rel=1e-12)


def res(index: int, success: bool, seed: int | None = None) -> dict[str, Any]:
    r: dict[str, Any] = {"index": index, "success": success}
    if seed is not None:
        r["episode_seed"] = seed
    return r


def test_pairing_by_list_index() -> None:
    a = [res(i, s, 100 + i) for i, s in enumerate([True, True, False, False, True])]
    # b in another order (resumed runs write by index, but pairing must not depend on order).
    b = [res(i, s, 100 + i) for i, s in reversed(list(enumerate([True, False, True, False, False])))]
    assert pair_results(a, b) == Paired(both=1, only_a=2, only_b=1, neither=1)
    assert pair_results(a, b).n == 5 and pair_results(a, b).discordant == 3
    with pytest.raises(PairingError, match="different episodes"):
        pair_results(a, b[:-1])
    with pytest.raises(PairingError, match="episode_seed"):
        pair_results(a, [res(i, True, 7) for i in range(5)])
    with pytest.raises(PairingError, match="twice"):
        pair_results(a + [res(0, True)], b + [res(5, True)])


def test_pooled_mcnemar_sums_discordant_pairs() -> None:
    seeds = [Paired(50, 1, 4, 45), Paired(60, 0, 3, 37), Paired(40, 2, 2, 56)]
    assert pooled_mcnemar_p(seeds) == pytest.approx(binomtest(3, 12, 0.5).pvalue)
    assert pooled_mcnemar_p([]) is None
    # Pooling three seeds of 1-vs-4 gives more evidence than any seed alone.
    assert pooled_mcnemar_p([Paired(0, 1, 4, 0)] * 3) < mcnemar_exact_p(1, 4)


# -- route kinds ---------------------------------------------------------------------------


def spec(options: list[tuple[str, int]]) -> dict[str, Any]:
    """A spec whose route has runs of (option, lane)."""
    wps = []
    for opt, lane in options:
        wps.append({"option": opt, "lane": lane})
    return {"route": {"waypoints": wps}}


def test_route_kind_hand_built() -> None:
    assert route_kind(spec([("lane_follow", 1), ("straight", 2), ("lane_follow", 3)])) == "straight"
    assert route_kind(spec([("change_lane_left", 1), ("lane_follow", 1), ("left", 2), ("left", 2),
                            ("lane_follow", 3)])) == "one_turn"
    # Two connectors back to back (different lanes) are two turns.
    assert route_turns(spec([("right", 2), ("right", 2), ("right", 5), ("lane_follow", 6)])) == ["right", "right"]
    assert route_kind(spec([("left", 2), ("lane_follow", 3), ("right", 4), ("lane_follow", 5), ("left", 6)])) == "more"
    with pytest.raises(ValueError, match="route"):
        route_kind({"map": "x"})


def test_route_kind_on_sampled_grid_specs() -> None:
    """Specs sampled from the grid town (seed 0, 100–150 m); their road-option
    runs, as printed when choosing them:
    #0 lane_follow 23, straight 10, lane_follow 42            -> straight
    #1 lane_follow 21, right 6, lane_follow 36                -> one_turn
    #4 lane_follow 4, right 7, lane_follow 45, right 7, ...   -> more
    #7 change_lane_left 3+3, lane_follow 19, left 11, ...     -> one_turn
    #8 lane_follow 8, left 9, lane_follow 42, left 10, ...    -> more
    """
    eps = World.town("grid", 0).sample_episodes(9, 100.0, 150.0, 0)
    got = {i: (route_kind(eps[i]), route_turns(eps[i])) for i in (0, 1, 4, 7, 8)}
    assert got == {0: ("straight", []), 1: ("one_turn", ["right"]), 4: ("more", ["right", "right"]),
                   7: ("one_turn", ["left"]), 8: ("more", ["left", "left"])}
    # Every junction waypoint of #0 is "straight": crossing is no turn.
    assert {w["option"] for w in json.loads(eps[0])["route"]["waypoints"]} == {"lane_follow", "straight"}


def test_summarize_by_route_kind() -> None:
    eps = [json.dumps(spec(x)) for x in ([("lane_follow", 1)], [("left", 2)], [("lane_follow", 1)])]

    def r(i: int, success: bool) -> dict[str, Any]:
        return dict(index=i, reason="goal" if success else "collision", steps=10, success=success,
                    collision=not success, route_completion=1.0 if success else 0.5, mean_lateral_m=0.1,
                    lane_invasions=0, off_route_steps=0, red_encounters=0, red_violations=0)

    out = summarize_by_route_kind([r(0, True), r(1, False), r(2, False)], eps)
    assert list(out) == ["straight", "one_turn", "more"]
    assert (out["straight"]["episodes"], out["straight"]["success_pct"]) == (2, 50.0)
    assert (out["one_turn"]["episodes"], out["one_turn"]["success_pct"]) == (1, 0.0)
    assert out["more"]["episodes"] == 0 and out["more"]["success_pct"] is None
    with pytest.raises(ValueError, match="index 5"):
        summarize_by_route_kind([r(5, True)], eps)
    assert not math.isnan(out["straight"]["route_completion_pct"])
