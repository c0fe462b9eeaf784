"""The package is laid out like the pipeline: each stage imports only from
the stages before it (function-level imports included), and coral 0.1's
flat module paths still import, with a DeprecationWarning."""

from __future__ import annotations

import ast
import importlib
import sys
import warnings
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "python" / "coral"

#: Stages, lowest first; a module may import from its own stage and below.
LAYERS = [
    ("_sim", "config", "common"),
    ("sim",),
    ("rewards",),
    ("envs",),
    ("vae",),
    ("systems",),
    ("export",),
    ("evaluation",),
    ("training",),
    ("viz",),
    ("studies",),
    ("cli",),
]
RANK = {name: k for k, names in enumerate(LAYERS) for name in names}


def stage_of(module: str) -> str | None:
    """``coral.envs.gym_env`` -> ``envs``; None for the package root."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def imported(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("coral"):
            if node.module == "coral":
                out += [(node.lineno, f"coral.{a.name}") for a in node.names]
            else:
                out.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("coral.")]
    return out


def test_no_module_imports_from_a_later_stage() -> None:
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent).with_suffix("")
        module = ".".join(rel.parts).removesuffix(".__init__")
        own = stage_of(module)
        if own is None or own == "_compat":
            continue  # the package root re-exports; the compat shim maps old names
        assert own in RANK, f"{module}: stage {own!r} is not in LAYERS"
        for line, target in imported(path):
            st = stage_of(target)
            if st is None or st not in RANK:
                continue  # coral's re-exported core names (coral.World, ...)
            if RANK[st] > RANK[own]:
                bad.append(f"{path.relative_to(PKG)}:{line}: {own} imports {target} ({st} is a later stage)")
    assert not bad, "\n".join(bad)


def test_every_subpackage_is_a_stage() -> None:
    stages = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert stages <= set(RANK), stages - set(RANK)


@pytest.mark.parametrize("old, name, new", [
    ("coral.env", "CoralEnv", "coral.envs.gym_env"),
    ("coral.env", "QUANTITY", "coral.sim.quantities"),
    ("coral.vec_env", "CoralVecEnv", "coral.envs.vec_env"),
    ("coral.reward", "StageAwareReward", "coral.rewards.stage_aware"),
    ("coral.train", "RunSpec", "coral.training.train"),
    ("coral.evaluate", "evaluate", "coral.evaluation.protocol"),
    ("coral.render", "render_episode", "coral.viz.replay"),
])
def test_old_module_paths_still_import_with_a_warning(old: str, name: str, new: str) -> None:
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert getattr(mod, name) is getattr(importlib.import_module(new), name)
    assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught)


def test_cli_conventions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from coral.cli import main

    # --steps 0 is refused like --steps -5 (it used to start a 500k run).
    for bad in ("0", "-5"):
        with pytest.raises(SystemExit) as e:
            main(["train", "--steps", bad, "--out", str(tmp_path / "never")])
        assert e.value.code == 2
        assert "must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()
    # Every command takes its output as --out.
    png = tmp_path / "compact.png"
    assert main(["map", "render", "compact", "--out", str(png)]) == 0 and png.stat().st_size > 0
