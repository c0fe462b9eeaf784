"""The systems of the paper's comparison, registered by name.

Each system is one module holding a :class:`coral.systems.base.System`
(what the policy sees, its reward, network and env needs); this registry
is the one place that lists them. Adding a system is a new module and a
line in :data:`REGISTRY` (see docs/systems.md).
"""

from __future__ import annotations

from coral._sim import ConfigError
from coral.systems import coral, curla_ppo, e2e_ppo
from coral.systems.base import SYSTEM_FILE, VAE_FILE, ModelSystem, Observer, System
from coral.systems.camera import AuxScales, CameraSystem, LatentObserver
from coral.systems.coral import SimObserver

#: name -> system, in the order of the paper's tables.
REGISTRY: dict[str, System] = {s.name: s for s in (coral.SYSTEM, e2e_ppo.SYSTEM, curla_ppo.SYSTEM)}

#: Registered system names (``coral train --system``).
SYSTEMS: tuple[str, ...] = tuple(REGISTRY)


def get_system(name: str) -> System:
    """The registered system called ``name``."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ConfigError(f"system {name!r}: expected one of {', '.join(REGISTRY)}") from None


__all__ = ["REGISTRY", "SYSTEMS", "SYSTEM_FILE", "VAE_FILE", "AuxScales", "CameraSystem", "LatentObserver",
           "ModelSystem", "Observer", "SimObserver", "System", "get_system"]
