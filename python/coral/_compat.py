"""The module paths of coral 0.1 (one flat package), kept importable for
one release: ``import coral.env`` still works and warns where its names
live now. Remove in 0.3."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType
from typing import Sequence

#: Old module -> the modules its public names moved to (first: the main one).
MOVED: dict[str, tuple[str, ...]] = {
    "coral.env": ("coral.envs.gym_env", "coral.sim.quantities", "coral.sim.layout", "coral.rewards.base"),
    "coral.vec_env": ("coral.envs.vec_env",),
    "coral.reward": ("coral.rewards.stage_aware",),
    "coral.baseline_rewards": ("coral.rewards.baselines",),
    "coral.policy": ("coral.systems.multistream",),
    "coral.models": ("coral.systems.models",),
    "coral.evaluate": ("coral.evaluation.protocol",),
    "coral.metrics": ("coral.evaluation.metrics",),
    "coral.eval_run": ("coral.evaluation.runs",),
    "coral.stage_evals": ("coral.evaluation.stage_evals",),
    "coral.autopilot": ("coral.evaluation.autopilot",),
    "coral.report": ("coral.evaluation.report",),
    "coral.tables": ("coral.evaluation.tables",),
    "coral.curves": ("coral.evaluation.curves",),
    "coral.curriculum": ("coral.training.curriculum",),
    "coral.train": ("coral.training.train", "coral.training.callbacks"),
    "coral.render": ("coral.viz.replay", "coral.envs.topdown"),
    "coral.maps": ("coral.sim.maps",),
    "coral.atomic": ("coral.common.atomic",),
    "coral.progress": ("coral.common.progress",),
}


class _Moved(importlib.abc.Loader):
    def __init__(self, targets: Sequence[str]) -> None:
        self.targets = targets

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return None

    def exec_module(self, module: ModuleType) -> None:
        warnings.warn(f"{module.__name__} moved to {', '.join(self.targets)} (the old path goes in coral 0.3)",
                      DeprecationWarning, stacklevel=2)
        for target in reversed(self.targets):
            new = importlib.import_module(target)
            module.__dict__.update({k: v for k, v in vars(new).items() if not k.startswith("__")})


class _MovedFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
                  ) -> importlib.machinery.ModuleSpec | None:
        targets = MOVED.get(fullname)
        return importlib.util.spec_from_loader(fullname, _Moved(targets)) if targets else None


def install() -> None:
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
