"""What decides a run's numbers besides its seed, recorded in run.json and
eval.json: the code (git commit, whether the tree was dirty, package
version), the world (a hash of its lanes, lights and scene), and the float
environment (torch and numpy versions, thread counts, the CPU's vector
instruction set). Training floats depend on all of them: the same seed on
another thread count or CPU is another run."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

#: The vector extensions, widest first, whose presence changes which
#: kernels torch and numpy pick (and so the floats).
_ISA_FLAGS = ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd")


def cpu_isa() -> str | None:
    """The widest vector instruction set this CPU reports (Linux
    /proc/cpuinfo; None where it cannot be read)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            flags.update(line.split(":", 1)[1].split())
            break
    return next((f for f in _ISA_FLAGS if f in flags), None)


def git_state(root: Path | None = None) -> dict[str, Any]:
    """``{"commit": sha, "dirty": bool}`` of the checkout the package runs
    from; Nones for an installed wheel (no checkout)."""
    import coral

    root = root or Path(coral.__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return {"commit": None, "dirty": None}
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(status.strip())}


def world_hash(world: Any) -> str:
    """SHA-256 of the world as the simulator holds it (lanes, junctions,
    lights and obstacles), so two runs on 'Town05' are known to have met the
    same map and scene."""
    doc = json.dumps(world.geometry(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(doc.encode()).hexdigest()


def provenance(world: Any | None = None, *, sim_threads: int | None = None) -> dict[str, Any]:
    """The record of what decides the floats (see the module doc)."""
    import numpy as np

    import coral

    out: dict[str, Any] = {**git_state(), "coral_version": coral.__version__, "python": platform.python_version(),
                           "numpy": np.__version__, "cpu_isa": cpu_isa(), "machine": platform.machine(),
                           "sim_threads": sim_threads, "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}
    # Versions of what this process uses; a policy played from ONNX uses
    # neither torch nor stable-baselines3, and they are not imported here.
    torch = sys.modules.get("torch")
    out["torch"] = getattr(torch, "__version__", None)
    out["torch_threads"] = torch.get_num_threads() if torch is not None else None
    sb3 = sys.modules.get("stable_baselines3")
    out["stable_baselines3"] = getattr(sb3, "__version__", None)
    if world is not None:
        out["world"] = world.name
        out["world_sha256"] = world_hash(world)
    return out
