"""The camera baselines' observations and an end-to-end baseline run:
observation sizes, no LiDAR or rule values, the fresh-episode lane values,
and `coral train --system` → `coral eval` on the saved model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coral import BatchEnv, World
from coral import vae as vae_mod
from coral.cli import main
from coral.config import ConfigError, load_config
from coral.sim.quantities import QUANTITY
from coral.sim.layout import ObservationLayout
from coral.systems import get_system
from coral.systems.models import load_model_system
from coral.training.train import RunSpec, env_config, train
from coral.vae import ConvVae, VaeParams, train_vae

CFG = load_config()


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world() -> World:
    return World.town("compact", 0)


def tiny_vae(latent: int) -> ConvVae:
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    return ConvVae(vae_mod.camera_classes(), latent).eval()


def baseline_env(world: World, system: str, n: int = 4) -> BatchEnv:
    cfg = env_config(CFG, CFG.stage[4], system)
    return BatchEnv(world, n, json.dumps(cfg), seed=3, threads=1)


@pytest.mark.parametrize("system", ["e2e_ppo", "curla_ppo"])
def test_baseline_observation_is_latent_aux_and_route_only(world: World, system: str) -> None:
    assert get_system(system).lidar_bins(CFG) == 0
    sim = baseline_env(world, system)
    layout = ObservationLayout.for_bins(0)
    obs_obs = get_system(system).observer(CFG, layout, tiny_vae(get_system(system).latent_dim))
    route = layout.stream("route")
    assert obs_obs.dim == get_system(system).latent_dim + len(get_system(system).aux) + (route.stop - route.start)
    assert obs_obs.dim == {"e2e_ppo": 95 + 5 + 26, "curla_ppo": 64 + 3 + 26}[system]
    # The simulator vector of a baseline env has no LiDAR bins; the rules
    # stream is left out of the observation.
    assert sim.obs_dim == 4 + 26 + 5
    for _ in range(5):
        sim.step(np.ascontiguousarray(sim.autopilot_actions()))
    o = obs_obs(sim)
    assert o.shape == (4, obs_obs.dim) and o.dtype == np.float32 and np.isfinite(o).all()
    lat = get_system(system).latent_dim
    np.testing.assert_allclose(o[:, :lat], vae_mod.encode(obs_obs.vae, sim.camera()), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(o[:, lat + len(get_system(system).aux):], sim.obs()[:, route])
    rules = [f for f in layout.fields if f["stream"] == "rules"]
    assert rules and all(f["offset"] >= route.stop or f["offset"] + f["count"] <= route.start for f in rules)
    # Auxiliary state against the step's quantities.
    q = sim.quantities()
    aux = o[:, lat:lat + len(get_system(system).aux)]
    speed_col = get_system(system).aux.index("speed_mps")
    np.testing.assert_allclose(aux[:, speed_col], q[:, QUANTITY["speed"]], rtol=1e-4, atol=1e-4)
    if system == "e2e_ppo":
        e = CFG.baselines.e2e
        np.testing.assert_allclose(aux[:, 3], q[:, QUANTITY["lane_offset"]] / e.centring_max_m, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(aux[:, 4], np.degrees(q[:, QUANTITY["lane_heading_error"]]) / e.angle_max_deg,
                                   rtol=1e-4, atol=1e-5)


def test_lidar_config_is_refused_for_the_baselines() -> None:
    with pytest.raises(Exception, match="without LiDAR"):
        get_system("curla_ppo").observer(CFG, ObservationLayout.for_bins(64), tiny_vae(64))


def test_e2e_env_adds_its_own_episode_ends() -> None:
    extra = get_system("e2e_ppo").env_config(CFG)
    assert extra["camera"]["enabled"] and extra["lane_departure_m"] == 3.0
    assert "lane_departure_m" not in get_system("curla_ppo").env_config(CFG) and get_system("coral").env_config(CFG) == {}
    assert get_system("curla_ppo").env_config(CFG)["stopped_steps"] == 100 and "stopped_steps" not in extra


def test_coral_speed_limit_end_is_off_in_the_paper_config_and_ends_episodes_when_on(world: World) -> None:
    from coral.sim.quantities import REASONS

    assert CFG.train.overspeed_end_mps == 0.0
    tuned = load_config(ROOT / "configs" / "coral-speedlimit.toml")
    assert get_system("coral").env_config(tuned) == {"overspeed_mps": 10.0}
    # The autopilot's steering at full throttle: the episode ends for speed
    # at the first step above 10 m/s, and not before.
    sim = BatchEnv(world, 1, json.dumps(env_config(tuned, tuned.stage[4])), seed=3, threads=1)
    last = 0.0
    for _ in range(1000):
        act = np.array(sim.autopilot_actions(), dtype=np.float32)
        act[:, 1:] = [1.0, 0.0]
        sim.step(act)
        speed = float(sim.quantities()[0, QUANTITY["speed"]])
        if sim.done()[0]:
            break
        last = speed
    assert REASONS[int(sim.reasons()[0])] == "overspeed" and speed > 10.0 >= last
    with pytest.raises(ConfigError, match="train.overspeed_end_mps"):
        load_config(overrides={"train.overspeed_end_mps": -1.0})


def test_coral_speed_governor_is_off_in_the_paper_config_and_caps_the_vehicle_when_on(world: World) -> None:
    assert CFG.train.speed_governor_mps == 0.0
    tuned = load_config(ROOT / "configs" / "coral-governor.toml")
    assert get_system("coral").env_config(tuned) == {"vehicle": {"max_speed_mps": 10.0}}
    sims = {name: BatchEnv(world, 1, json.dumps(env_config(c, c.stage[4])), seed=3, threads=1)
            for name, c in (("paper", CFG), ("governor", tuned))}
    top = {}
    for name, sim in sims.items():
        top[name] = 0.0
        for _ in range(300):
            act = np.array(sim.autopilot_actions(), dtype=np.float32)
            act[:, 1:] = [1.0, 0.0]
            sim.step(act)
            if sim.done()[0]:
                break
            top[name] = max(top[name], float(sim.quantities()[0, QUANTITY["speed"]]))
    assert top["governor"] == pytest.approx(10.0, abs=1e-4) and top["paper"] > 10.5
    with pytest.raises(ConfigError, match="train.speed_governor_mps"):
        load_config(overrides={"train.speed_governor_mps": float("nan")})


def test_stuck_end_is_off_in_the_paper_config_and_ends_stage_0_and_1_episodes_when_on() -> None:
    from coral.sim.quantities import REASONS
    from coral.training.curriculum import Curriculum

    assert CFG.train.stuck_end_steps == 0
    paper = Curriculum.from_config(CFG)
    assert [p["tolerances"].get("stuck_steps") for p in paper.stage_params] == [None, None, 260, 190, 130]
    tuned = load_config(ROOT / "configs" / "coral-stuckend.toml")
    cur = Curriculum.from_config(tuned)
    # Only the stages without a stuck criterion of their own get one.
    assert [p["tolerances"].get("stuck_steps") for p in cur.stage_params] == [260, 260, 260, 190, 130]
    assert [{**p, "tolerances": {k: v for k, v in p["tolerances"].items() if k != "stuck_steps"}}
            for p in cur.stage_params[:2]] == [
        {**p, "tolerances": {k: v for k, v in p["tolerances"].items() if k != "stuck_steps"}}
        for p in tuned.stage[:2]], "nothing else changes"
    # In the simulator: a Stage-0 car that never moves ends as stuck on the
    # 260th step with the tuned table; with the paper's it runs to the limit.
    town = World.town("grid", 0)
    ends = {}
    for name, c in (("tuned", cur), ("paper", paper)):
        env = {**env_config(tuned, c.stage_params[0]), "max_steps": 400}
        sim = BatchEnv(town, 1, json.dumps(env), seed=3, threads=1)
        for k in range(1, 500):
            sim.step(np.array([[0.0, 0.0, 1.0]], dtype=np.float32))
            if sim.done()[0]:
                ends[name] = (k, REASONS[int(sim.reasons()[0])])
                break
    assert ends == {"tuned": (260, "stuck"), "paper": (400, "timeout")}
    with pytest.raises(ConfigError, match="train.stuck_end_steps"):
        load_config(overrides={"train.stuck_end_steps": -1})


def test_stuck_end_reward_is_none_in_the_paper_config_and_the_stuck_value_when_set() -> None:
    from coral.sim.quantities import REASONS
    from coral.rewards.stage_aware import StageAwareReward

    code = {name: c for c, name in REASONS.items()}
    reasons = np.array([code["stuck"], code["timeout"], code["collision"], 0], np.uint8)
    q = np.zeros((len(reasons), len(QUANTITY)), np.float32)
    assert CFG.reward.terminal.stuck == 0.0
    assert list(StageAwareReward(CFG.reward, stage=2).terminal(q, reasons)) == [0.0, -10.0, -60.0, 0.0]
    tuned = load_config(ROOT / "configs" / "coral-stuckend-turns-stuckpen.toml")
    assert list(StageAwareReward(tuned.reward, stage=2).terminal(q, reasons)) == [-60.0, -10.0, -60.0, 0.0]
    with pytest.raises(ConfigError, match="reward.terminal.stuck"):
        load_config(overrides={"reward.terminal.stuck": "a lot"})


def test_tolerance_end_reward_is_none_in_the_paper_config_and_the_tolerance_value_when_set() -> None:
    from coral.sim.quantities import REASONS
    from coral.rewards.stage_aware import StageAwareReward

    code = {name: c for c, name in REASONS.items()}
    ends = ["sidewalk", "off_road", "off_route", "opposite_lane", "lane_departure", "stuck", "timeout", "goal"]
    reasons = np.array([code[k] for k in ends] + [0], np.uint8)
    q = np.zeros((len(reasons), len(QUANTITY)), np.float32)
    q[:, QUANTITY["route_initial"]] = 25.0  # s_d = 1
    assert CFG.reward.terminal.tolerance == 0.0
    goal = 100.0 * (1 + 0.4 * 2)
    paper = StageAwareReward(CFG.reward, stage=2).terminal(q, reasons)
    assert list(paper) == [0.0] * 5 + [0.0, -10.0, goal, 0.0]
    tuned = load_config(ROOT / "configs" / "coral-stuckend-turns-tolpen.toml")
    assert list(StageAwareReward(tuned.reward, stage=2).terminal(q, reasons)) == [-60.0] * 5 + [-60.0, -10.0, goal, 0.0]
    with pytest.raises(ConfigError, match="reward.terminal.tolerance"):
        load_config(overrides={"reward.terminal.tolerance": [1]})


def test_route_term_pays_in_full_in_the_paper_config_and_in_proportion_to_speed_when_set() -> None:
    from coral.rewards.stage_aware import StageAwareReward

    # Rows: aligned on the centreline at 0, 1.25 and 5 m/s; standing in a red
    # light's stop zone; standing 3 m off a 3.5 m lane, turned across it (a
    # negative term).
    speed = [0.0, 1.25, 5.0, 0.0, 0.0]
    q = np.zeros((5, len(QUANTITY)), np.float32)
    q[:, QUANTITY["speed"]] = speed
    q[:, QUANTITY["route_alignment"]] = 1.0
    q[:, QUANTITY["lane_width"]] = 3.5
    q[3, QUANTITY["in_stop_zone"]] = 1.0
    q[4, QUANTITY["lateral_deviation"]] = 3.0
    q[4, QUANTITY["route_alignment"]] = 0.0
    q[4, QUANTITY["waypoint_angle"]] = np.pi / 2
    q[4, QUANTITY["heading_error"]] = np.pi / 2
    assert CFG.reward.route.full_pay_speed_mps == 0.0
    paper = StageAwareReward(CFG.reward).route(q)
    full = 0.6 * (0.25 + 0.75) + 0.4
    off = 0.4 * (1 - 3.0 / 1.75 - 0.25)
    assert off < 0
    np.testing.assert_allclose(paper, [full, full, full, full, off], rtol=1e-6)
    tuned = load_config(ROOT / "configs" / "coral-stuckend-turns-routepay.toml")
    assert tuned.reward.route.full_pay_speed_mps == 2.5
    np.testing.assert_allclose(StageAwareReward(tuned.reward).route(q), [0.0, full / 2, full, full, off], rtol=1e-6)
    for bad in (-1.0, 50.0, float("nan")):
        with pytest.raises(ConfigError, match="reward.route.full_pay_speed_mps"):
            load_config(overrides={"reward.route.full_pay_speed_mps": bad})


def test_lateral_cost_is_linear_in_the_paper_config_and_steeper_near_the_centreline_when_set() -> None:
    from coral.rewards.stage_aware import StageAwareReward

    # Aligned rows on a 3.5 m lane (half width 1.75 m), 0 / 0.4375 / 1.75 /
    # 3.5 m off the centreline, one to the left (negative), at 5 m/s.
    lat = [0.0, -0.4375, 1.75, 3.5]
    q = np.zeros((4, len(QUANTITY)), np.float32)
    q[:, QUANTITY["speed"]] = 5.0
    q[:, QUANTITY["route_alignment"]] = 1.0
    q[:, QUANTITY["lane_width"]] = 3.5
    q[:, QUANTITY["lateral_deviation"]] = lat
    assert CFG.reward.route.lateral_exponent == 1.0
    align = 0.6 * (0.25 + 0.75)
    np.testing.assert_allclose(StageAwareReward(CFG.reward).route(q),
                               [align + 0.4 * (1 - x) for x in (0.0, 0.25, 1.0, 2.0)], rtol=1e-6)
    tuned = load_config(ROOT / "configs" / "coral-stuckend-latexp.toml")
    assert tuned.reward.route.lateral_exponent == 0.5
    # The square root inside the lane (0.25 -> 0.5), the paper's cost at the
    # lane's edge and beyond it.
    np.testing.assert_allclose(StageAwareReward(tuned.reward).route(q),
                               [align + 0.4 * (1 - x) for x in (0.0, 0.5, 1.0, 2.0)], rtol=1e-6)
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="reward.route.lateral_exponent"):
            load_config(overrides={"reward.route.lateral_exponent": bad})


def test_turn_fraction_is_off_in_the_paper_config_and_makes_training_routes_turn_when_on() -> None:
    from coral.evaluation.route_kinds import route_kind
    from coral.training.curriculum import Curriculum

    assert CFG.curriculum.turn_fraction == [0.0] * 5
    paper = Curriculum.from_config(CFG)
    assert all("turn_fraction" not in p for p in paper.stage_params), "the paper's stage tables are what they were"
    tuned = load_config(ROOT / "configs" / "coral-turns.toml")
    cur = Curriculum.from_config(tuned)
    assert [p.get("turn_fraction", 0.0) for p in cur.stage_params] == [0.0, 0.0, 0.5, 0.5, 0.5]
    town = World.town("grid", 0)
    kinds = {}
    for name, c in (("paper", paper), ("all", Curriculum.from_config(
            load_config(overrides={"curriculum.turn_fraction": [0.0, 0.0, 1.0, 1.0, 1.0]})))):
        sim = BatchEnv(town, 16, json.dumps(env_config(CFG, c.stage_params[2])), seed=11, threads=1)
        kinds[name] = [route_kind(sim.episode(i)) for i in range(16)]
        # set_stage passes it on too: Stage-3 episodes after the next resets.
        sim.set_stage(json.dumps(c.stage_params[3]))
        sim.reset(seed=12)
        kinds[name] += [route_kind(sim.episode(i)) for i in range(16)]
    assert "straight" not in kinds["all"], kinds["all"]
    assert "straight" in kinds["paper"], kinds["paper"]
    with pytest.raises(ConfigError, match="curriculum.turn_fraction"):
        load_config(overrides={"curriculum.turn_fraction": [0.0, 0.0, 1.5, 0.0, 0.0]})
    with pytest.raises(ConfigError, match="curriculum.turn_fraction"):
        load_config(overrides={"curriculum.turn_fraction": [0.5]})


def test_curla_env_ends_an_episode_after_five_seconds_at_a_standstill(world: World) -> None:
    from coral.sim.quantities import REASONS

    sim = baseline_env(world, "curla_ppo", n=2)
    for k in range(1, 200):
        sim.step(np.zeros((2, 3), dtype=np.float32))
        if sim.done().any():
            break
    assert k == 100 and REASONS[int(sim.reasons()[0])] == "stuck"


def test_a_fresh_episode_starts_on_its_lane_centre(world: World) -> None:
    # The observer puts lane values of 0 into a fresh episode's first
    # observation; the start state must make that true.
    sim = BatchEnv(world, 8, json.dumps(env_config(CFG, CFG.stage[0], "e2e_ppo")), seed=5, threads=1)
    seen = 0
    fresh = np.ones(8, dtype=bool)
    for _ in range(400):
        sim.step(np.ascontiguousarray(sim.autopilot_actions()))
        q = sim.quantities()
        first = fresh & (q[:, QUANTITY["episode_step"]] == 1)
        # One step at rest from the start moves the car by millimetres.
        assert np.all(np.abs(q[first, QUANTITY["lane_offset"]]) < 0.02)
        assert np.all(np.abs(q[first, QUANTITY["lane_heading_error"]]) < 0.02)
        seen += int(first.sum())
        fresh = sim.done() != 0
    assert seen >= 8


@pytest.mark.parametrize("system", ["curla_ppo"])
def test_baseline_trains_saves_and_evaluates(world: World, system: str, tmp_path: Path) -> None:
    frames = np.random.default_rng(0).integers(0, len(vae_mod.camera_classes()), (30, 80, 160), dtype=np.uint8)
    res = train_vae(frames, VaeParams(latent_dim=get_system(system).latent_dim, max_epochs=1, batch_size=10), tmp_path / "vae",
                    progress=False)
    cfg = load_config(overrides={"train.stage_eval_episodes": 1, "train.stage_eval_min_steps": 0,
                                 "train.episode_step_limit": 60,
                                 "train.checkpoint_every_steps": 0})
    out = tmp_path / "run"
    train(RunSpec(config=cfg, map="compact", out=out, seed=0, total_steps=2048, progress=False, system=system,
                  vae=res.model_path))
    meta = json.loads((out / "run.json").read_text())
    assert meta["system"] == system and meta["lidar_bins"] == 0
    ms = load_model_system(out / "final")
    assert ms.system == system and ms.observer is not None and ms.observer.dim == 64 + 3 + 26
    assert (out / "final" / "vae.pt").is_file()
    rows = (out / "stage_evals" / "stage4_end.jsonl").read_text().splitlines()
    assert len(rows) == 1
    ev = tmp_path / "eval"
    assert main(["eval", "--model", str(out), "--maps", "compact", "--n", "2", "--out", str(ev), "--quiet"]) == 0
    assert len((ev / "compact" / "results.jsonl").read_text().splitlines()) == 2
    played = json.loads((ev / "eval.json").read_text())["model_env_config"]
    assert played["camera"] == {"enabled": True} and played["stopped_steps"] == 100
    # A baseline run cannot be resumed as another system.
    with pytest.raises(Exception, match="system"):
        train(RunSpec(config=cfg, map="compact", out=out, seed=0, total_steps=4096, resume=True, progress=False))


def test_baseline_needs_a_vae_of_its_latent_size(tmp_path: Path) -> None:
    with pytest.raises(Exception, match="needs --vae"):
        train(RunSpec(config=CFG, map="compact", out=tmp_path / "a", system="e2e_ppo", progress=False))
    with pytest.raises(Exception, match="system 'bogus'"):
        train(RunSpec(config=CFG, map="compact", out=tmp_path / "b", system="bogus", progress=False))


def _drive_through_reds(world: World, stage: dict, n: int = 16, steps: int = 1500) -> tuple[int, list[str]]:
    """The autopilot's steering at a cruise throttle and no brake, so the
    cars run the reds they meet: (red lights run, names of the reasons
    episodes ended with)."""
    from coral.sim.quantities import REASONS

    sim = BatchEnv(world, n, json.dumps(env_config(CFG, stage)), seed=5, threads=1)
    runs, ended = 0, []
    for _ in range(steps):
        act = np.array(sim.autopilot_actions(), dtype=np.float32)
        speed = sim.quantities()[:, QUANTITY["speed"]]
        act[:, 1] = np.where(speed < 6.0, 0.6, 0.0)
        act[:, 2] = 0.0
        sim.step(act)
        runs += int(np.count_nonzero(sim.quantities()[:, QUANTITY["red_violation"]] > 0.5))
        ended += [REASONS[int(r)] for r in sim.reasons()[sim.done() > 0]]
    return runs, ended


def test_red_light_end_is_off_in_the_paper_config_and_ends_training_episodes_from_stage_2_when_on() -> None:
    from coral.training.curriculum import Curriculum

    assert CFG.train.red_light_end is False
    tuned = load_config(ROOT / "configs" / "coral-redlight.toml")
    assert tuned.train.red_light_end is True
    paper = Curriculum.from_config(tuned)
    assert all("red_lights" not in p["tolerances"] for p in paper.stage_params), "off unless asked for"
    cur = Curriculum.from_config(tuned, red_light_end=True)
    # From the first stage whose rule-compliance weight is positive.
    assert [tuned.reward.weights[k][4] > 0 for k in range(5)] == [False, False, True, True, True]
    assert [p["tolerances"].get("red_lights") for p in cur.stage_params] == [None, None, 1, 1, 1]
    assert [{**p, "tolerances": {k: v for k, v in p["tolerances"].items() if k != "red_lights"}}
            for p in cur.stage_params] == list(tuned.stage), "nothing else changes"
    # In the simulator: the first red light run ends the episode as red_light
    # with the stage table that has it, and not without it.
    town = World.town("grid", 0)
    runs, ended = _drive_through_reds(town, cur.stage_params[4])
    assert runs > 0 and ended.count("red_light") == runs
    runs, ended = _drive_through_reds(town, paper.stage_params[4])
    assert runs > 0 and "red_light" not in ended
    # The reward of that end is reward.terminal.red_light (R_crash's value).
    from coral.sim.quantities import REASONS
    from coral.rewards.stage_aware import StageAwareReward

    code = next(c for c, name in REASONS.items() if name == "red_light")
    r = StageAwareReward(tuned.reward, stage=4)
    assert r.terminal(np.zeros((1, len(QUANTITY)), np.float32), np.array([code], np.uint8))[0] == -60.0
    with pytest.raises(ConfigError, match="train.red_light_end"):
        load_config(overrides={"train.red_light_end": 1})
