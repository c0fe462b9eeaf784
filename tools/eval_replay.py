"""What the tools that replay a ``coral eval`` directory's episodes share
(stuck_episodes.py, lateral_profile.py): their four arguments (--model,
--eval, --map-label, --map-spec), and the eval's rows, its episode list, the
model and the map they name, and a batch env that plays chosen rows again
under the evaluation-mode termination the eval used."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from coral import BatchEnv
from coral.evaluation.protocol import eval_config, load_episode_list
from coral.evaluation.runs import map_label
from coral.sim.maps import load_world
from coral.systems.models import load_policy


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--model", required=True, help="run directory (its final/) or a directory holding model.zip")
    ap.add_argument("--eval", required=True, help="coral eval output directory")
    ap.add_argument("--map-label", default=None, help="map subdirectory of the eval (default: the only one)")
    ap.add_argument("--map-spec", default=None, help="the map itself (default: from eval.json)")


def _map_spec(eval_dir: Path, label: str) -> str:
    for spec in json.loads((eval_dir / "eval.json").read_text()).get("maps", []):
        if map_label(str(spec)) == label:
            return str(spec)
    raise SystemExit(f"{eval_dir / 'eval.json'}: no map labelled {label!r} (pass --map-spec)")


@dataclass
class EvalReplay:
    """One map of an eval directory: ``rows`` are its results (by list
    index); :meth:`env` loads the model and the map and replays rows."""

    dir: Path
    label: str
    rows: list[dict[str, Any]]
    model: str
    map_spec: str | None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> EvalReplay:
        ev = Path(args.eval)
        maps = sorted(p.name for p in ev.glob("*") if (p / "results.jsonl").is_file())
        label = args.map_label or (maps[0] if maps else "")
        if label not in maps:
            raise SystemExit(f"{ev}: no {label or '<map>'}/results.jsonl here (a coral eval --out directory; "
                             f"maps found: {', '.join(maps) or 'none'})")
        rows = sorted((json.loads(x) for x in (ev / label / "results.jsonl").read_text().splitlines()),
                      key=lambda r: r["index"])
        return cls(ev, label, rows, args.model, args.map_spec)

    @property
    def where(self) -> Path:
        return self.dir / self.label

    def env(self, rows: list[dict[str, Any]]) -> tuple[Any, BatchEnv, dict[str, Any]]:
        """The policy, one env per row playing that row's episode (one
        thread, seed 0), and the env config."""
        episodes = load_episode_list(self.where / "episodes.jsonl")
        policy = load_policy(self.model)
        world = load_world(self.map_spec or _map_spec(self.dir, self.label))
        cfg = eval_config(None, policy.env_config)
        env = BatchEnv(world, len(rows), json.dumps(cfg), seed=0, threads=1,
                       episodes=[episodes[r["index"]] for r in rows])
        return policy, env, cfg
