"""During-training stage evaluations, as the per-stage table reads them.

Training calls :func:`record_stage_eval` twice per curriculum stage k — at
the stage's midpoint (``when="mid"``) and when it completes (``"end"``) —
with its current deterministic policy. Each call plays ``n`` (10) episodes
sampled at stage k's route lengths, under the evaluation-mode termination
and stage k's off-route criterion, and writes
``RUN/stage_evals/stage{k}_{when}.jsonl``: one result per line
(:func:`coral.evaluation.protocol.evaluate`'s keys) plus ``stage``, ``when`` and
``global_step``. ``coral report RUN`` pools mid and end into one cell (20
episodes).

The episodes of (k, when) come from the seed ``episode_seed(seed, k,
when)``, a stream of their own, so the systems compared in one table meet
the same routes when they are trained with the same seed, and no stage
evaluation episode is a training episode.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from coral._sim import ConfigError, World, derive_seed
from coral.common.atomic import write_jsonl
from coral.evaluation.protocol import Policy, evaluate, sample_episode_list

STAGE_EVALS = "stage_evals"
WHEN = ("mid", "end")


def stage_eval_path(run_dir: str | Path, stage: int, when: str) -> Path:
    """``RUN/stage_evals/stage{k}_{when}.jsonl``."""
    if when not in WHEN:
        raise ConfigError(f"when {when!r}: expected 'mid' or 'end'")
    return Path(run_dir) / STAGE_EVALS / f"stage{stage}_{when}.jsonl"


def episode_seed(seed: int, stage: int, when: str) -> int:
    """Sampling seed of the (stage, when) episode list of a run seed: its
    own derived stream, unrelated to the run's training episodes, to other
    run seeds' lists and to the seeds `coral eval --seed` samples from."""
    return derive_seed(seed, "stage_eval", 10 * stage + WHEN.index(when))


def record_stage_eval(run_dir: str | Path, policy: Policy, world: World, stage: int, when: str,
                      stage_params: Mapping[str, Any], global_step: int, *, n: int = 10, seed: int = 0,
                      config: Mapping[str, Any] | None = None, n_envs: int = 10) -> list[dict[str, Any]]:
    """Evaluates ``policy`` on ``n`` stage-``stage`` episodes and writes them
    (atomically) to :func:`stage_eval_path`; returns the rows written.

    :param stage_params: the stage's StageParams dict (d_min_m, d_max_m:
        route lengths, m; off_route: the P_off criterion).
    :param global_step: environment steps of training so far.
    :param config: extra environment config (e.g. the run's LiDAR bins).
    """
    eps = sample_episode_list(world, n, float(stage_params["d_min_m"]), float(stage_params["d_max_m"]),
                              episode_seed(seed, stage, when))
    results = evaluate(policy, world, eps, stage=stage_params, n_envs=n_envs, config=config, seed=seed)
    rows = [{**r, "stage": stage, "when": when, "global_step": int(global_step)} for r in results]
    write_jsonl(stage_eval_path(run_dir, stage, when), rows)
    return rows
