"""End to end: `coral train` with a tiny budget passes through all five
stages, writes stage evaluations and checkpoints, and resumes."""

from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path

import pytest

from coral.cli import main
from coral.config import load_config
from coral.training.train import RunSpec, train

TINY = {
    "train.stage_eval_episodes": 2,
    "train.stage_eval_min_steps": 0,
    "train.episode_step_limit": 150,
    "train.checkpoint_every_steps": 2048,
}


def rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.read_text().splitlines()))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "tiny"
    cfg = load_config(overrides=TINY)
    train(RunSpec(config=cfg, map="compact", out=out, seed=0, total_steps=6144, progress=False))
    return out


def test_run_passes_all_stages_and_records_them(run_dir: Path) -> None:
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["system"] == "coral" and meta["total_steps"] == 6144 and meta["map"] == "compact-0"
    assert meta["stage_starts"] == [0, 737, 1843, 3072, 4301]
    # The configuration as read, overrides included.
    assert json.loads((run_dir / "config.json").read_text())["train"]["episode_step_limit"] == TINY[
        "train.episode_step_limit"]
    stages = [int(r["stage"]) for r in rows(run_dir / "progress.csv")]
    assert stages == sorted(stages) and stages[-1] == 4, stages
    for k in range(5):
        for when in ("mid", "end"):
            lines = (run_dir / "stage_evals" / f"stage{k}_{when}.jsonl").read_text().splitlines()
            assert len(lines) == 2
            r = json.loads(lines[0])
            assert r["stage"] == k and r["when"] == when and "success" in r and r["global_step"] > 0
    final = json.loads((run_dir / "final" / "state.json").read_text())
    assert final["global_step"] >= 6144
    assert (run_dir / "final" / "model.zip").is_file() and (run_dir / "final" / "vecnormalize.pkl").is_file()
    assert any((run_dir / "checkpoints").glob("step_*/model.zip"))
    assert any((run_dir / "tb").rglob("events.out.tfevents.*"))


def test_progress_rows_carry_the_last_updates_size(run_dir: Path) -> None:
    import math

    from coral.training.callbacks import UPDATE_COLUMNS

    got = rows(run_dir / "progress.csv")
    # No update before the first rollout; after it every row has one.
    assert all(got[0][c] == "" for c in UPDATE_COLUMNS)
    for r in got[1:]:
        kl, clip = float(r["approx_kl"]), float(r["clip_fraction"])
        assert math.isfinite(kl) and kl >= -1e-6 and 0.0 <= clip <= 1.0 and math.isfinite(float(r["entropy_loss"]))


def test_a_progress_file_begun_with_other_columns_keeps_them(tmp_path: Path) -> None:
    from coral.training.callbacks import append_progress

    p = tmp_path / "progress.csv"
    p.write_text("global_step,stage\n2048,0\n")
    append_progress(p, {"global_step": 4096, "stage": 1, "approx_kl": 0.01}, ["global_step", "stage", "approx_kl"])
    assert p.read_text() == "global_step,stage\n2048,0\n4096,1\n"


