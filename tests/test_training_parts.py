"""Reward terms, curriculum, configuration and policy shapes, against the
paper's formulas and tables (coral-paper.tex)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import coral
from coral._sim import ConfigError
from coral.config import load_config
from coral.training.curriculum import Curriculum
from coral.sim.quantities import QUANTITY, REASONS
from coral.rewards.stage_aware import StageAwareReward

CFG = load_config()
GOAL = next(c for c, n in REASONS.items() if n == "goal")
COLLISION = next(c for c, n in REASONS.items() if n == "collision")
TIMEOUT = next(c for c, n in REASONS.items() if n == "timeout")
STUCK = next(c for c, n in REASONS.items() if n == "stuck")
OVERSPEED = next(c for c, n in REASONS.items() if n == "overspeed")


def rows(n: int = 1, **cols: float) -> np.ndarray:
    """Quantity rows with sensible defaults: on route, aligned, 3.5 m lane."""
    q = np.zeros((n, coral.N_QUANTITIES), dtype=np.float32)
    q[:, QUANTITY["route_alignment"]] = 1.0
    q[:, QUANTITY["lane_width"]] = 3.5
    q[:, QUANTITY["episode_step"]] = 100
    for k, v in cols.items():
        q[:, QUANTITY[k]] = v
    return q


def call(r: StageAwareReward, q: np.ndarray, done: int = 0, reason: int = 0) -> np.ndarray:
    n = len(q)
    return r(q, np.full(n, done, dtype=np.uint8), np.full(n, reason, dtype=np.uint8))


def test_config_holds_the_paper_tables() -> None:
    w = CFG.reward.weights
    assert w[0] == [1.0, 0.2, 0.6, 0.1, 0.0] and w[4] == [0.75, 1.0, 0.9, 0.3, 1.0]
    assert CFG.reward.route.beta == [0.25, 0.75, 0.60, 0.40] and CFG.reward.route.lambda_heading == 0.25
    assert CFG.reward.safety.v_base_mps == [4.0, 5.0, 5.5, 6.0, 6.5]
    assert CFG.reward.mission.idle_patience_steps == [35, 35, 35, 25, 25]
    p = CFG.ppo
    assert (p.learning_rate, p.n_steps, p.batch_size, p.n_epochs, p.gamma, p.gae_lambda, p.clip_range,
            p.ent_coef, p.vf_coef, p.max_grad_norm) == (1e-4, 2048, 256, 8, 0.99, 0.95, 0.2, 0.01, 0.5, 0.5)


def test_config_rejects_unknown_and_mistyped_keys(tmp_path) -> None:
    with pytest.raises(coral.ConfigError, match="unknown key ppo.learning_rat"):
        load_config(overrides={"ppo.learning_rat": 1.0})
    with pytest.raises(coral.ConfigError, match="ppo.n_epochs.*integer"):
        load_config(overrides={"ppo.n_epochs": 2.5})
    with pytest.raises(coral.ConfigError, match="train.n_envs"):
        load_config(overrides={"train.n_envs": 3})
    bad = tmp_path / "bad.toml"
    bad.write_text("[ppo\n")
    with pytest.raises(coral.ConfigError, match="bad.toml"):
        load_config(bad)
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        load_config(tmp_path / "nope.toml")


def test_stage_boundaries() -> None:
    c = Curriculum.from_config(CFG)
    assert c.starts == (0, 60_000, 150_000, 250_000, 350_000)
    assert [c.stage_at(s) for s in (0, 59_999, 60_000, 149_999, 150_000, 349_999, 350_000, 499_999)] == \
        [0, 0, 1, 1, 2, 3, 4, 4]
    assert c.midpoint(0) == 30_000 and c.window(4) == (350_000, 500_000)
    small = Curriculum.from_config(CFG, 50_000)
    assert small.starts == (0, 6_000, 15_000, 25_000, 35_000)
    assert small.stage_at(5_999) == 0 and small.stage_at(6_000) == 1


def test_schedule_switches_hold_stage_4() -> None:
    on = Curriculum.from_config(CFG)
    for overrides, reward_on, dist_on in [({}, True, True),
                                          ({"curriculum.reward_schedule": False}, False, True),
                                          ({"curriculum.distance_schedule": False}, True, False)]:
        c = Curriculum.from_config(load_config(overrides=overrides))
        for step in (0, 70_000, 200_000, 400_000):
            assert c.stage_at(step) == on.stage_at(step), "stage windows never change"
            assert c.reward_stage(step) == (on.stage_at(step) if reward_on else 4)
            assert c.sim_stage(step) == (on.stage_at(step) if dist_on else 4)
            assert c.sim_params(step)["d_min_m"] == CFG.stage[c.sim_stage(step)]["d_min_m"]
    assert on.rule_ramp(150_000) == 0.0 and on.rule_ramp(200_000) == 1.0
    assert math.isclose(on.rule_ramp(175_000), 0.5)
    assert on.rule_ramp(100_000) == 1.0 and on.rule_ramp(300_000) == 1.0


def test_progress_term_and_its_suppression() -> None:
    r = StageAwareReward(CFG.reward, stage=0)
    r.reset(3)
    q = rows(3, speed=5.0)
    q[:, QUANTITY["progress"]] = [0.175, 1.0, -0.7]
    r(q, np.zeros(3, np.uint8), np.zeros(3, np.uint8))
    # R_prog = clip(dd / 0.35, -1, 1); no idle penalty at speed.
    assert np.allclose(r.last_terms["mission"], 1.0 * np.array([0.5, 1.0, -1.0]))
    q = rows(1, speed=0.1, progress=0.3)
    r.reset(1)
    call(r, q)
    assert r.last_terms["mission"][0] == 0.0, "progress suppressed below 0.2 m/s"


def test_idle_penalty_patience_saturation_and_exemptions() -> None:
    r = StageAwareReward(CFG.reward, stage=3)   # N_pat = 25, warm-up applies
    r.reset(1)
    pens = []
    for t in range(1, 140):
        call(r, rows(1, speed=0.0, episode_step=100 + t))
        pens.append(r.last_terms["mission"][0] / CFG.reward.weights[3][0])
    assert pens[24] == 0.0 and math.isclose(pens[25], -1 / 80), "starts after 25 idle steps"
    assert math.isclose(pens[25 + 40], -41 / 80)
    assert pens[25 + 80] == -1.0 and pens[-1] == -1.0, "saturates at -1 after 80 more"
    # Red light in the stop zone: no penalty however long.
    r.reset(1)
    for t in range(200):
        call(r, rows(1, speed=0.0, in_stop_zone=1.0, episode_step=100 + t))
        assert r.last_terms["mission"][0] == 0.0
    # Warm-up: stages 1-4 ignore the first 80 steps; stage 0 does not.
    for stage, expect_pen in ((1, False), (0, True)):
        r = StageAwareReward(CFG.reward, stage=stage)
        r.reset(1)
        for t in range(1, 81):
            call(r, rows(1, speed=0.0, episode_step=t))
        assert (r.last_terms["mission"][0] < 0) == expect_pen


def test_route_following_terms() -> None:
    r = StageAwareReward(CFG.reward, stage=4)
    r.reset(1)
    q = rows(1, route_alignment=0.8, waypoint_angle=0.3, lateral_deviation=0.7, heading_error=-0.4, lane_width=3.5,
             speed=5.0)
    call(r, q)
    b1, b2, b3, b4 = 0.25, 0.75, 0.60, 0.40
    align = b1 * 0.8 + b2 * math.cos(0.3)
    path = 1 - 0.7 / 1.75 - 0.25 * 0.4 / (math.pi / 2)
    assert math.isclose(r.last_terms["route"][0], 1.0 * (b3 * align + b4 * path), rel_tol=1e-5)


def test_safety_target_speed() -> None:
    r = StageAwareReward(CFG.reward, stage=2)
    r.reset(2)
    q = rows(2, speed=4.0)
    q[:, QUANTITY["curvature"]] = [0.0, 1 / 24]
    vt = r.target_speed(q)
    # v_target = 2.5 + (5.5 - 2.5) (1 - clip(12 |k|))^2
    assert np.allclose(vt, [5.5, 2.5 + 3.0 * 0.25])
    call(r, q)
    assert np.allclose(r.last_terms["safety"], 0.8 * (1 - np.abs(4.0 - vt) / vt), rtol=1e-5)
    r.reset(1)
    call(r, rows(1, speed=10.0))   # 10 > 1.25 * 5.5: overspeed penalty on top
    base = 1 - abs(10 - 5.5) / 5.5
    over = -0.5 * min(1.0, (10 - 1.25 * 5.5) / 5.5)
    assert math.isclose(r.last_terms["safety"][0], 0.8 * (base + over), rel_tol=1e-5)


def test_red_stop_target_speed_is_off_in_the_paper_config_and_brakes_to_the_line_when_on() -> None:
    assert CFG.reward.safety.red_stop_decel_mps2 == 0.0
    # In the stop zone of a red light, 4 m and 0 m from the line.
    q = rows(3, speed=6.0, in_stop_zone=1.0)
    q[:, QUANTITY["stop_line_distance"]] = [4.0, 0.0, 0.0]
    q[2, QUANTITY["speed"]] = 0.0
    paper = StageAwareReward(CFG.reward, stage=4)
    assert np.allclose(paper.target_speed(q), 6.5), "the paper's target ignores the light"
    tuned = load_config(overrides={"reward.safety.red_stop_decel_mps2": 3.0})
    r = StageAwareReward(tuned.reward, stage=4)
    vt = r.target_speed(q)
    assert np.allclose(vt, [math.sqrt(2 * 3.0 * 4.0), 0.0, 0.0])
    r.reset(3)
    call(r, q)
    # 1 - |v - vt| / max(vt, v_min), overspeed against the same floor; weight 0.9.
    base = np.array([1 - abs(6.0 - vt[0]) / max(vt[0], 2.5), 1 - 6.0 / 2.5, 1.0])
    over = -0.5 * np.clip((np.array([6.0, 6.0, 0.0]) - 1.25 * vt) / np.maximum(vt, 2.5), 0, 1)
    assert np.allclose(r.last_terms["safety"], 0.9 * (base + over), rtol=1e-5)
    assert r.last_terms["safety"][2] == pytest.approx(0.9), "standing at the line scores like cruising on target"
    # Outside a red light's stop zone nothing changes.
    q[:, QUANTITY["in_stop_zone"]] = 0.0
    assert np.allclose(r.target_speed(q), 6.5)
    with pytest.raises(coral.ConfigError, match="red_stop_decel_mps2"):
        load_config(overrides={"reward.safety.red_stop_decel_mps2": -1.0})


def test_follow_target_speed_is_off_in_the_paper_config_and_brakes_behind_the_agent_ahead_when_on() -> None:
    assert CFG.reward.safety.follow_decel_mps2 == 0.0
    # Ego at 6 m/s: an agent 8 m ahead at 2 m/s, one 1 m ahead standing, none.
    q = rows(3, speed=6.0)
    q[:, QUANTITY["agent_ahead_distance"]] = [8.0, 1.0, -1.0]
    q[:, QUANTITY["agent_closing_speed"]] = [4.0, 6.0, 0.0]
    paper = StageAwareReward(CFG.reward, stage=4)
    assert np.allclose(paper.target_speed(q), 6.5), "the paper's target ignores the traffic"
    tuned = load_config(overrides={"reward.safety.follow_decel_mps2": 3.0})
    r = StageAwareReward(tuned.reward, stage=4)
    assert np.allclose(r.target_speed(q), [math.sqrt(2.0**2 + 2 * 3.0 * (8.0 - 2.0)), 0.0, 6.5])
    # A leader faster than the road's target leaves the target as it was.
    q[0, QUANTITY["agent_closing_speed"]] = -4.0
    assert r.target_speed(q)[0] == pytest.approx(6.5)
    # Standing 1 m behind a stopped agent scores like cruising on target.
    q[1, QUANTITY["speed"]] = 0.0
    r.reset(3)
    call(r, q)
    assert r.last_terms["safety"][1] == pytest.approx(0.9)
    for key, bad_value in (("follow_decel_mps2", -1.0), ("follow_gap_m", float("nan"))):
        with pytest.raises(coral.ConfigError, match=key):
            load_config(overrides={f"reward.safety.{key}": bad_value})


def test_smoothness_terms() -> None:
    r = StageAwareReward(CFG.reward, stage=1)
    r.reset(1)
    call(r, rows(1, steer=0.2, throttle=0.5, brake=0.0, speed=3))
    # From the zero action: -0.08 ||da||^2 - 0.05 |d steer|.
    assert math.isclose(r.last_terms["smoothness"][0], 0.15 * (-0.08 * (0.04 + 0.25) - 0.05 * 0.2), rel_tol=1e-5)
    call(r, rows(1, steer=0.2, throttle=0.5, brake=0.5, speed=3))
    assert math.isclose(r.last_terms["smoothness"][0], 0.15 * (-0.08 * 0.25 - 0.30), rel_tol=1e-5)


def test_rule_terms_active_from_stage_2_with_ramp() -> None:
    for stage, ramp, w in ((1, 1.0, 0.0), (2, 0.5, 0.25), (4, 1.0, 1.0)):
        r = StageAwareReward(CFG.reward, stage=stage)
        r.set_stage(stage, ramp)
        r.reset(1)
        call(r, rows(1, red_violation=1.0, speed=5.0))
        assert math.isclose(r.last_terms["rules"][0], w * -8.0)
    r = StageAwareReward(CFG.reward, stage=4)
    r.reset(1)
    call(r, rows(1, in_stop_zone=1.0, speed=1.0))
    assert r.last_terms["rules"][0] == 0.0
    call(r, rows(1, in_stop_zone=1.0, speed=0.1))
    assert r.last_terms["rules"][0] == 1.0, "stop bonus once"
    call(r, rows(1, in_stop_zone=1.0, speed=0.0))
    assert r.last_terms["rules"][0] == 0.0
    call(r, rows(1, red_resume=1.0, speed=1.0))
    assert r.last_terms["rules"][0] == 1.0, "resume bonus"
    # No resumption without a stop: met red, never stopped, crossed on green.
    r.reset(1)
    call(r, rows(1, in_stop_zone=1.0, speed=4.0))
    call(r, rows(1, red_resume=1.0, speed=4.0))
    assert r.last_terms["rules"][0] == 0.0, "no resume bonus without stopping"
    # Stopped at one light, ran the next: the stop does not carry over.
    r.reset(1)
    call(r, rows(1, in_stop_zone=1.0, speed=0.0))
    call(r, rows(1, red_resume=1.0, speed=3.0))
    call(r, rows(1, red_resume=1.0, speed=3.0))
    assert r.last_terms["rules"][0] == 0.0, "one stop, one resumption"


def test_terminal_rewards_and_clipping() -> None:
    for stage, d0 in ((0, 12.0), (4, 120.0), (2, 50.0)):
        r = StageAwareReward(CFG.reward, stage=stage)
        r.reset(1)
        call(r, rows(1, route_initial=d0, speed=5.0), done=1, reason=GOAL)
        s_d, s_k = max(0.75, d0 / 25), 1 + 0.4 * stage
        assert math.isclose(r.last_terms["terminal"][0], 100 * s_d * s_k, rel_tol=1e-6)
    r = StageAwareReward(CFG.reward, stage=3)
    r.reset(5)
    q = rows(5, speed=5.0)
    r(q, np.ones(5, np.uint8), np.array([COLLISION, TIMEOUT, STUCK, OVERSPEED, 0], np.uint8))
    assert list(r.last_terms["terminal"]) == [-60.0, -10.0, 0.0, CFG.reward.terminal.overspeed, 0.0]
    assert CFG.reward.terminal.overspeed == -60.0
    # Per-step clip to [-10, 10], terminal added outside it.
    r = StageAwareReward(CFG.reward, stage=4)
    r.reset(1)
    total = call(r, rows(1, red_violation=1.0, speed=30.0, lateral_deviation=40.0), done=1, reason=COLLISION)
    assert math.isclose(total[0], -10.0 - 60.0)
    assert set(r.finished_terms[0]) == {"mission", "route", "safety", "smoothness", "rules", "terminal", "total"}


def test_policy_layer_shapes() -> None:
    import torch
    from stable_baselines3 import PPO

    from coral.systems.multistream import policy_kwargs
    from coral.envs.vec_env import CoralVecEnv
    from conftest import ProgressReward

    for bins, fused in ((64, 192), (0, 128), (128, 192)):
        env = CoralVecEnv(2, reward_fn=ProgressReward(), town=coral.DEFAULT_PRESET, config={"lidar": {"n_bins": bins}})
        model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, policy_kwargs=policy_kwargs(CFG.policy, env.layout),
                    device="cpu")
        pol = model.policy
        fe = pol.features_extractor
        shapes = {name: [tuple(m.weight.shape) for m in enc if isinstance(m, torch.nn.Linear)]
                  for name, enc in fe.encoders.items()}
        expect = {"telemetry": [(32, 4), (32, 32)], "route": [(64, 26), (64, 64)], "rules": [(32, 5), (32, 32)]}
        if bins:
            expect["lidar"] = [(64, bins), (64, 64)]
        assert shapes == expect
        assert [tuple(m.weight.shape) for m in fe.fusion if isinstance(m, torch.nn.Linear)] == \
            [(1024, fused), (512, 1024), (256, 512)]
        lin = lambda seq: [tuple(m.weight.shape) for m in seq if isinstance(m, torch.nn.Linear)]  # noqa: E731
        assert lin(pol.mlp_extractor.policy_net) == [(128, 256), (64, 128)]
        assert lin(pol.mlp_extractor.value_net) == [(128, 256), (64, 128)]
        assert tuple(pol.action_net.weight.shape) == (3, 64) and tuple(pol.value_net.weight.shape) == (1, 64)
        assert pol.share_features_extractor


def _flat(d: dict, prefix: str = "") -> dict:
    out: dict = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


#: Each tuned config, the config it names as its base, and the one key it changes.
TUNED = [
    ("coral-overspeed.toml", "coral.toml", "reward.safety.overspeed_weight"),
    ("coral-speedlimit.toml", "coral.toml", "train.overspeed_end_mps"),
    ("coral-governor.toml", "coral.toml", "train.speed_governor_mps"),
    ("coral-redlight.toml", "coral.toml", "train.red_light_end"),
    ("coral-governor-redlight.toml", "coral-governor.toml", "train.red_light_end"),
    ("coral-redstop.toml", "coral.toml", "reward.safety.red_stop_decel_mps2"),
    ("coral-governor-redstop.toml", "coral-governor.toml", "reward.safety.red_stop_decel_mps2"),
    ("coral-stopline.toml", "coral.toml", "train.stop_line_observation"),
    ("coral-lookahead.toml", "coral.toml", "reward.route.waypoint_lookahead_m"),
    ("coral-accel.toml", "coral.toml", "ppo.action_space"),
    ("coral-beta.toml", "coral-accel.toml", "ppo.action_dist"),
    ("coral-squashed.toml", "coral-accel.toml", "ppo.action_dist"),
    ("coral-squashed-kl.toml", "coral-squashed.toml", "ppo.target_kl"),
    ("coral-kl.toml", "coral.toml", "ppo.target_kl"),
    ("coral-squashed-kl3.toml", "coral-squashed-kl.toml", "ppo.squash_bound"),
    ("coral-squashed-kl-redlight.toml", "coral-squashed-kl.toml", "train.red_light_end"),
    ("coral-squashed-kl-redlight-prior.toml", "coral-squashed-kl-redlight.toml", "ppo.exploration_prior"),
    ("coral-clipinf.toml", "coral.toml", "ppo.clip_reward"),
    ("coral-1env.toml", "coral.toml", "train.n_envs"),
    ("coral-prior.toml", "coral.toml", "ppo.exploration_prior"),
    ("coral-stuckend.toml", "coral-stop.toml", "train.stuck_end_steps"),
    ("coral-turns.toml", "coral-stop.toml", "curriculum.turn_fraction"),
    ("coral-stuckend-turns.toml", "coral-stuckend.toml", "curriculum.turn_fraction"),
    ("coral-stuckend-turns-stuckpen.toml", "coral-stuckend-turns.toml", "reward.terminal.stuck"),
    ("coral-stuckend-turns-tolpen.toml", "coral-stuckend-turns-stuckpen.toml", "reward.terminal.tolerance"),
    ("coral-stuckend-turns-routepay.toml", "coral-stuckend-turns.toml", "reward.route.full_pay_speed_mps"),
    ("coral-stuckend-latexp.toml", "coral-stuckend.toml", "reward.route.lateral_exponent"),
    ("coral-stuckend-parked.toml", "coral-stuckend.toml", "traffic.parked_per_km"),
    ("coral-gamma.toml", "coral-beta-traffic.toml", "ppo.gamma"),
    ("coral-traffic-follow.toml", "coral-traffic.toml", "reward.safety.follow_decel_mps2"),
]


@pytest.mark.parametrize("name, base, key", TUNED)
def test_each_tuned_config_differs_from_its_base_config_in_its_one_key(name: str, base: str, key: str) -> None:
    from coral.config import DEFAULT_CONFIG, as_dict

    was = _flat(as_dict(load_config(DEFAULT_CONFIG.parent / base)))
    tuned = _flat(as_dict(load_config(DEFAULT_CONFIG.parent / name)))
    # Both key sets: a table the base leaves empty ([traffic]) has no keys there.
    assert sorted(k for k in was.keys() | tuned.keys() if was.get(k) != tuned.get(k) and k != "source") == [key]


#: Configs that train in traffic (the ``[traffic]`` table and its ramp over
#: the stages) and are otherwise their base: the paper's in the traffic
#: benchmark, and the Beta policy trained in it (the recommended config until
#: 2026-12-21).
WORLDS = [("coral-traffic.toml", "coral.toml"), ("coral-beta-traffic.toml", "coral-beta.toml")]


@pytest.mark.parametrize("name, base", WORLDS)
def test_a_traffic_config_changes_only_the_traffic(name: str, base: str) -> None:
    from coral.config import DEFAULT_CONFIG, as_dict
    from coral.evaluation.autopilot import TRAFFIC_CHECK

    was = _flat(as_dict(load_config(DEFAULT_CONFIG.parent / base)))
    tuned = _flat(as_dict(load_config(DEFAULT_CONFIG.parent / name)))
    changed = {k for k in was.keys() | tuned.keys() if was.get(k) != tuned.get(k) and k != "source"}
    assert changed == {"curriculum.traffic_scale"} | {f"traffic.{k}" for k in TRAFFIC_CHECK}
    assert load_config(DEFAULT_CONFIG.parent / name).traffic == TRAFFIC_CHECK, "the benchmark's densities"


_TOWN05 = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "carla" / "Town05.xodr"


#: The configs that combine several keys, and the study arm (a config plus a
#: study `set`) whose numbers they are: the two must not drift apart.
COMBINED = [
    ("coral-stop.toml", "learning.toml", "stop-kl-long"),
    ("coral-recommended.toml", "stuck-end.toml", "stuckend"),
]


@pytest.mark.skipif(not _TOWN05.is_file(), reason=f"the CARLA maps are not at {_TOWN05.parent} (the studies train on Town05)")
@pytest.mark.parametrize("name, study, arm_name", COMBINED)
def test_each_combined_config_is_the_study_arm_that_measured_it(name: str, study: str, arm_name: str) -> None:
    from coral.config import DEFAULT_CONFIG, as_dict
    from coral.studies.spec import load_study

    arm = load_study(DEFAULT_CONFIG.parent / "studies" / study).arm(arm_name)
    measured = _flat(as_dict(load_config(arm.config, arm.set)))
    combined = _flat(as_dict(load_config(DEFAULT_CONFIG.parent / name)))
    assert measured.keys() == combined.keys()
    assert [k for k in measured if measured[k] != combined[k] and k != "source"] == []
    paper = _flat(as_dict(CFG))
    assert combined["ppo.action_dist"] == "squashed_gaussian" and paper["ppo.action_dist"] == "gaussian"


def test_every_tuned_config_is_tested_against_its_base() -> None:
    from coral.config import DEFAULT_CONFIG

    assert {p.name for p in DEFAULT_CONFIG.parent.glob("coral-*.toml")} == {name for name, _, _ in TUNED} | {
        name for name, _ in WORLDS} | {name for name, _, _ in COMBINED}
    for name, base in [(n, b) for n, b, _ in TUNED] + WORLDS:
        assert f'base = "{base}"' in (DEFAULT_CONFIG.parent / name).read_text(), name


def test_a_config_with_a_base_states_only_its_change(tmp_path) -> None:
    from coral.config import DEFAULT_CONFIG, ConfigError, as_dict

    (tmp_path / "tuned.toml").write_text(f'base = "{DEFAULT_CONFIG}"\n[train]\nn_envs = 8\n[reward.safety]\nv_min_mps = 2.0\n')
    tuned, paper = _flat(as_dict(load_config(tmp_path / "tuned.toml"))), _flat(as_dict(CFG))
    assert sorted(k for k in paper if paper[k] != tuned[k] and k != "source") == ["reward.safety.v_min_mps",
                                                                                   "train.n_envs"]
    (tmp_path / "a.toml").write_text('base = "b.toml"\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.toml")
    (tmp_path / "c.toml").write_text('base = "missing.toml"\n')
    with pytest.raises(FileNotFoundError, match="missing.toml"):
        load_config(tmp_path / "c.toml")
    (tmp_path / "d.toml").write_text("base = 3\n")
    with pytest.raises(ConfigError, match="base = 3"):
        load_config(tmp_path / "d.toml")
    (tmp_path / "e.toml").write_text(f'base = "{DEFAULT_CONFIG}"\n[train]\nn_env = 8\n')
    with pytest.raises(ConfigError, match="n_env"):
        load_config(tmp_path / "e.toml")


def test_stage_evaluations_scale_with_a_short_budget() -> None:
    from coral.training.callbacks import stage_eval_episodes

    cfg = load_config()
    assert stage_eval_episodes(cfg, 500_000) == 10, "the paper's budget: the paper's 10"
    assert stage_eval_episodes(cfg, 1_000_000) == 10
    assert stage_eval_episodes(cfg, 250_000) == 5
    assert stage_eval_episodes(cfg, 60_000) == 2, "at least 2"
    assert stage_eval_episodes(cfg, 8192) == 0, "none below train.stage_eval_min_steps (50k)"
    always = load_config(overrides={"train.stage_eval_min_steps": 0})
    assert stage_eval_episodes(always, 8192) == 2
    off = load_config(overrides={"train.stage_eval_episodes": 0})
    assert stage_eval_episodes(off, 8192) == 0
    with pytest.raises(ConfigError, match="stage_eval_episodes"):
        load_config(overrides={"train.stage_eval_episodes": -1})
    with pytest.raises(ConfigError, match="stage_eval_min_steps = -1"):
        load_config(overrides={"train.stage_eval_min_steps": -1})


def test_vehicle_config_reaches_the_simulator() -> None:
    from coral.systems import get_system

    cfg = load_config()
    assert cfg.vehicle.model == "dynamic", "the default car"
    assert get_system("coral").model_env(cfg)["vehicle"] == {"model": "dynamic"}
    slow = load_config(overrides={"vehicle.params.drive_lag_s": 0.2})
    env = get_system("e2e_ppo").model_env(slow)
    assert env["vehicle"] == {"model": "dynamic", "drive_lag_s": 0.2} and env["camera"] == {"enabled": True}
    with pytest.raises(ConfigError, match="vehicle.model"):
        load_config(overrides={"vehicle.model": "bicycle"})
    # The simulator checks the other fields by name.
    world = coral.World.town("grid", 0)
    with pytest.raises(coral.ParseError, match="drive_lag"):
        coral.BatchEnv(world, 1, json.dumps({"vehicle": {"model": "dynamic", "drive_lagg_s": 0.2}}))
