"""Study files: what a study trains and evaluates, read from TOML
(``configs/studies/*.toml``).

A study file names its arms (a system, a config file and ``--set``
overrides), the training map, the seeds, the budget and the evaluations;
:mod:`coral.studies.jobs` expands it into ``coral`` CLI jobs. Like
:mod:`coral.config`, loading refuses unknown keys, missing keys and values
of the wrong type, each error naming the file and the dotted field
(``paper.toml: arm[2].system = 'ppo': ...``).

Relative paths (``map``, ``eval.transfer.maps``, ``arm.config``) are taken
relative to the repository: the nearest directory above the study file that
holds ``pyproject.toml`` (the working directory when there is none, as for
a study file outside a checkout); absolute paths stay as they are.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coral._sim import ConfigError, town_presets
from coral.config import DEFAULT_CONFIG, check_traffic, load_config
from coral.evaluation.runs import map_label
from coral.systems import REGISTRY

#: The shipped study files (``coral/configs/studies``).
STUDY_DIR = DEFAULT_CONFIG.parent / "studies"

#: Policies that need no training, evaluated once per map and list.
REFERENCES = ("autopilot", "random", "constant")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class Arm:
    """One configuration trained with every seed."""

    name: str
    #: A registered system: coral, e2e_ppo, curla_ppo.
    system: str
    #: The config file, resolved (absent in the file: configs/coral.toml).
    config: str
    #: ``--set`` overrides as dotted keys (the study's ``set`` merged under them).
    set: dict[str, Any]
    #: Latent size of a camera system's VAE (default: the system's own).
    vae_latent: int | None = None


@dataclass(frozen=True)
class EvalList:
    """A fixed episode list: ``n`` episodes sampled with ``seed`` at ``stage``."""

    name: str
    n: int
    seed: int
    stage: int
    #: Parallel environments of the evaluation (default: min(n, 16)).
    envs: int
    #: The episodes' traffic (``coral eval --traffic``, the env config's
    #: ``traffic`` table); empty: the paper's static world.
    traffic: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Transfer:
    """Which arms are also evaluated on other maps, with which list."""

    arms: list[str]
    maps: list[str]
    list: str


@dataclass(frozen=True)
class VaeJob:
    """The camera baselines' VAE: frames collected on the training map."""

    frames: int = 10_000
    seed: int = 0
    max_epochs: int | None = None


@dataclass(frozen=True)
class ReportSpec:
    """Which arms feed which table of ``coral study report``."""

    per_stage: list[str] = field(default_factory=list)
    cross_town: list[str] = field(default_factory=list)
    factorial: list[str] = field(default_factory=list)
    lidar: list[str] = field(default_factory=list)
    #: The list whose evaluations on the training map feed the ablations.
    ablation_list: str = ""


@dataclass(frozen=True)
class Study:
    name: str
    #: The training map: a built-in town (``grid``, ``grid:3``) or a resolved .xodr path.
    map: str
    seeds: list[int]
    arms: list[Arm]
    lists: list[EvalList]
    transfer: Transfer | None
    references: list[str]
    vae: VaeJob
    report: ReportSpec
    #: Total environment steps of every arm (None: each config's train.total_steps).
    total_steps: int | None = None
    source: str = ""
    #: Episodes each reference policy plays at each curriculum stage's
    #: setting in the training town, for the per-stage table (0: none).
    stage_references: int = 0

    def arm(self, name: str) -> Arm:
        for a in self.arms:
            if a.name == name:
                return a
        raise KeyError(name)

    def list_named(self, name: str) -> EvalList:
        for lst in self.lists:
            if lst.name == name:
                return lst
        raise KeyError(name)


# -- reading -------------------------------------------------------------------------------

_TOP = {"name", "map", "seeds", "total_steps", "set", "arm", "eval", "vae", "report"}
_ARM = {"name", "system", "config", "set", "vae_latent"}
_EVAL = {"lists", "transfer", "references", "stage_references"}
_LIST = {"n", "seed", "stage", "envs", "traffic"}
_TRANSFER = {"arms", "maps", "list"}
_VAE = {"frames", "seed", "max_epochs"}
_REPORT = {"per_stage", "cross_town", "factorial", "lidar", "ablation_list"}