def test_training_warns_of_an_update_that_moves_the_policy_far(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    # A learning rate a thousand times the paper's: the first update moves
    # the policy by far more than PPO's clip allows.
    cfg = load_config(overrides={**TINY, "train.stage_eval_episodes": 0, "train.checkpoint_every_steps": 0,
                                 "ppo.learning_rate": 0.3})
    train(RunSpec(config=cfg, map="compact", out=tmp_path / "far", seed=0, total_steps=6144, progress=True))
    err = capsys.readouterr().err
    kls = [float(r["approx_kl"]) for r in rows(tmp_path / "far" / "progress.csv")[1:]]
    assert max(kls) > 1.0, kls
    assert "the last PPO update moved the policy far" in err
    # Once per stage at most.
    assert err.count("moved the policy far") <= 5


def test_resume_continues_from_the_newest_checkpoint(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    shutil.copytree(run_dir, out)
    shutil.rmtree(out / "final")
    for d in (out / "checkpoints").glob("step_*"):
        if json.loads((d / "state.json").read_text())["global_step"] > 2048:
            shutil.rmtree(d)
    cfg = load_config(overrides=TINY)
    train(RunSpec(config=cfg, map="compact", out=out, seed=0, total_steps=6144, resume=True, progress=False))
    steps = [int(r["global_step"]) for r in rows(out / "progress.csv")]
    assert steps == sorted(steps) and len(steps) == len(set(steps)), "no update recorded twice"
    assert json.loads((out / "final" / "state.json").read_text())["global_step"] >= 6144
    # The resumed normalizer kept its statistics.
    import pickle

    with open(out / "final" / "vecnormalize.pkl", "rb") as f:
        norm = pickle.load(f)
    assert norm.obs_rms.count > 6144


def test_cli_refuses_to_overwrite_and_resumes_a_finished_run(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--map", "compact", "--out", str(run_dir), "--steps", "6144"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["train", "--map", "compact", "--out", str(run_dir), "--steps", "6144", "--resume", "--quiet"]) == 0
    assert "complete" in capsys.readouterr().err


def test_a_run_recorded_before_a_config_key_existed_resumes(run_dir: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    # config.json written by an older coral lacks the keys added since; they
    # read as their defaults (the behaviour before they existed), so resuming
    # with today's code is not a changed setting.
    out = tmp_path / "old"
    shutil.copytree(run_dir, out)
    doc = json.loads((out / "config.json").read_text())
    del doc["reward"]["route"]["waypoint_lookahead_m"], doc["train"]["stop_line_observation"]
    (out / "config.json").write_text(json.dumps(doc))
    assert main(["train", "--out", str(out), "--resume", "--quiet"]) == 0
    assert "complete" in capsys.readouterr().err
    # Setting such a key to anything but its default is a changed setting.
    assert main(["train", "--out", str(out), "--resume", "--quiet", "--set",
                 "reward.route.waypoint_lookahead_m=5"]) == 2
    assert "reward.route.waypoint_lookahead_m" in capsys.readouterr().err


def test_cli_bad_override_names_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--out", str(tmp_path / "x"), "--set", "ppo.learnin_rate=1"]) == 2
    assert "ppo.learnin_rate" in capsys.readouterr().err


def test_default_run_dir_names_a_tuned_config() -> None:
    from coral.cli import default_run_dir
    from coral.config import DEFAULT_CONFIG

    configs = DEFAULT_CONFIG.parent
    assert default_run_dir("coral", None, "grid", 0) == Path("runs/coral-grid-seed0")
    assert default_run_dir("coral", str(DEFAULT_CONFIG), "../maps/Town05.xodr", 2) == Path("runs/coral-Town05-seed2")
    assert default_run_dir("coral", str(configs / "coral-governor.toml"), "grid", 1) == Path(
        "runs/coral-governor-grid-seed1")
    assert default_run_dir("e2e_ppo", str(configs / "coral-governor.toml"), "grid", 0) == Path(
        "runs/e2e_ppo-coral-governor-grid-seed0")


@pytest.mark.parametrize("extra, field", [
    (["--seed", "7"], "seed"),
    (["--map", "grid"], "map"),
    (["--steps", "10240"], "total_steps"),
    (["--envs", "8"], "n_envs"),
    (["--set", "ppo.learning_rate=0.5"], "ppo.learning_rate"),
    (["--system", "e2e_ppo", "--vae", "x.pt"], "system"),
])
def test_resume_refuses_settings_that_differ_from_the_run(run_dir: Path, tmp_path: Path, extra: list[str], field: str,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r"
    shutil.copytree(run_dir, out)
    before = (out / "run.json").read_text()
    assert main(["train", "--out", str(out), "--resume", "--quiet", *extra]) == 2
    err = capsys.readouterr().err
    assert field in err and "the run" in err, err
    assert (out / "run.json").read_text() == before


def test_run_json_records_provenance(run_dir: Path) -> None:
    p = json.loads((run_dir / "run.json").read_text())["provenance"]
    assert set(p) >= {"commit", "dirty", "coral_version", "torch", "torch_threads", "sim_threads", "cpu_isa",
                      "world", "world_sha256"}
    assert p["world"] == "compact-0" and len(p["world_sha256"]) == 64 and p["torch_threads"] >= 1


def final_params(run: Path) -> dict[str, object]:
    from stable_baselines3 import PPO

    return PPO.load(run / "final" / "model.zip", device="cpu").policy.state_dict()


def assert_same_params(a: Path, b: Path) -> None:
    import torch

    pa, pb = final_params(a), final_params(b)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), f"{k} differs"  # type: ignore[arg-type]


EXACT = {**TINY, "train.checkpoint_every_steps": 2048}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exact") / "straight"
    train(RunSpec(config=load_config(overrides=EXACT), map="compact", out=out, seed=3, total_steps=6144,
                  progress=False))
    return out


def test_resume_from_a_checkpoint_ends_exactly_where_the_run_ends(uninterrupted: Path, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    shutil.copytree(uninterrupted, out)
    shutil.rmtree(out / "final")
    kept = sorted((out / "checkpoints").glob("step_*"), key=lambda d: int(d.name.split("_")[1]))
    assert kept and (kept[0] / "resume.json").is_file(), "checkpoints carry the envs' state"
    for d in kept[1:]:
        shutil.rmtree(d)
    train(RunSpec(config=load_config(overrides=EXACT), map="compact", out=out, seed=3, total_steps=6144,
                  resume=True, progress=False))
    assert_same_params(uninterrupted, out)


def test_a_run_killed_at_a_random_moment_resumes_exactly(uninterrupted: Path, tmp_path: Path) -> None:
    import os
    import random
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    sets = [a for k, v in EXACT.items() for a in ("--set", f"{k}={v}")]
    cmd = [sys.executable, "-m", "coral.cli", "train", "--map", "compact", "--seed", "3", "--steps", "6144",
           "--out", str(out), "--quiet", *sets]
    env = {**os.environ, "OMP_NUM_THREADS": str(__import__("torch").get_num_threads())}
    p = subprocess.Popen(cmd, env=env)
    try:
        deadline = time.monotonic() + 600
        while not any((out / "checkpoints").glob("step_*/resume.json")) and p.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(random.Random().uniform(0.0, 1.5))  # anywhere in the next rollouts
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    if (out / "final" / "model.zip").is_file():
        pytest.skip("the run finished before it could be killed")
    assert main(["train", "--out", str(out), "--resume", "--quiet"]) == 0
    assert_same_params(uninterrupted, out)


def test_training_ends_tool_replays_a_checkpoint_in_its_training_env(run_dir: Path) -> None:
    """tools/training_ends.py plays the checkpoint's stage with sampled
    actions: every episode it counts ended for a simulator reason, and each
    end's summed terminal term is the config's reward for that end."""
    import importlib.util

    from coral.sim.quantities import REASONS

    spec = importlib.util.spec_from_file_location("training_ends", Path(__file__).parents[1] / "tools" /
                                                  "training_ends.py")
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = tool  # its dataclass looks its module up there
    spec.loader.exec_module(tool)
    ckpt = sorted((run_dir / "checkpoints").glob("step_*"), key=lambda d: int(d.name.split("_")[1]))[-1]
    ends = tool.play(run_dir, ckpt.name, steps=400)
    starts = json.loads((run_dir / "run.json").read_text())["stage_starts"]
    assert ends.step == int(ckpt.name.split("_")[1])
    assert ends.stage == max(k for k, s in enumerate(starts) if s <= ends.step)
    assert sum(ends.count.values()) >= ends.n_envs, "150-step episodes: each env ends at least two in 400 steps"
    assert set(ends.count) <= set(REASONS.values())
    t = load_config(overrides=TINY).reward.terminal
    fixed = {"collision": t.crash, "timeout": t.timeout, "stuck": t.stuck, "off_route": t.tolerance,
             "off_road": t.tolerance, "sidewalk": t.tolerance, "opposite_lane": t.tolerance}
    for reason, n in ends.count.items():
        assert len(ends.completion[reason]) == n and len(ends.terms[reason]["terminal"]) == n
        if reason in fixed:
            assert ends.terms[reason]["terminal"] == [fixed[reason]] * n, reason
        elif reason == "goal":
            assert min(ends.terms[reason]["terminal"]) > 0
    with pytest.raises(SystemExit, match="not found"):
        tool.play(run_dir, "step_1", steps=1)


def test_blind_replay_tool_reproduces_the_eval_and_blinds_only_the_lidar(run_dir: Path, tmp_path: Path) -> None:
    """tools/blind_replay.py replays an eval's episodes: as played it gives
    the recorded ends; blind, the policy sees every LiDAR bin at 1.0 and
    the rest of the observation as played (the first step's, from the same
    start)."""
    import argparse
    import importlib.util

    import numpy as np

    from coral.sim.layout import ObservationLayout

    tools = Path(__file__).parents[1] / "tools"
    sys.path.insert(0, str(tools))  # the tool imports eval_replay beside it
    try:
        spec = importlib.util.spec_from_file_location("blind_replay", tools / "blind_replay.py")
        assert spec is not None and spec.loader is not None
        tool = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(tool)
        import eval_replay
    finally:
        sys.path.remove(str(tools))
    ev = tmp_path / "ev"
    assert main(["eval", "--model", str(run_dir), "--maps", "compact", "--n", "3", "--d-min", "20", "--d-max", "40",
                 "--out", str(ev), "--quiet"]) == 0
    replay = eval_replay.EvalReplay.from_args(argparse.Namespace(eval=str(ev), model=str(run_dir), map_label=None,
                                                                 map_spec=None))
    seen: dict[bool, list[np.ndarray]] = {False: [], True: []}
    build = replay.env

    class Spy:
        """The loaded policy, recording the observations it is given."""

        def __init__(self, policy: object, blind: bool) -> None:
            self._policy, self._blind = policy, blind

        def __getattr__(self, name: str) -> object:
            return getattr(self._policy, name)

        def __call__(self, obs: np.ndarray) -> np.ndarray:
            seen[self._blind].append(obs.copy())
            return self._policy(obs)  # type: ignore[operator, no-any-return]

    for blind in (False, True):
        def env(rows: list[dict[str, object]], blind: bool = blind) -> tuple[object, object, dict[str, object]]:
            policy, batch, cfg = build(rows)
            return Spy(policy, blind), batch, cfg
        replay.env = env  # type: ignore[method-assign, assignment]
        ends = tool.play(replay, replay.rows, blind=blind)
        if not blind:
            assert ends == [r["reason"] for r in replay.rows]
    lidar = ObservationLayout.for_bins(64).stream("lidar")
    assert all((o[:, lidar] == 1.0).all() for o in seen[True])
    assert not all((o[:, lidar] == 1.0).all() for o in seen[False]), "the compact town's scene is within range"
    rest = np.ones(seen[True][0].shape[1], dtype=bool)
    rest[lidar] = False
    np.testing.assert_array_equal(seen[True][0][:, rest], seen[False][0][:, rest])
