"""The simulator as Python sees it: worlds (:mod:`coral.sim.maps`), the
per-step quantities and termination reasons (:mod:`coral.sim.quantities`),
the observation layout and action box (:mod:`coral.sim.layout`). The
compiled core is :mod:`coral._sim`."""
