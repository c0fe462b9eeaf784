"""The policy's action distribution (``ppo.action_dist``) as
stable-baselines3 distributions, and :class:`CoralPolicy`, the
``ActorCriticPolicy`` that builds them, so that PPO itself stays SB3's.

- ``gaussian``: SB3's diagonal Gaussian; PPO clips its samples to the
  action box (the paper's setting). Models with it are plain
  ``ActorCriticPolicy`` ones.
- ``squashed_gaussian``: a Gaussian squashed by tanh into [-1, 1] and
  scaled to the box, with the log-det-Jacobian correction
  (:class:`BoundedSquashedGaussian`, SB3's
  :class:`~stable_baselines3.common.distributions.SquashedDiagGaussianDistribution`
  with its mean and samples kept where tanh can be inverted); the
  deterministic action is the squashed mean.
- ``beta``: a Beta distribution per action on [-1, 1] scaled to the box
  (Chou et al. 2017; Roach, Zhang et al. 2021), concentrations
  ``softplus(x) + 1`` so that it is unimodal. The deterministic action is
  its mean: the mode ``(alpha - 1) / (alpha + beta - 2)`` is 0/0 where both
  concentrations approach 1 (a flat distribution, where training starts),
  the mean is smooth everywhere.

The bounded ones act in [-1, 1] and the policy says so with
``squash_output``, which makes SB3 scale their actions to the box (in
rollouts and in ``predict``) instead of clipping them.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any

import torch
from stable_baselines3.common.distributions import Distribution, SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import get_action_dim
from torch import nn

from coral.config import ACTION_DISTS, SQUASH_BOUND

_LOG2 = math.log(2.0)


class BetaDistribution(Distribution):
    """Independent Beta distributions on [-1, 1], one per action."""

    #: Keeps log-probabilities finite at the ends of the interval, where a
    #: float32 sample can land although the density is 0 there.
    epsilon = 1e-6

    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.distribution: torch.distributions.Beta

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:
        """Two concentration logits per action."""
        return nn.Linear(latent_dim, 2 * self.action_dim)

    def proba_distribution(self, params: torch.Tensor) -> BetaDistribution:  # type: ignore[override]
        conc = nn.functional.softplus(params) + 1.0
        # validate_args=False: concentrations are > 1 by construction and
        # log_prob clamps its argument into the support.
        self.distribution = torch.distributions.Beta(conc[:, : self.action_dim], conc[:, self.action_dim:],
                                                     validate_args=False)
        return self

    @staticmethod
    def mean_from_params(params: torch.Tensor) -> torch.Tensor:
        """:meth:`mode` of the distribution with these logits."""
        conc = nn.functional.softplus(params) + 1.0
        k = conc.shape[1] // 2
        return 2.0 * conc[:, :k] / (conc[:, :k] + conc[:, k:]) - 1.0

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        u = ((actions + 1.0) / 2.0).clamp(self.epsilon, 1.0 - self.epsilon)
        out: torch.Tensor = (self.distribution.log_prob(u) - _LOG2).sum(dim=1)
        return out

    def entropy(self) -> torch.Tensor:
        out: torch.Tensor = (self.distribution.entropy() + _LOG2).sum(dim=1)
        return out

    def sample(self) -> torch.Tensor:
        return 2.0 * self.distribution.sample() - 1.0

    def mode(self) -> torch.Tensor:
        # The mean (see the module docstring for why not the mode).
        return 2.0 * self.distribution.mean - 1.0

    def actions_from_params(self, params: torch.Tensor, deterministic: bool = False) -> torch.Tensor:  # type: ignore[override]
        self.proba_distribution(params)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[override]
        actions = self.actions_from_params(params)
        return actions, self.log_prob(actions)


class BoundedSquashedGaussian(SquashedDiagGaussianDistribution):
    """SB3's tanh-squashed Gaussian with its mean and its samples inside
    ``[-bound, bound]`` before the tanh (``ppo.squash_bound``, default
    :data:`coral.config.SQUASH_BOUND`).

    Why: PPO stores the squashed action and recovers the Gaussian sample
    with atanh, which float32 can do only while tanh stays below 1 (up to
    about 9; SB3 clamps beyond, to 8.3). A mean past that makes every stored
    action 1.0, its log-probability that of 8.3 under the true mean, and the
    entropy estimate PPO uses without a closed form (minus the mean
    log-probability) grows without bound as the mean moves further out. On
    Town05 (configs/coral-squashed.toml) two of three seeds of the unbounded
    version did that: their actor's largest output over 4,096 random
    normalized observations went from 11 (seed 1, step 301k) and 10 (seed 2,
    350k) to 5e5 and 7e5 one checkpoint later, and training ended in NaN.
    Here the mean is ``B tanh(m / B)`` and samples are clamped to ``±B``:
    atanh recovers every stored sample (to ~1e-3 at the bound), so rollout
    and update compute the same log-probability of the same sample. At B = 6
    the squashed box reaches 1 - 1.2e-5 of its edges, where tanh's slope is
    2.5e-5: a mean that gets there stays (issue 18: at 2M steps seeds
    drift that way); at B = 3 the box reaches 1 - 5e-3 and the slope is
    1e-2."""

    def __init__(self, action_dim: int, bound: float = SQUASH_BOUND) -> None:
        super().__init__(action_dim)
        self.bound = bound

    @staticmethod
    def bounded_mean(mean_actions: torch.Tensor, bound: float) -> torch.Tensor:
        return bound * torch.tanh(mean_actions / bound)

    def proba_distribution(self, mean_actions: torch.Tensor,  # type: ignore[override]
                           log_std: torch.Tensor) -> BoundedSquashedGaussian:
        super().proba_distribution(self.bounded_mean(mean_actions, self.bound), log_std)
        return self

    def sample(self) -> torch.Tensor:
        b = self.bound
        self.gaussian_actions = self.distribution.rsample().clamp(-b, b)
        return torch.tanh(self.gaussian_actions)


class CoralPolicy(ActorCriticPolicy):
    """SB3's actor-critic with a bounded action distribution
    (``action_dist``: ``squashed_gaussian`` or ``beta``)."""

    def __init__(self, *args: Any, action_dist: str = "squashed_gaussian", squash_bound: float = SQUASH_BOUND,
                 **kwargs: Any) -> None:
        if action_dist not in ACTION_DISTS[1:]:
            raise ValueError(f"CoralPolicy: action_dist {action_dist!r}: one of {', '.join(ACTION_DISTS[1:])} "
                             "(the gaussian is SB3's own MlpPolicy)")
        # Read by _build, which ActorCriticPolicy.__init__ calls.
        self.action_dist_name = action_dist
        self.squash_bound = squash_bound
        super().__init__(*args, **kwargs)
        # SB3 refuses squash_output without gSDE; for these distributions it
        # means exactly what SB3 does with it: scale [-1, 1] to the box.
        self._squash_output = True

    def _build(self, lr_schedule: Any) -> None:
        dim = get_action_dim(self.action_space)
        if self.action_dist_name == "squashed_gaussian":
            # A DiagGaussianDistribution subclass: SB3 builds its head.
            self.action_dist = BoundedSquashedGaussian(dim, self.squash_bound)
            super()._build(lr_schedule)
            return
        # SB3's _build knows only its own distributions: let it build the
        # Gaussian's layout, then give the actor the Beta's head (initialized
        # as SB3 initializes an action head) and the optimizer its parameters.
        super()._build(lr_schedule)
        self.action_dist = BetaDistribution(dim)
        self.action_net = self.action_dist.proba_distribution_net(self.mlp_extractor.latent_dim_pi)
        del self.log_std
        if self.ortho_init:
            self.action_net.apply(partial(self.init_weights, gain=0.01))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor) -> Distribution:
        if isinstance(self.action_dist, BetaDistribution):
            return self.action_dist.proba_distribution(self.action_net(latent_pi))
        return super()._get_action_dist_from_latent(latent_pi)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "action_dist": self.action_dist_name,
                "squash_bound": self.squash_bound}


def action_dist_name(policy: ActorCriticPolicy) -> str:
    return getattr(policy, "action_dist_name", "gaussian")


def action_box(policy: ActorCriticPolicy) -> tuple[torch.Tensor, torch.Tensor]:
    """The policy's action box as float32 tensors (low, high)."""
    space: Any = policy.action_space
    return torch.as_tensor(space.low, dtype=torch.float32), torch.as_tensor(space.high, dtype=torch.float32)


def deterministic_box_actions(policy: ActorCriticPolicy, latent_pi: torch.Tensor, low: torch.Tensor,
                              high: torch.Tensor) -> torch.Tensor:
    """What ``policy.predict(deterministic=True)`` returns, as torch
    operations on the actor's latent (for ``coral export``; ``low`` and
    ``high`` from :func:`action_box`): the Gaussian's mean clipped to the
    box, or a bounded distribution's deterministic action scaled from
    [-1, 1] to the box."""
    out = policy.action_net(latent_pi)
    name = action_dist_name(policy)
    if name == "gaussian":
        return torch.maximum(torch.minimum(out, high), low)
    # The distributions' mode() without building them (no argument checks
    # in an exported graph).
    if name == "squashed_gaussian":
        a = torch.tanh(BoundedSquashedGaussian.bounded_mean(out, getattr(policy, "squash_bound", SQUASH_BOUND)))
    else:
        a = BetaDistribution.mean_from_params(out)
    return low + 0.5 * (a + 1.0) * (high - low)