class _Reader:
    """Typed access to one table of the study file, errors naming ``src`` and the dotted key."""

    def __init__(self, src: str, data: Any, prefix: str, known: set[str]) -> None:
        self.src, self.prefix = src, prefix
        if not isinstance(data, dict):
            raise ConfigError(f"{src}: {prefix or 'the file'} must be a table")
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{src}: unknown key {self.key(unknown[0])} (known: {', '.join(sorted(known))})")
        self.data = data

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str, why: str) -> ConfigError:
        if name in self.data:
            return ConfigError(f"{self.src}: {self.key(name)} = {self.data[name]!r}: {why}")
        return ConfigError(f"{self.src}: {self.key(name)}: {why}")

    def has(self, name: str) -> bool:
        return name in self.data

    def get(self, name: str, kind: str, default: Any = ...) -> Any:
        if name not in self.data:
            if default is ...:
                raise ConfigError(f"{self.src}: missing key {self.key(name)}")
            return default
        v = self.data[name]
        ok = {
            "int": isinstance(v, int) and not isinstance(v, bool),
            "str": isinstance(v, str),
            "table": isinstance(v, dict),
            "list[str]": isinstance(v, list) and all(isinstance(x, str) for x in v),
            "list[int]": isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in v),
            "list[table]": isinstance(v, list) and all(isinstance(x, dict) for x in v),
        }[kind]
        if not ok:
            expected = {"int": "an integer", "str": "a string", "table": "a table", "list[str]": "a list of strings",
                        "list[int]": "a list of integers", "list[table]": "an array of tables ([[...]])"}[kind]
            raise self.error(name, f"expected {expected}")
        return v

    def sub(self, name: str, known: set[str], index: int | None = None) -> _Reader:
        v = self.data.get(name, {})
        key = self.key(name) if index is None else f"{self.key(name)}[{index}]"
        if index is not None:
            v = v[index]
        return _Reader(self.src, v, key, known)


def repository_root(study_file: Path) -> Path:
    """Where a study file's relative paths start (see the module docstring)."""
    for d in study_file.resolve().parents:
        if (d / "pyproject.toml").is_file():
            return d
    return Path.cwd()


def _map(r: _Reader, name: str, value: str, root: Path) -> str:
    town, _, seed = value.partition(":")
    if town in town_presets():
        if seed and not seed.isdigit():
            raise r.error(name, f"built-in town {town!r} takes a whole-number seed ({town}:SEED)")
        return value
    p = Path(value)
    p = p if p.is_absolute() else root / p
    if p.suffix != ".xodr":
        raise r.error(name, f"expected a built-in town ({', '.join(town_presets())}, NAME:SEED) or an .xodr path")
    if not p.is_file():
        raise r.error(name, f"map file not found: {p} (relative paths start at {root})")
    return str(p.resolve())


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _names(r: _Reader, key: str, names: list[str], arms: set[str]) -> list[str]:
    for n in names:
        if n not in arms:
            raise r.error(key, f"no arm named {n!r} (arms: {', '.join(sorted(arms))})")
    if len(set(names)) < len(names):
        raise r.error(key, "names an arm twice")
    return names


