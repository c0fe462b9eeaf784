"""The two PPO baselines' rewards (coral.rewards.baselines) against hand
computations, their config sections, and what the simulator provides for
them: the lane-centred quantities and the optional episode ends."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import ProgressReward

import coral
from coral import BatchEnv, World
from coral.rewards.baselines import CuRLAReward, E2EReward, angle_factor, centring_factor, collision_penalty, curla_speed_term, e2e_speed_term
from coral.config import load_config
from coral.sim.quantities import QUANTITY, REASONS
from coral.evaluation.metrics import summarize
from coral.rewards.stage_aware import EXTRA
from coral.envs.vec_env import CoralVecEnv

CFG = load_config()
E2E = CFG.baselines.e2e
CURLA = CFG.baselines.curla
CODE = {name: code for code, name in REASONS.items()}
RUNNING, TERMINATED, TRUNCATED = 0, 1, 2


def rows(n: int = 1, **cols: float | list[float]) -> np.ndarray:
    q = np.zeros((n, coral.N_QUANTITIES), dtype=np.float32)
    for k, v in cols.items():
        q[:, QUANTITY[k]] = v
    return q


def call(r: E2EReward | CuRLAReward, q: np.ndarray, done: int = RUNNING, reason: str | None = None) -> np.ndarray:
    n = len(q)
    code = 0 if reason is None else CODE[reason]
    return r(q, np.full(n, done, dtype=np.uint8), np.full(n, code, dtype=np.uint8))


# -- config ------------------------------------------------------------------------------


def test_config_holds_the_documented_constants() -> None:
    assert CFG.baselines.net_arch == [500, 300]
    assert (E2E.speed_low_mps, E2E.speed_high_mps, E2E.speed_max_mps) == (4.0, 6.5, 8.125)
    assert (E2E.centring_max_m, E2E.angle_max_deg, E2E.terminal_penalty, E2E.goal_bonus) == (3.0, 20.0, -10.0, 0.0)
    assert (E2E.lane_departure_m, E2E.overspeed_mps) == (3.0, 10.0)
    # CuRLA's 15 / 60 / 80 km/h and 0.2 per km/h, scaled to a 6.5 m/s target.
    scale = 6.5 / (60 / 3.6)
    assert CURLA.speed_target_mps == 6.5
    assert CURLA.speed_min_mps == pytest.approx(15 / 3.6 * scale, abs=1e-3)
    assert CURLA.speed_max_mps == pytest.approx(80 / 3.6 * scale, abs=1e-3)
    assert CURLA.overspeed_slope_per_mps == pytest.approx(0.2 * 3.6 / scale, abs=1e-3)
    assert (CURLA.centring_max_m, CURLA.angle_max_deg, CURLA.combine) == (3.0, 20.0, "add")
    assert (CURLA.jerk_weight, CURLA.jerk_saturation_mps3) == (0.2, 1000.0)
    assert (CURLA.collision_from_stage, CURLA.collision_penalty_floor, CURLA.terminal_penalty) == (2, -1.0, -10.0)


def test_every_shipped_config_loads_with_the_baselines() -> None:
    for p in sorted(coral.config.DEFAULT_CONFIG.parent.glob("*.toml")):
        c = load_config(p)
        assert c.baselines.e2e == E2E and c.baselines.curla == CURLA, p


@pytest.mark.parametrize("key, value, match", [
    ("baselines.e2e.speed_low_mps", 7.0, "baselines.e2e.speed_low_mps"),
    ("baselines.curla.speed_max_mps", 6.0, "baselines.curla.speed_min_mps"),
    ("baselines.e2e.centring_max_m", 0.0, "baselines.e2e.centring_max_m"),
    ("baselines.e2e.lane_departure_m", -3.0, "baselines.e2e.lane_departure_m"),
    ("baselines.e2e.overspeed_mps", math.inf, "baselines.e2e.overspeed_mps"),
    ("baselines.curla.angle_max_deg", 270.0, "baselines.curla.angle_max_deg"),
    ("baselines.curla.combine", "max", "baselines.curla.combine"),
    ("baselines.curla.collision_from_stage", 6, "baselines.curla.collision_from_stage"),
    ("baselines.curla.collision_penalty_floor", 1.0, "baselines.curla.collision_penalty_floor"),
    ("baselines.curla.jerk_saturation_mps3", 1.0, "baselines.curla.jerk_saturation_mps3"),
    ("baselines.curla.jerk_weight", -0.2, "baselines.curla.jerk_weight"),
    ("baselines.net_arch", [], "baselines.net_arch"),
    ("baselines.e2e.speed_hgh_mps", 6.5, "unknown key baselines.e2e.speed_hgh_mps"),
])
def test_bad_baseline_values_name_the_key(key: str, value: object, match: str) -> None:
    with pytest.raises(coral.ConfigError, match=match.replace(".", r"\.")):
        load_config(overrides={key: value})


# -- the factors -------------------------------------------------------------------------


def test_centring_and_angle_clip_at_3_m_and_20_degrees() -> None:
    d = np.array([0.0, 0.75, -1.5, 3.0, -3.0, 4.0, -10.0])
    assert np.allclose(centring_factor(d, 3.0), [1.0, 0.75, 0.5, 0.0, 0.0, 0.0, 0.0])
    th = np.radians([0.0, 5.0, -10.0, 20.0, -20.0, 25.0, 180.0])
    assert np.allclose(angle_factor(th, 20.0), [1.0, 0.75, 0.5, 0.0, 0.0, 0.0, 0.0])


def test_e2e_speed_term_inside_below_and_above_the_band() -> None:
    v = np.array([0.0, 2.0, 4.0, 5.0, 6.5, 7.3125, 8.125, 9.0, 30.0])
    assert np.allclose(e2e_speed_term(v, 4.0, 6.5, 8.125), [0.0, 0.5, 1.0, 1.0, 1.0, 0.5, 0.0, 0.0, 0.0])


def test_curla_speed_term_rises_peaks_falls_and_drops_beyond_the_maximum() -> None:
    lo, tgt, hi, k = 1.625, 6.5, 8.667, 1.846
    v = np.array([0.0, 0.8125, 1.625, 4.0625, 6.5, (6.5 + 8.667) / 2, 8.667, 10.0])
    want = [-1.0, -0.5, 0.0, 0.5, 1.0, 0.5, 0.0, -1.0 - 1.846 * (10.0 - 8.667)]
    assert np.allclose(curla_speed_term(v, lo, tgt, hi, k), want)
    # A floor of 0 clips the term below the minimum speed, nothing else.
    assert np.allclose(curla_speed_term(v, lo, tgt, hi, k, 0.0), [0.0, 0.0] + want[2:])
    assert CURLA.low_speed_floor == -1.0


def test_collision_penalty_is_log10_of_the_impulse_floored_at_minus_one() -> None:
    imp = np.array([0.0, 0.5, 1.0, 10 ** 0.5, 10.0, 9250.0, 1e9])
    assert np.allclose(collision_penalty(imp, -1.0), [0.0, 0.0, 0.0, -0.5, -1.0, -1.0, -1.0])


# -- E2E PPO -----------------------------------------------------------------------------


def test_e2e_reward_is_the_product_of_speed_centring_and_angle() -> None:
    r = E2EReward(E2E)
    q = rows(5, speed=[5.0, 2.0, 7.3125, 5.0, 9.0], lane_offset=[0.0, 0.75, -1.5, 3.5, 0.0],
             lane_heading_error=[0.0, math.radians(5), math.radians(-10), 0.0, 0.0])
    out = call(r, q)
    assert out.dtype == np.float32
    assert np.allclose(out, [1.0, 0.5 * 0.75 * 0.75, 0.5 * 0.5 * 0.5, 0.0, 0.0])
    assert set(r.last_terms) == set(r.terms + EXTRA) and r.terms == ("speed", "centring", "angle", "shaped")
    assert np.allclose(r.last_terms["speed"], [1.0, 0.5, 0.5, 1.0, 0.0])
    assert np.allclose(r.last_terms["terminal"], 0.0)


def test_e2e_reward_ignores_the_route_values() -> None:
    # 3.5 m off the route but centred on (another) lane, aligned with it.
    r = E2EReward(E2E)
    q = rows(1, speed=5.0, lateral_deviation=3.5, heading_error=0.5, lane_offset=0.0, lane_heading_error=0.0)
    assert call(r, q)[0] == pytest.approx(1.0)


@pytest.mark.parametrize("done, reason", [
    (TERMINATED, "collision"), (TERMINATED, "lane_departure"), (TERMINATED, "overspeed"), (TERMINATED, "stuck"),
    (TERMINATED, "sidewalk"), (TERMINATED, "off_road"), (TERMINATED, "off_route"), (TERMINATED, "opposite_lane"),
    (TRUNCATED, "timeout"),
])
def test_e2e_every_end_but_the_goal_scores_minus_ten_in_place_of_the_shaped_reward(done: int, reason: str) -> None:
    r = E2EReward(E2E)
    q = rows(1, speed=5.0)
    assert call(r, q, done, reason)[0] == pytest.approx(-10.0)
    assert r.last_terms["shaped"][0] == 0.0 and r.last_terms["terminal"][0] == -10.0


def test_e2e_goal_step_keeps_its_shaped_reward_without_a_bonus() -> None:
    r = E2EReward(E2E)
    q = rows(1, speed=5.0, lane_offset=1.5)
    assert call(r, q, TERMINATED, "goal")[0] == pytest.approx(0.5)
    assert r.last_terms["terminal"][0] == 0.0


def test_e2e_reward_is_the_same_at_every_stage() -> None:
    q = rows(3, speed=[2.0, 5.0, 7.0], lane_offset=[0.3, -1.0, 2.0], lane_heading_error=[0.1, -0.2, 0.0])
    ref = call(E2EReward(E2E, stage=0), q)
    for k in range(5):
        r = E2EReward(E2E)
        r.set_stage(k)
        assert r.stage == k and np.array_equal(call(r, q), ref)
    with pytest.raises(ValueError, match="stage 5"):
        E2EReward(E2E).set_stage(5)


def test_e2e_episode_sums_are_kept_per_env() -> None:
    r = E2EReward(E2E)
    r.reset(2)
    call(r, rows(2, speed=5.0))
    out = r(rows(2, speed=5.0), np.array([TERMINATED, RUNNING], dtype=np.uint8),
            np.array([CODE["collision"], 0], dtype=np.uint8))
    assert np.allclose(out, [-10.0, 1.0])
    assert set(r.finished_terms) == {0}
    f = r.finished_terms[0]
    assert f["total"] == pytest.approx(-9.0) and f["shaped"] == pytest.approx(1.0) and f["terminal"] == -10.0
    # Env 0 starts over; env 1 carries on.
    call(r, rows(2, speed=5.0), TERMINATED, "goal")
    assert r.finished_terms[0]["total"] == pytest.approx(1.0) and r.finished_terms[1]["total"] == pytest.approx(3.0)


# -- CuRLA -------------------------------------------------------------------------------


def test_curla_multiply_combination_multiplies_its_factors() -> None:
    from dataclasses import replace

    r = CuRLAReward(replace(CURLA, combine="multiply"))
    q = rows(3, speed=[4.0625, 0.0, 6.5], lane_offset=[1.5, 0.0, 0.0], lane_heading_error=[math.radians(10), 0.0, 0.0])
    # No acceleration change: no jerk.
    assert np.allclose(call(r, q), [0.125, -1.0, 1.0])
    r = CuRLAReward(replace(CURLA, combine="multiply", low_speed_floor=0.0))
    assert np.allclose(call(r, q), [0.125, 0.0, 1.0])
    assert r.terms == ("speed", "centring", "angle", "shaped", "jerk", "collision")
    assert set(r.last_terms) == set(r.terms + EXTRA)


def test_curla_add_combination_sums_the_factors() -> None:
    from dataclasses import replace

    r = CuRLAReward(CURLA)  # the shipped combination
    q = rows(3, speed=[6.5, 4.0625, 0.0], lane_offset=[0.0, 1.5, 0.0], lane_heading_error=[0.0, math.radians(10), 0.0])
    assert np.allclose(call(r, q), [3.0, 1.5, -1.0 + 1.0 + 1.0])
    assert r.terms == ("speed", "centring", "angle", "shaped", "jerk", "collision")
    assert set(r.last_terms) == set(r.terms + EXTRA)


def test_curla_jerk_penalty_saturates_at_a_thousand() -> None:
    r = CuRLAReward(CURLA)
    assert r.dt_s == 0.05
    base = dict(speed=6.5)
    # 0 -> 2 m/s^2 in one 0.05 s step: 40 m/s^3.
    call(r, rows(1, accel=2.0, **base))
    assert r.last_terms["jerk"][0] == pytest.approx(-0.2 * math.log10(40.0) / 3)
    assert r.last_terms["total"][0] == pytest.approx(3.0 - 0.2 * math.log10(40.0) / 3)  # 1 + 1 + 1, jerk
    call(r, rows(1, accel=2.0, **base))
    assert r.last_terms["jerk"][0] == 0.0
    call(r, rows(1, accel=2.04, **base))  # 0.8 m/s^3 < 1: no penalty
    assert r.last_terms["jerk"][0] == 0.0
    call(r, rows(1, accel=-98.0, **base))  # 2000 m/s^3: saturated
    assert r.last_terms["jerk"][0] == pytest.approx(-0.2)
    # A finished episode's next step starts from rest again.
    call(r, rows(1, accel=-98.0, **base), TERMINATED, "goal")
    call(r, rows(1, accel=0.0, **base))
    assert r.last_terms["jerk"][0] == 0.0


def test_curla_collision_penalty_is_off_in_stages_0_and_1_and_on_from_stage_2() -> None:
    q = rows(1, speed=5.0, collision=1.0)
    for k in range(5):
        r = CuRLAReward(CURLA, stage=k)
        assert r.mass_kg == 1850.0
        out = call(r, q, TERMINATED, "collision")[0]
        # 1850 kg x 5 m/s = 9250 N s: floored at -1.
        want = -1.0 if k >= 2 else 0.0
        assert r.last_terms["collision"][0] == pytest.approx(want), k
        assert out == pytest.approx(-10.0 + want), k
    # The log10 formula between the bounds (a light vehicle), and no
    # penalty for an impulse of at most 1 N s.
    light = CuRLAReward(CURLA, stage=2, mass_kg=1.0)
    call(light, rows(2, speed=[5.0, 0.5], collision=1.0), TERMINATED, "collision")
    assert np.allclose(light.last_terms["collision"], [-math.log10(5.0), 0.0])
    # set_stage switches it on for a running reward.
    r = CuRLAReward(CURLA, stage=1)
    r.set_stage(2)
    call(r, q, TERMINATED, "collision")
    assert r.last_terms["collision"][0] == pytest.approx(-1.0)
    # No collision, no penalty.
    r = CuRLAReward(CURLA, stage=4)
    call(r, rows(1, speed=5.0))
    assert r.last_terms["collision"][0] == 0.0


def test_curla_terminal_steps_score_minus_ten_and_the_goal_keeps_its_reward() -> None:
    r = CuRLAReward(CURLA, stage=4)
    q = rows(1, speed=6.5, accel=3.0)
    assert call(r, q, TERMINATED, "lane_departure")[0] == pytest.approx(-10.0)
    assert r.last_terms["jerk"][0] == 0.0 and r.last_terms["shaped"][0] == 0.0
    assert call(r, rows(1, speed=6.5), TRUNCATED, "timeout")[0] == pytest.approx(-10.0)
    assert call(r, rows(1, speed=6.5), TERMINATED, "goal")[0] == pytest.approx(3.0)


# -- the simulator side ------------------------------------------------------------------


def test_lane_quantities_are_named_columns() -> None:
    names = coral.quantity_names()
    assert "lane_offset" in QUANTITY and "lane_heading_error" in QUANTITY
    assert names.index("lane_offset") < names.index("episode_step") and names[-1] == "episode_step"
    assert len(names) == coral.N_QUANTITIES
    assert {"lane_departure", "overspeed"} <= set(REASONS.values())


def test_lane_quantities_on_an_autopilot_drive(world: World) -> None:
    env = CoralVecEnv(8, reward_fn=ProgressReward(), world=world, seed=1)
    env.reset()
    off, head, dev = [], [], []
    for _ in range(300):
        env.step(env.autopilot_actions())
        q = env.quantities()
        off.append(q[:, QUANTITY["lane_offset"]].copy())
        head.append(q[:, QUANTITY["lane_heading_error"]].copy())
        dev.append(q[:, QUANTITY["lateral_deviation"]].copy())
    d, h, e = np.concatenate(off), np.concatenate(head), np.concatenate(dev)
    assert np.isfinite(d).all() and np.isfinite(h).all()
    assert np.abs(h).max() <= math.pi + 1e-6
    # The autopilot keeps to its lanes: within half a lane width of the
    # centre, mostly aligned with the lane, and (where the route runs along
    # the lane) with the route's own signed deviation.
    assert np.abs(d).max() < 1.75
    assert np.percentile(np.abs(d), 90) < 0.5
    assert np.percentile(np.degrees(np.abs(h)), 90) < 10.0
    assert np.mean(np.abs(d - e) < 0.05) > 0.9


def test_e2e_reward_on_an_autopilot_drive_is_the_product_of_its_quantities(world: World) -> None:
    r = E2EReward(E2E)
    env = CoralVecEnv(4, reward_fn=r, world=world, seed=2, config={"lane_departure_m": 3.0, "overspeed_mps": 10.0})
    env.reset()
    best = 0.0
    for _ in range(200):
        _, rew, dones, _ = env.step(env.autopilot_actions())
        q = env.quantities().astype(np.float64)
        want = (e2e_speed_term(q[:, QUANTITY["speed"]], 4.0, 6.5, 8.125)
                * centring_factor(q[:, QUANTITY["lane_offset"]], 3.0)
                * angle_factor(q[:, QUANTITY["lane_heading_error"]], 20.0))
        running = ~dones
        assert np.allclose(rew[running], want[running], atol=1e-6)
        assert ((rew[running] >= 0) & (rew[running] <= 1)).all()
        best = max(best, float(rew[running].max(initial=0.0)))
    # Accelerating through the band on the lane centre scores about 1 (the
    # autopilot then cruises at 8 m/s, above the band).
    assert best > 0.9


def _drive(world: World, config: dict[str, object], action: list[float],
           steps: int = 2000) -> tuple[str, np.ndarray, float]:
    """Drives env 0 with a fixed action to its episode's end: (reason, the
    last step's quantities, the highest speed reached)."""
    sim = BatchEnv(world, 1, json.dumps(config), seed=4)
    sim.reset()
    a = np.array([action], dtype=np.float32)
    top = 0.0
    for _ in range(steps):
        sim.step(a)
        top = max(top, float(sim.quantities()[0, QUANTITY["speed"]]))
        if sim.done()[0]:
            s = sim.summaries()[0]
            assert s is not None
            return str(s["reason"]), sim.quantities()[0].copy(), top
    raise AssertionError(f"no episode end in {steps} steps")


