"""The simulator's per-step quantities and termination reasons by name:
what rewards, metrics and analyses read from ``BatchEnv.quantities()`` and
``BatchEnv.reasons()``."""

from __future__ import annotations

from coral._sim import collision_kinds, quantity_names, termination_reasons

#: Column of each per-step quantity in ``BatchEnv.quantities()``.
QUANTITY = {name: i for i, name in enumerate(quantity_names())}

#: Termination reason code -> name.
REASONS = dict(termination_reasons())

#: Collision kind code (the ``collision_kind`` quantity) -> name.
COLLISION_KINDS = dict(collision_kinds())

#: Done codes written by the simulator.
RUNNING, TERMINATED, TRUNCATED = 0, 1, 2
