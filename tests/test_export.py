"""`coral export` and `coral eval --onnx`: for each system a tiny trained
model, exported, gives the torch policy's actions on 1,000 recorded
observations and the same evaluation results; playing it loads no pickle
and imports neither torch nor stable-baselines3; a damaged file is refused
by name."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from coral import BatchEnv, World  # noqa: E402
from coral.cli import main  # noqa: E402
from coral.config import load_config  # noqa: E402
from coral.evaluation.protocol import eval_config
from coral.export import CAMERA_INPUT, METADATA_KEYS, OBS_INPUT, require  # noqa: E402
from coral.export.runtime import OnnxPolicy, OnnxPolicyError, load_onnx_policy  # noqa: E402
from coral.systems.models import load_policy
from coral.systems import get_system  # noqa: E402
from coral.training.train import RunSpec, train

SYSTEMS = ("coral", "e2e_ppo", "curla_ppo")
#: Models exported besides one per system: CORAL with each bounded action
#: distribution (ppo.action_dist), one on the steer/accel space, one
#: observing the stop line (100 values).
VARIANTS = {"coral-beta-accel": {"ppo.action_dist": "beta", "ppo.action_space": "steer_accel"},
            "coral-squashed": {"ppo.action_dist": "squashed_gaussian"},
            "coral-stopline": {"train.stop_line_observation": True}}
#: One PPO update of 4 x 64 steps: enough for VecNormalize statistics and
#: weights that differ from their initialization.
TINY = {"train.stage_eval_episodes": 0, "train.episode_step_limit": 60, "train.checkpoint_every_steps": 0,
        "ppo.n_steps": 256, "ppo.batch_size": 128, "ppo.n_epochs": 1, "train.n_envs": 4}
N_OBS = 1000
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world() -> World:
    return World.town("compact", 0)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path]]:
    """system -> (run directory, exported file), through `coral export`."""
    torch = pytest.importorskip("torch")
    from coral import vae as vae_mod

    base = tmp_path_factory.mktemp("export")
    cfg = load_config(overrides=TINY)
    out: dict[str, tuple[Path, Path]] = {}
    for system in SYSTEMS:
        vae = None
        if system != "coral":
            torch.manual_seed(0)
            vae = vae_mod.save_vae(vae_mod.ConvVae(vae_mod.camera_classes(), get_system(system).latent_dim).eval(),
                                   base / f"vae-{system}.pt")
        run = base / system
        train(RunSpec(config=cfg, map="compact", out=run, seed=0, total_steps=256, progress=False, system=system,
                      vae=vae))
        onnx = base / f"{system}.onnx"
        assert main(["export", "--model", str(run), "--onnx", str(onnx)]) == 0
        out[system] = (run, onnx)
    for name, keys in VARIANTS.items():
        run = base / name
        train(RunSpec(config=load_config(overrides={**TINY, **keys}), map="compact", out=run, seed=0, total_steps=256,
                      progress=False))
        onnx = base / f"{name}.onnx"
        assert main(["export", "--model", str(run), "--onnx", str(onnx)]) == 0
        out[name] = (run, onnx)
    return out


def record(world: World, torch_policy: Any, onnx_policy: OnnxPolicy) -> tuple[np.ndarray, np.ndarray]:
    """N_OBS observations of both policies' observers on the same env
    states, driven by the autopilot with steering noise."""
    cfg = eval_config(None, onnx_policy.env_config)
    assert cfg == eval_config(None, torch_policy.env_config)
    n = 8
    sim = BatchEnv(world, n, json.dumps(cfg), seed=1, threads=1)
    rng = np.random.default_rng(0)
    t_rows, o_rows = [], []
    for _ in range(N_OBS // n):
        t_rows.append(torch_policy.observer(sim) if torch_policy.observer is not None else sim.obs().copy())
        o_rows.append(onnx_policy.observer(sim) if onnx_policy.observer is not None else sim.obs().copy())
        act = np.array(sim.autopilot_actions(), dtype=np.float32)
        act[:, 0] = np.clip(act[:, 0] + rng.normal(0.0, 0.3, n), -1.0, 1.0)
        sim.step(np.ascontiguousarray(act))
    return np.concatenate(t_rows), np.concatenate(o_rows)


@pytest.mark.parametrize("model", SYSTEMS + tuple(VARIANTS))
def test_onnx_actions_equal_the_torch_policy(world: World, exported: dict[str, tuple[Path, Path]],
                                             model: str) -> None:
    run, onnx = exported[model]
    system = "coral" if model in VARIANTS else model
    tp, op = load_policy(run), load_onnx_policy(onnx)
    assert op.system == system and op.env_config == {**tp.env_config, "lidar": {"n_bins": op.lidar_bins}}
    t_obs, o_obs = record(world, tp, op)
    assert len(t_obs) == N_OBS
    if system != "coral":
        # The observers share the aux/route code: identical non-image parts.
        assert op.observer is not None and op.camera is not None
        frame_px = op.camera["height_px"] * op.camera["width_px"]
        np.testing.assert_array_equal(o_obs[:, frame_px:], t_obs[:, get_system(system).latent_dim:])
        assert o_obs.shape[1] - frame_px == op.obs_dim
    t_act, o_act = tp(t_obs), op(o_obs)
    err = float(np.abs(o_act - t_act).max())
    print(f"{model}: max |onnx - torch| = {err:.3g} over {N_OBS} observations")
    assert err <= 1e-5
    assert np.all(o_act >= [-1, 0, 0]) and np.all(o_act <= [1, 1, 1])
    # The recorded states are varied: the actions are not all one value.
    assert np.ptp(t_act, axis=0).max() > 1e-3


def _eval_rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (path / "compact" / "results.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("system", ["coral", "curla_ppo"])
def test_eval_onnx_gives_the_model_s_results(exported: dict[str, tuple[Path, Path]], tmp_path: Path,
                                             system: str) -> None:
    run, onnx = exported[system]
    common = ["--maps", "compact", "--n", "3", "--d-min", "20", "--d-max", "40", "--envs", "3", "--quiet"]
    assert main(["eval", "--model", str(run), "--out", str(tmp_path / "torch"), *common]) == 0
    assert main(["eval", "--onnx", str(onnx), "--out", str(tmp_path / "onnx"), *common]) == 0
    torch_rows, onnx_rows = _eval_rows(tmp_path / "torch"), _eval_rows(tmp_path / "onnx")
    assert len(onnx_rows) == 3 and onnx_rows == torch_rows
    settings = json.loads((tmp_path / "onnx" / "eval.json").read_text())
    assert settings["policy"].startswith("onnx ") and settings["model_sha256"] is not None
    assert settings["model_env_config"] == json.loads((tmp_path / "torch" / "eval.json").read_text())[
        "model_env_config"] | {"lidar": {"n_bins": load_onnx_policy(onnx).lidar_bins}}


def test_eval_onnx_loads_no_pickle_and_no_torch(exported: dict[str, tuple[Path, Path]], tmp_path: Path) -> None:
    # A fresh interpreter in which importing torch or stable-baselines3, or
    # unpickling anything, raises.
    guard = textwrap.dedent(f"""
        import importlib.abc, pickle, sys

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "stable_baselines3"):
                    raise ImportError(f"blocked import of {{name}}")
                return None

        def no_pickle(*a, **k):
            raise RuntimeError("pickle used")

        sys.meta_path.insert(0, Block())
        pickle.load = pickle.loads = pickle.Unpickler = no_pickle
        import numpy as np
        from coral.cli import main
        from coral.export.runtime import load_onnx_policy
        rc = main(["eval", "--onnx", {str(exported["coral"][1])!r}, "--maps", "compact", "--n", "2",
                   "--d-min", "20", "--d-max", "40", "--envs", "2", "--quiet", "--out", {str(tmp_path / "ev")!r}])
        p = load_onnx_policy({str(exported["curla_ppo"][1])!r})
        h, w = p.camera["height_px"], p.camera["width_px"]
        a = p.act(np.zeros((2, p.obs_dim), np.float32), np.zeros((2, h, w), np.uint8))
        assert a.shape == (2, 3), a.shape
        assert not any(m.split(".")[0] in ("torch", "stable_baselines3") for m in sys.modules)
        print("ok", rc)
    """)
    env = {"PYTHONPATH": str(ROOT / "python"), "PATH": "/usr/bin:/bin"}
    res = subprocess.run([sys.executable, "-c", guard], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().endswith("ok 0")
    assert len((tmp_path / "ev" / "compact" / "results.jsonl").read_text().splitlines()) == 2


def _rewrite(src: Path, dst: Path, edit: Any) -> Path:
    import onnx

    m = onnx.load(str(src))
    props = {p.key: p.value for p in m.metadata_props}
    edit(props)
    del m.metadata_props[:]
    for k, v in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(m, str(dst))
    return dst


def test_damaged_metadata_is_refused_naming_file_and_key(exported: dict[str, tuple[Path, Path]],
                                                         tmp_path: Path) -> None:
    src = exported["e2e_ppo"][1]
    meta = load_onnx_policy(src).meta
    assert set(meta) == set(METADATA_KEYS)
    assert [i["name"] for i in meta["coral.inputs"]] == [CAMERA_INPUT, OBS_INPUT]
    assert meta["coral.aux_scales"] is not None and meta["coral.action_box"]["low"] == [-1.0, 0.0, 0.0]
    missing = _rewrite(src, tmp_path / "missing.onnx", lambda p: p.pop("coral.camera"))
    with pytest.raises(OnnxPolicyError, match=r"missing\.onnx: metadata lacks 'coral.camera'"):
        load_onnx_policy(missing)
    bad = _rewrite(src, tmp_path / "bad.onnx", lambda p: p.update({"coral.env_config": "{not json"}))
    with pytest.raises(OnnxPolicyError, match=r"bad\.onnx: metadata 'coral.env_config' is not JSON"):
        load_onnx_policy(bad)
    shape = _rewrite(src, tmp_path / "shape.onnx", lambda p: p.update({"coral.inputs": json.dumps(
        [{"name": "camera", "dtype": "uint8", "shape": ["n", 80, 160]},
         {"name": "obs", "dtype": "float32", "shape": ["n", 7]}])}))
    with pytest.raises(OnnxPolicyError, match=r"shape\.onnx: metadata 'coral.inputs' says obs is float32"):
        load_onnx_policy(shape)
    system = _rewrite(src, tmp_path / "system.onnx", lambda p: p.update({"coral.system": '"bogus"'}))
    with pytest.raises(OnnxPolicyError, match="'coral.system' is 'bogus'"):
        load_onnx_policy(system)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model")
    with pytest.raises(OnnxPolicyError, match=r"garbage\.onnx: not a readable ONNX model"):
        load_onnx_policy(garbage)
    # The command line says the same, as an error rather than a traceback.
    assert main(["eval", "--onnx", str(missing), "--maps", "compact", "--n", "1", "--out", str(tmp_path / "e"),
                 "--quiet"]) == 2


def test_a_missing_runtime_names_the_extra() -> None:
    with pytest.raises(ImportError, match=r"'onnx' extra: pip install 'coral\[onnx\]'"):
        require("coral_no_such_module")
