"""The PPO options beyond the paper's (issue 18): the policy's action
distributions (ppo.action_dist) and action spaces (ppo.action_space):
densities against closed forms and torch.distributions, samples inside the
box, the deterministic action, the steer/accel mapping, and train -> save
-> load -> eval with each; the reward normalizer's clip (ppo.clip_reward);
the limit on an update's KL divergence (ppo.target_kl)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from coral._sim import ConfigError, InputError  # noqa: E402
from coral.cli import main  # noqa: E402
from coral.config import ACTION_DISTS, ACTION_SPACE_NAMES, load_config  # noqa: E402
from coral.envs.actions import ACTION_SPACES, get_action_space  # noqa: E402
from coral.systems.distributions import BetaDistribution, CoralPolicy, action_box, deterministic_box_actions  # noqa: E402
from coral.systems.models import load_policy  # noqa: E402
from coral.training.train import RunSpec, train  # noqa: E402


def _inv_softplus(y: float) -> float:
    return math.log(math.expm1(y))


def _beta(alpha: list[float], beta: list[float]) -> BetaDistribution:
    """A BetaDistribution whose concentrations are exactly alpha and beta."""
    params = torch.tensor([[_inv_softplus(a - 1.0) for a in alpha] + [_inv_softplus(b - 1.0) for b in beta]],
                          dtype=torch.float64)
    return BetaDistribution(len(alpha)).proba_distribution(params)


def test_beta_log_prob_entropy_and_mean_on_hand_picked_values() -> None:
    d = _beta([2.0, 1.5], [3.0, 1.5])
    # y = 2u - 1: the density of y is that of u = 0.6 (Beta(2, 3): 12 u (1-u)^2 = 1.152) over 2,
    # and of u = 0.5 under Beta(1.5, 1.5) (density 8 sqrt(u (1-u)) / pi = 4 / pi) over 2.
    y = torch.tensor([[0.2, 0.0]], dtype=torch.float64)
    expected = math.log(1.152 / 2) + math.log(4 / math.pi / 2)
    assert d.log_prob(y).item() == pytest.approx(expected, rel=1e-9)
    ref = [torch.distributions.Beta(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64))
           for a, b in ((2.0, 3.0), (1.5, 1.5))]
    assert d.entropy().item() == pytest.approx(sum(r.entropy().item() + math.log(2) for r in ref), rel=1e-9)
    # the deterministic action is the mean: 2 * 2/5 - 1 and 0
    np.testing.assert_allclose(d.mode().numpy(), [[-0.2, 0.0]], atol=1e-12)
    # log-probabilities stay finite at the ends of the interval
    assert torch.isfinite(d.log_prob(torch.tensor([[-1.0, 1.0]], dtype=torch.float64))).all()


def test_beta_samples_stay_in_the_interval_and_follow_the_density() -> None:
    torch.manual_seed(0)
    d = _beta([2.0, 5.0], [3.0, 1.2])
    s = torch.stack([d.sample()[0] for _ in range(4000)])
    assert float(s.min()) >= -1.0 and float(s.max()) <= 1.0
    # sample means of 2u - 1 against 2 a / (a + b) - 1
    np.testing.assert_allclose(s.mean(0).numpy(), [2 * 2 / 5 - 1, 2 * 5 / 6.2 - 1], atol=0.03)


def test_squashed_gaussian_log_prob_matches_torch_tanh_transform() -> None:
    from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution

    mean = torch.tensor([[0.3, -1.2]], dtype=torch.float64)
    log_std = torch.tensor([-0.5, 0.2], dtype=torch.float64)
    d = SquashedDiagGaussianDistribution(2).proba_distribution(mean, log_std)
    ref = torch.distributions.TransformedDistribution(torch.distributions.Normal(mean, log_std.exp()),
                                                      [torch.distributions.TanhTransform()])
    a = torch.tensor([[0.5, -0.9]], dtype=torch.float64)
    # SB3 adds epsilon = 1e-6 inside log(1 - a^2): a relative error of ~1e-6
    assert d.log_prob(a).item() == pytest.approx(ref.log_prob(a).sum().item(), abs=1e-4)
    np.testing.assert_allclose(d.mode().numpy(), np.tanh(mean.numpy()), atol=1e-12)


def test_squashed_gaussian_recovers_its_samples_however_far_out_the_mean() -> None:
    """PPO stores the squashed action and recomputes its log-probability
    from it by atanh: that must be the sample's own log-probability even
    where the actor's output is far beyond tanh's float32 range, and the
    entropy estimate (minus the mean log-probability) must stay bounded
    there (unbounded, it drove two Town05 seeds to NaN)."""
    torch.manual_seed(0)
    log_std = torch.tensor([-0.5, -0.5])
    estimates = []
    for far in (1e2, 1e4, 1e6):
        d = CoralPolicy(gym.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32),
                        gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32), lambda _: 1e-4,
                        action_dist="squashed_gaussian").action_dist
        d.proba_distribution(torch.tensor([[far, -far]] * 512), log_std)
        a = d.sample()
        stored = d.log_prob(a)
        exact = d.log_prob(a, d.gaussian_actions)
        np.testing.assert_allclose(stored.numpy(), exact.numpy(), atol=0.05)
        assert bool((a.abs() < 1.0).all()) and bool(torch.isfinite(stored).all())
        estimates.append(-float(stored.mean()))
    assert max(estimates) - min(estimates) < 0.5, estimates
    # near the centre the bound changes the mean by under 1 %
    d.proba_distribution(torch.tensor([[0.5, -1.0]]), log_std)
    np.testing.assert_allclose(d.distribution.mean.numpy(), [[0.5, -1.0]], rtol=0.01)


def test_squash_bound_bounds_mean_and_samples_and_travels_with_the_model(tmp_path: Path) -> None:
    obs_space = gym.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    box = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
    torch.manual_seed(0)
    d = CoralPolicy(obs_space, box, lambda _: 1e-4, action_dist="squashed_gaussian", squash_bound=3.0).action_dist
    d.proba_distribution(torch.tensor([[50.0, -50.0]] * 256), torch.tensor([0.5, 0.5]))
    np.testing.assert_allclose(d.distribution.mean.numpy(), [[3.0, -3.0]] * 256, atol=1e-4)
    a = d.sample()
    assert float(d.gaussian_actions.abs().max()) <= 3.0 and float(a.abs().max()) <= math.tanh(3.0) + 1e-6
    # where the default bound (6) leaves tanh a slope of 2.5e-5, 3 leaves 1e-2
    assert 1.0 - math.tanh(3.0) ** 2 > 300 * (1.0 - math.tanh(6.0) ** 2)

    run = tmp_path / "run"
    cfg = load_config(overrides={**TINY, "ppo.action_dist": "squashed_gaussian", "ppo.squash_bound": 3.0})
    train(RunSpec(config=cfg, map="compact", out=run, seed=0, total_steps=512, progress=False))
    p = load_policy(run)
    assert p.model.policy.action_dist.bound == 3.0 and p.model.policy.squash_bound == 3.0
    assert load_config().ppo.squash_bound == 6.0, "the squashed arms before the key ran at 6"
    for bad in (0.0, 9.0, math.inf):
        with pytest.raises(ConfigError, match=f"ppo.squash_bound = {bad}: must be in \\(0, 8\\]"):
            load_config(overrides={"ppo.squash_bound": bad})


@pytest.mark.parametrize("dist", ["squashed_gaussian", "beta"])
@pytest.mark.parametrize("space", ACTION_SPACE_NAMES)
def test_policy_samples_and_deterministic_actions_are_in_the_box(dist: str, space: str) -> None:
    box = get_action_space(space).space()
    obs_space = gym.spaces.Box(-10.0, 10.0, (7,), dtype=np.float32)
    torch.manual_seed(0)
    policy = CoralPolicy(obs_space, box, lambda _: 1e-4, net_arch=[16], action_dist=dist)
    obs = np.random.default_rng(0).normal(0.0, 3.0, (256, 7)).astype(np.float32)
    for deterministic in (False, True):
        a, _ = policy.predict(obs, deterministic=deterministic)
        assert a.shape == (256, box.shape[0])
        assert np.all(a >= box.low) and np.all(a <= box.high), (dist, space, deterministic)
    with torch.no_grad():
        latent = policy.mlp_extractor.forward_actor(policy.extract_features(torch.as_tensor(obs),
                                                                              policy.pi_features_extractor))
        det = deterministic_box_actions(policy, latent, *action_box(policy)).numpy()
    np.testing.assert_allclose(det, policy.predict(obs, deterministic=True)[0], atol=1e-6)
    # training starts near the centre of the box: for steer_accel, coasting
    assert np.abs(det.mean(0) - (box.low + box.high) / 2).max() < 0.1


def test_unknown_distribution_or_space_is_refused_naming_the_key() -> None:
    assert set(ACTION_SPACES) == set(ACTION_SPACE_NAMES)
    assert ACTION_DISTS[0] == "gaussian"
    with pytest.raises(ConfigError, match="ppo.action_dist = 'laplace': one of gaussian, squashed_gaussian, beta"):
        load_config(overrides={"ppo.action_dist": "laplace"})
    with pytest.raises(ConfigError, match="ppo.action_space = 'pedals'"):
        load_config(overrides={"ppo.action_space": "pedals"})
    cfg = load_config()
    assert (cfg.ppo.action_dist, cfg.ppo.action_space) == ("gaussian", "steer_throttle_brake"), "the paper's"


def test_steer_accel_maps_to_steer_throttle_brake() -> None:
    s = get_action_space("steer_accel")
    a = np.array([[0.3, 0.8], [-1.0, -0.25], [0.0, 0.0], [1.0, -1.0]], dtype=np.float32)
    # exact in float32
    np.testing.assert_array_equal(s.to_sim(a), np.array([[0.3, 0.8, 0.0], [-1.0, 0.0, 0.25], [0.0, 0.0, 0.0],
                                                         [1.0, 0.0, 1.0]], dtype=np.float32))
    ident = get_action_space("steer_throttle_brake")
    b = np.array([[0.1, 0.2, 0.3]], dtype=np.float32)
    np.testing.assert_array_equal(ident.to_sim(b), b)
    with pytest.raises(InputError, match="steer_accel: action accel of env 1 is nan"):
        s.to_sim(np.array([[0.0, 0.0], [0.0, np.nan]], dtype=np.float32))
    with pytest.raises(InputError, match=r"expected actions of shape \(n, 2\)"):
        s.to_sim(b)


TINY = {"train.stage_eval_episodes": 0, "train.episode_step_limit": 80, "train.checkpoint_every_steps": 0,
        "ppo.n_steps": 512, "ppo.batch_size": 128, "ppo.n_epochs": 2, "train.n_envs": 4}


@pytest.mark.parametrize("dist,space", [("beta", "steer_accel"), ("squashed_gaussian", "steer_throttle_brake"),
                                        ("gaussian", "steer_accel")])
def test_train_save_load_and_eval_with_each_distribution(tmp_path: Path, dist: str, space: str) -> None:
    cfg = load_config(overrides={**TINY, "ppo.action_dist": dist, "ppo.action_space": space})
    run = tmp_path / "run"
    train(RunSpec(config=cfg, map="compact", out=run, seed=0, total_steps=1024, progress=False))
    doc = json.loads((run / "final" / "system.json").read_text())
    assert doc["action_space"] == space
    p = load_policy(run)
    assert p.action_space.name == space
    assert type(p.model.policy).__name__ == ("ActorCriticPolicy" if dist == "gaussian" else "CoralPolicy")
    assert getattr(p.model.policy, "action_dist_name", "gaussian") == dist
    assert p.model.action_space.shape == (get_action_space(space).dim,)
    # the loaded policy acts on the simulator's three actions
    a = p(np.zeros((5, 99), dtype=np.float32))
    assert a.shape == (5, 3) and np.all(a >= [-1, 0, 0]) and np.all(a <= [1, 1, 1])
    out = tmp_path / "eval"
    assert main(["eval", "--model", str(run), "--maps", "compact", "--n", "2", "--d-min", "20", "--d-max", "40",
                 "--envs", "2", "--out", str(out), "--quiet"]) == 0
    results = (out / "compact" / "results.jsonl").read_text().splitlines()
    assert len(results) == 2


def test_training_that_diverges_stops_with_an_error_naming_it(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from stable_baselines3 import PPO

    from coral.training.callbacks import TrainingDiverged

    update = PPO.train

    def poisoned(self: PPO) -> None:
        update(self)
        with torch.no_grad():
            self.policy.action_net.weight[0, 0] = float("nan")

    monkeypatch.setattr(PPO, "train", poisoned)
    run = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=r"training diverged by step 512: the policy's action_net.weight "
                                               r"hold NaN or infinite values"):
        train(RunSpec(config=load_config(overrides={**TINY, "train.checkpoint_every_steps": 256}), map="compact",
                      out=run, seed=0, total_steps=2048, progress=False))
    # the checkpoint due at that rollout start was not written from the poisoned update
    assert not list(run.glob("checkpoints/step_*"))
    assert not (run / "final").exists()


def test_clip_reward_reaches_the_normalizer(tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(RunSpec(config=load_config(overrides={**TINY, "ppo.clip_reward": 3.5}), map="compact", out=run, seed=0,
                  total_steps=512, progress=False))
    p = load_policy(run)
    assert p.norm is not None and p.norm.clip_reward == 3.5
    assert load_config().ppo.clip_reward == 10.0, "the paper config keeps SB3's default"
    with pytest.raises(ConfigError, match="ppo.clip_reward = 0.0: must be > 0"):
        load_config(overrides={"ppo.clip_reward": 0.0})


def test_target_kl_stops_an_update_early_and_travels_with_the_model(tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    from coral.systems.models import MODEL_FILE

    def updates(run: Path) -> tuple[int, Any]:
        model = PPO.load(run / "final" / MODEL_FILE, device="cpu")
        return model._n_updates, model.target_kl

    # Two rollouts of two epochs: four epochs without a limit; with a limit
    # no update can stay under, each rollout's update stops after its first.
    free, tight = tmp_path / "free", tmp_path / "tight"
    train(RunSpec(config=load_config(overrides=TINY), map="compact", out=free, seed=0, total_steps=1024,
                  progress=False))
    train(RunSpec(config=load_config(overrides={**TINY, "ppo.target_kl": 1e-12}), map="compact", out=tight, seed=0,
                  total_steps=1024, progress=False))
    assert updates(free) == (4, None)
    assert updates(tight) == (2, 1e-12)
    assert load_config().ppo.target_kl == math.inf, "the paper config keeps SB3's default (no limit)"
    with pytest.raises(ConfigError, match="ppo.target_kl = 0.0: must be > 0"):
        load_config(overrides={"ppo.target_kl": 0.0})


# -- the exploration prior (ppo.exploration_prior) --------------------------------------------------


def test_prior_kl_is_the_closed_form_on_a_hand_built_batch() -> None:
    from stable_baselines3.common.distributions import DiagGaussianDistribution

    from coral.training.exploration import BRAKE, GAUSSIAN_STD, GO, TARGETS, prior_kl

    mean = torch.tensor([[0.1, 0.4, 0.2], [0.0, 0.9, -0.5]])
    log_std = torch.log(torch.tensor([0.5, 0.8, 0.6]))
    d = DiagGaussianDistribution(3).proba_distribution(mean, log_std)
    space = get_action_space("steer_throttle_brake")
    kl = prior_kl(d, torch.tensor([BRAKE, GO]), space)

    def kl_normal(mq: float, sq: float, mp: float, sp: float) -> float:
        return math.log(sp / sq) + (sq ** 2 + (mq - mp) ** 2) / (2 * sp ** 2) - 0.5

    t = TARGETS["steer_throttle_brake"]
    want = [sum(kl_normal(t[code][k], GAUSSIAN_STD, float(mean[i, k]), float(log_std[k].exp())) for k in (1, 2))
            for i, code in enumerate((BRAKE, GO))]
    np.testing.assert_allclose(kl.numpy(), want, rtol=1e-5)
    # steering is not part of it
    shifted = DiagGaussianDistribution(3).proba_distribution(mean + torch.tensor([5.0, 0.0, 0.0]), log_std)
    np.testing.assert_allclose(prior_kl(shifted, torch.tensor([BRAKE, GO]), space).numpy(), kl.numpy(), rtol=1e-6)


@pytest.mark.parametrize("dist,space", [("gaussian", "steer_throttle_brake"), ("beta", "steer_accel"),
                                        ("squashed_gaussian", "steer_accel")])
def test_the_auxiliary_phase_pulls_the_policy_toward_the_suggestion(dist: str, space: str) -> None:
    from stable_baselines3.common.policies import ActorCriticPolicy

    from coral.training.exploration import BRAKE, ExplorationPrior, prior_kl

    s = get_action_space(space)
    obs_space = gym.spaces.Box(-10.0, 10.0, (7,), dtype=np.float32)
    torch.manual_seed(0)
    np.random.seed(0)
    policy = (ActorCriticPolicy(obs_space, s.space(), lambda _: 1e-2, net_arch=[16]) if dist == "gaussian" else
              CoralPolicy(obs_space, s.space(), lambda _: 1e-2, net_arch=[16], action_dist=dist))
    prior = ExplorationPrior(1.0, 10, s, epochs=4, batch_size=16, max_grad_norm=0.5)
    prior.model = type("M", (), {"policy": policy, "logger": type("L", (), {"record": lambda *a: None})()})()
    obs = np.random.default_rng(1).normal(0, 1, (64, 7)).astype(np.float32)
    codes = torch.full((64,), BRAKE)
    with torch.no_grad():
        before = float(prior_kl(policy.get_distribution(torch.as_tensor(obs)), codes, s).mean())
    for _ in range(10):
        prior.update(obs, codes.numpy())
    with torch.no_grad():
        after = float(prior_kl(policy.get_distribution(torch.as_tensor(obs)), codes, s).mean())
        brake_dim = 2 if space == "steer_throttle_brake" else 1
        sign = 1.0 if space == "steer_throttle_brake" else -1.0
        det = policy.predict(obs, deterministic=True)[0][:, brake_dim]
    assert after < 0.5 * before, (before, after)
    assert float(np.mean(sign * det)) > 0.3, "the deterministic action now brakes"


def test_marks_cover_the_last_seconds_of_a_bad_episode_only() -> None:
    from coral.training.exploration import BRAKE, GO, ExplorationPrior

    class Buf:
        buffer_size, n_envs, pos = 40, 2, 0
        observations = np.arange(40 * 2 * 3, dtype=np.float32).reshape(40, 2, 3)

    prior = ExplorationPrior(1.0, 10, get_action_space("steer_throttle_brake"), 1, 8, 0.5)
    buf = Buf()
    prior.model = type("M", (), {"rollout_buffer": buf, "logger": type("L", (), {"record": lambda *a: None})()})()
    prior._on_rollout_start()
    ends = {(5, 0): "goal", (12, 0): "collision", (30, 1): "stuck", (35, 0): "timeout"}
    for t in range(40):
        buf.pos = t
        infos = [{}, {}]
        for (te, i), reason in ends.items():
            if te == t:
                infos[i] = {"episode_summary": {"reason": reason}}
        prior.locals = {"infos": infos}
        prior._on_step()
    assert prior.marks is not None
    # env 0: the collision at step 12 marks steps 6-12 (its episode began at 6, after the goal at 5)
    assert list(np.flatnonzero(prior.marks[:, 0] == BRAKE)) == list(range(6, 13))
    # env 1: stuck at 30 marks the last 10 steps, 21-30
    assert list(np.flatnonzero(prior.marks[:, 1] == GO)) == list(range(21, 31))
    assert prior.fired == {"collision": 1, "red_light": 0, "off_route": 0, "stuck": 1}
    prior._on_rollout_end()
    assert prior.pending is not None
    obs, codes = prior.pending
    assert len(obs) == 17 and sorted(set(codes.tolist())) == [BRAKE, GO]
    np.testing.assert_array_equal(obs[0], buf.observations[6, 0])


def test_train_with_the_prior_reports_what_fired(tmp_path: Path) -> None:
    run = tmp_path / "run"
    # Stage-4 routes and tolerances from the start, so that an untrained car gets stuck or strays
    keys = {**TINY, "train.episode_step_limit": 300, "curriculum.distance_schedule": False,
            "ppo.exploration_prior": 0.5, "ppo.exploration_prior_s": 1.0}
    train(RunSpec(config=load_config(overrides=keys), map="compact", out=run, seed=0, total_steps=4096,
                  progress=False))
    rep = json.loads((run / "exploration_prior.json").read_text())
    assert rep["window_steps"] == 20
    assert set(rep["episodes_fired"]) == {"collision", "red_light", "off_route", "stuck"}
    fired, marked = sum(rep["episodes_fired"].values()), sum(rep["steps_marked"].values())
    assert fired >= 1 and rep["updates"] >= 1, rep
    assert marked <= 20 * fired
    with pytest.raises(ConfigError, match="ppo.exploration_prior = -1.0"):
        load_config(overrides={"ppo.exploration_prior": -1.0})