def load_study(path: str | Path) -> Study:
    """Reads and checks a study file (see the module docstring)."""
    p = Path(path)
    src = str(p)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"study file not found: {p}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{src}: invalid TOML: {e}") from None
    root = repository_root(p)
    top = _Reader(src, data, "", _TOP)
    name = top.get("name", "str")
    if not _NAME.match(name):
        raise top.error("name", "letters, digits, '.', '_' and '-' only (it names directories)")
    train_map = _map(top, "map", top.get("map", "str"), root)
    seeds = top.get("seeds", "list[int]")
    if not seeds or len(set(seeds)) < len(seeds) or min(seeds) < 0:
        raise top.error("seeds", "need at least one seed, each >= 0 and given once")
    total = top.get("total_steps", "int", None)
    if total is not None and total < 1:
        raise top.error("total_steps", "must be >= 1")
    common = _flatten(top.get("set", "table", {}))

    arms: list[Arm] = []
    for i, _ in enumerate(top.get("arm", "list[table]")):
        a = top.sub("arm", _ARM, i)
        aname = a.get("name", "str")
        if not _NAME.match(aname):
            raise a.error("name", "letters, digits, '.', '_' and '-' only (it names directories)")
        if aname in REFERENCES or any(x.name == aname for x in arms):
            raise a.error("name", "given twice" if aname not in REFERENCES else "names a reference policy")
        system = a.get("system", "str")
        if system not in REGISTRY:
            raise a.error("system", f"expected one of {', '.join(REGISTRY)}")
        cfg_arg = a.get("config", "str", None)
        if cfg_arg is None:
            cfg = DEFAULT_CONFIG.resolve()
        else:
            cfg = Path(cfg_arg) if Path(cfg_arg).is_absolute() else root / cfg_arg
            if not cfg.is_file():
                raise a.error("config", f"config file not found: {cfg} (relative paths start at {root})")
            cfg = cfg.resolve()
        overrides = {**common, **_flatten(a.get("set", "table", {}))}
        try:
            load_config(cfg, overrides)
        except ConfigError as e:
            raise ConfigError(f"{src}: {a.key('set')} (with the study's set) on {cfg.name}: {e}") from None
        latent = a.get("vae_latent", "int", None)
        want = REGISTRY[system].latent_dim
        if latent is not None and want is None:
            raise a.error("vae_latent", f"system {system} has no camera (only e2e_ppo and curla_ppo take a VAE)")
        if latent is not None and latent < 1:
            raise a.error("vae_latent", "must be >= 1")
        arms.append(Arm(aname, system, str(cfg), overrides, latent if latent is not None else want))
    if not arms:
        raise top.error("arm", "need at least one [[arm]]")
    arm_names = {a.name for a in arms}

    ev = top.sub("eval", _EVAL)
    lists: list[EvalList] = []
    lists_table = ev.get("lists", "table", {})
    for lname in lists_table:
        lr = _Reader(src, lists_table, ev.key("lists"), set(lists_table)).sub(lname, _LIST)
        if not _NAME.match(lname):
            raise ev.error("lists", f"list name {lname!r}: letters, digits, '.', '_' and '-' only")
        n = lr.get("n", "int")
        if n < 1:
            raise lr.error("n", "must be >= 1")
        stage = lr.get("stage", "int", 4)
        if not 0 <= stage <= 4:
            raise lr.error("stage", "a curriculum stage 0..4")
        envs = lr.get("envs", "int", min(n, 16))
        if envs < 1:
            raise lr.error("envs", "must be >= 1")
        traffic = lr.get("traffic", "table", {})
        try:
            check_traffic(traffic)
        except ConfigError as e:
            raise lr.error("traffic", str(e)) from None
        lists.append(EvalList(lname, n, lr.get("seed", "int"), stage, envs, traffic))
    if not lists:
        raise ev.error("lists", "need at least one list ([eval.lists.NAME] with n, seed, stage)")
    list_names = {lst.name for lst in lists}
    references = ev.get("references", "list[str]", [])
    for ref in references:
        if ref not in REFERENCES:
            raise ev.error("references", f"{ref!r}: expected some of {', '.join(REFERENCES)}")
    stage_refs = ev.get("stage_references", "int", 0)
    if stage_refs < 0:
        raise ev.error("stage_references", "episodes per stage, >= 0 (0: no per-stage reference rows)")
    if stage_refs and not references:
        raise ev.error("stage_references", "needs eval.references: the policies to play")
    if stage_refs and list_names & {f"stage{k}" for k in range(5)}:
        raise ev.error("stage_references", "its lists are named stage0..stage4: rename the eval list of that name")
    transfer = None
    if ev.has("transfer"):
        tr = ev.sub("transfer", _TRANSFER)
        t_arms = _names(tr, "arms", tr.get("arms", "list[str]"), arm_names)
        t_maps = [_map(tr, "maps", m, root) for m in tr.get("maps", "list[str]")]
        labels = [map_label(m) for m in t_maps]
        if map_label(train_map) in labels or len(set(labels)) < len(labels):
            raise tr.error("maps", "each map once, and not the training map (every arm is evaluated there)")
        t_list = tr.get("list", "str", lists[0].name)
        if t_list not in list_names:
            raise tr.error("list", f"no list named {t_list!r} (lists: {', '.join(sorted(list_names))})")
        transfer = Transfer(t_arms, t_maps, t_list)

    vr = top.sub("vae", _VAE)
    vae = VaeJob(frames=vr.get("frames", "int", 10_000), seed=vr.get("seed", "int", 0),
                 max_epochs=vr.get("max_epochs", "int", None))
    if vae.frames < 1:
        raise vr.error("frames", "must be >= 1")

    rr = top.sub("report", _REPORT)
    report = ReportSpec(
        per_stage=_names(rr, "per_stage", rr.get("per_stage", "list[str]", [a.name for a in arms]), arm_names),
        cross_town=_names(rr, "cross_town", rr.get("cross_town", "list[str]",
                                                    transfer.arms if transfer else []), arm_names),
        factorial=_names(rr, "factorial", rr.get("factorial", "list[str]", []), arm_names),
        lidar=_names(rr, "lidar", rr.get("lidar", "list[str]", []), arm_names),
        ablation_list=rr.get("ablation_list", "str", lists[0].name))
    if report.ablation_list not in list_names:
        raise rr.error("ablation_list", f"no list named {report.ablation_list!r}")
    return Study(name, train_map, list(seeds), arms, lists, transfer, list(references), vae, report, total,
                 str(p.resolve()), stage_refs)
