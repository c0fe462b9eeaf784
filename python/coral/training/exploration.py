"""An exploration prior for the behaviours PPO rarely samples
(``ppo.exploration_prior``, issue 18; Roach, Zhang et al. 2021).

When a training episode ends by a collision, a red light (where the stage's
tolerance ends it), leaving the route or getting stuck, the last
``ppo.exploration_prior_s`` seconds of that episode's steps in the rollout
get a suggested pedal distribution: *brake* before a collision, a red light
or leaving the route (slowing down is what would have helped, whatever the
steering did), *go* before getting stuck. Steering is left alone.

Roach adds ``weight * KL(suggested || policy)`` to PPO's loss. Here it is
an auxiliary phase after each PPO update (as Phasic Policy Gradient runs
its auxiliary phase): ``ppo.n_epochs`` passes over the marked observations
in minibatches of ``ppo.batch_size``, minimising ``weight * KL`` with the
policy's own optimizer and gradient clip. That leaves stable-baselines3's
PPO untouched. The phase runs at the start of the next rollout, before a
checkpoint is written there, so an exact resume stays exact; the last
rollout's marks are never used.

How often each suggestion fired is logged (``explore/*`` in TensorBoard)
and written to ``RUN/exploration_prior.json`` at the end of training.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import (DiagGaussianDistribution, Distribution,
                                                    SquashedDiagGaussianDistribution)

from coral.common import atomic
from coral.envs.actions import ActionSpace
from coral.systems.distributions import BetaDistribution

BRAKE, GO = 1, 2
SUGGESTIONS = {BRAKE: "brake", GO: "go"}
#: The episode ends that get a suggestion, and which.
SUGGESTION_FOR = {"collision": BRAKE, "red_light": BRAKE, "off_route": BRAKE, "stuck": GO}
#: choice: the suggested pedal actions, in each action space's own units.
#: A clipped Gaussian's suggested mean lies beyond the box edge it points at,
#: so that most of its mass lands on that edge.
TARGETS: dict[str, dict[int, dict[int, float]]] = {
    "steer_throttle_brake": {BRAKE: {1: -0.3, 2: 1.0}, GO: {1: 1.0, 2: -0.3}},
    "steer_accel": {BRAKE: {1: -1.0}, GO: {1: 0.7}},
}
#: choice: the suggestion's spread: a Gaussian's standard deviation (box
#: units, or pre-tanh units for the squashed one) and a Beta's total concentration.
GAUSSIAN_STD = 0.3
SQUASHED_STD = 0.5
BETA_CONCENTRATION = 8.0
#: Bounded targets are kept this far inside the box (tanh and Beta are 0 at its ends).
EDGE = 0.05
REPORT_FILE = "exploration_prior.json"


def prior_kl(dist: Distribution, codes: torch.Tensor, space: ActionSpace) -> torch.Tensor:
    """``KL(suggested || policy)`` over the suggested pedal dimensions, per
    sample; ``codes`` holds :data:`BRAKE` or :data:`GO` per sample."""
    targets = TARGETS[space.name]
    dims = sorted(next(iter(targets.values())))
    low = torch.tensor([space.low[d] for d in dims], dtype=torch.float32)
    high = torch.tensor([space.high[d] for d in dims], dtype=torch.float32)
    box = torch.stack([torch.tensor([targets[int(c)][d] for d in dims], dtype=torch.float32) for c in codes.tolist()])
    # the target in [0, 1] of the box, for the bounded distributions
    unit = ((box - low) / (high - low)).clamp(EDGE, 1.0 - EDGE)
    p: Any
    q: Any
    if isinstance(dist, BetaDistribution):
        p = torch.distributions.Beta(dist.distribution.concentration1[:, dims],
                                     dist.distribution.concentration0[:, dims], validate_args=False)
        q = torch.distributions.Beta(BETA_CONCENTRATION * unit, BETA_CONCENTRATION * (1.0 - unit), validate_args=False)
    elif isinstance(dist, SquashedDiagGaussianDistribution):
        n = dist.distribution
        p = torch.distributions.Normal(n.loc[:, dims], n.scale[:, dims])
        q = torch.distributions.Normal(torch.atanh(2.0 * unit - 1.0), torch.full_like(unit, SQUASHED_STD))
    elif isinstance(dist, DiagGaussianDistribution):
        n = dist.distribution
        p = torch.distributions.Normal(n.loc[:, dims], n.scale[:, dims])
        q = torch.distributions.Normal(box, torch.full_like(box, GAUSSIAN_STD))
    else:
        raise TypeError(f"exploration prior: no suggestion for {type(dist).__name__}")
    kl: torch.Tensor = torch.distributions.kl_divergence(q, p).sum(dim=1)
    return kl


class ExplorationPrior(BaseCallback):
    """Marks the rollout's steps before bad episode ends and, after the PPO
    update on that rollout, pulls the policy toward the suggestions."""

    def __init__(self, weight: float, window_steps: int, space: ActionSpace, epochs: int, batch_size: int,
                 max_grad_norm: float, out: Path | None = None) -> None:
        super().__init__()
        self.weight = weight
        self.window = window_steps
        self.space = space
        self.epochs = epochs
        self.batch_size = batch_size
        self.max_grad_norm = max_grad_norm
        self.out = out
        self.marks: np.ndarray | None = None
        self.episode_start: np.ndarray | None = None
        self.pending: tuple[np.ndarray, np.ndarray] | None = None
        self.fired = {r: 0 for r in SUGGESTION_FOR}
        self.marked = {name: 0 for name in SUGGESTIONS.values()}
        self.updates = 0

    @property
    def buffer(self) -> Any:
        """PPO's rollout buffer (an on-policy algorithm's)."""
        return getattr(self.model, "rollout_buffer")

    def _buffer_shape(self) -> tuple[int, int]:
        return self.buffer.buffer_size, self.buffer.n_envs

    def _on_rollout_start(self) -> None:
        if self.pending is not None:
            self.update(*self.pending)
            self.pending = None
        t, n = self._buffer_shape()
        self.marks = np.zeros((t, n), dtype=np.int8)
        self.episode_start = np.zeros(n, dtype=np.int64)

    def _on_step(self) -> bool:
        assert self.marks is not None and self.episode_start is not None
        pos = self.buffer.pos  # where this step's sample is about to be stored
        for i, info in enumerate(self.locals.get("infos", [])):
            s = info.get("episode_summary")
            if s is None:
                continue
            code = SUGGESTION_FOR.get(str(s.get("reason")))
            if code is not None:
                lo = max(int(self.episode_start[i]), pos - self.window + 1)
                self.marks[lo:pos + 1, i] = code
                self.fired[str(s["reason"])] += 1
            self.episode_start[i] = pos + 1
        return True

    def _on_rollout_end(self) -> None:
        assert self.marks is not None
        t, e = np.nonzero(self.marks)
        if len(t):
            obs = np.asarray(self.buffer.observations)[t, e].copy()
            self.pending = (obs, self.marks[t, e].astype(np.int64))
            for code, name in SUGGESTIONS.items():
                self.marked[name] += int(np.sum(self.marks[t, e] == code))
        for reason, n in self.fired.items():
            self.logger.record(f"explore/fired_{reason}", n)
        for name, n in self.marked.items():
            self.logger.record(f"explore/steps_{name}", n)

    def update(self, obs: np.ndarray, codes: np.ndarray) -> float:
        """The auxiliary phase on marked observations; returns the last loss."""
        policy: Any = self.model.policy
        policy.set_training_mode(True)
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        codes_t = torch.as_tensor(codes)
        last = 0.0
        for _ in range(self.epochs):
            order = np.random.permutation(len(obs))
            for k in range(0, len(order), self.batch_size):
                idx = torch.as_tensor(order[k:k + self.batch_size])
                kl = prior_kl(policy.get_distribution(obs_t[idx]), codes_t[idx], self.space)
                loss = self.weight * kl.mean()
                policy.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), self.max_grad_norm)
                policy.optimizer.step()
                last = float(loss.detach())
        self.updates += 1
        self.logger.record("explore/loss", last)
        return last

    def _on_training_end(self) -> None:
        if self.out is not None:
            atomic.write_text(self.out / REPORT_FILE, json.dumps(
                {"weight": self.weight, "window_steps": self.window, "episodes_fired": self.fired,
                 "steps_marked": self.marked, "updates": self.updates}, indent=2) + "\n")