def test_full_throttle_ends_in_overspeed(world: World) -> None:
    for mode in ("train", "eval"):
        reason, q, top = _drive(world, {"mode": mode, "overspeed_mps": 3.0}, [0.0, 1.0, 0.0])
        assert reason == "overspeed", mode
        assert q[QUANTITY["speed"]] > 3.0 and top == q[QUANTITY["speed"]]


def test_leaving_the_lane_centre_ends_in_lane_departure(world: World) -> None:
    # A limit inside the lane's own half width, so that the steered car
    # reaches it before anything else ends the episode.
    reason, q, _ = _drive(world, {"lane_departure_m": 0.5}, [0.6, 0.4, 0.0])
    assert reason == "lane_departure"
    assert abs(q[QUANTITY["lane_offset"]]) > 0.5


def test_the_criteria_are_off_by_default(world: World) -> None:
    cfg = json.loads(coral.default_config())
    assert cfg["lane_departure_m"] is None and cfg["overspeed_mps"] is None
    # The same full-throttle drive goes well past 3 m/s without ending for it.
    reason, _, top = _drive(world, {"max_steps": 150}, [0.0, 1.0, 0.0])
    assert reason != "overspeed" and top > 3.0


def test_bad_criteria_values_name_the_field(world: World) -> None:
    for key in ("lane_departure_m", "overspeed_mps"):
        with pytest.raises(coral.ConfigError, match=key):
            BatchEnv(world, 1, json.dumps({key: 0.0}))


def test_summaries_count_the_new_reasons() -> None:
    base = dict(success=False, collision=False, steps=10, d0_m=50.0, d_final_m=40.0, route_completion=0.2,
                mean_lateral_m=0.1, lane_invasions=0, off_route_steps=0, red_encounters=0, red_violations=0, seed=0)
    m = summarize([dict(base, reason="lane_departure"), dict(base, reason="overspeed"), dict(base, reason="overspeed")])
    assert m["ended"]["lane_departure"] == 1 and m["ended"]["overspeed"] == 2
