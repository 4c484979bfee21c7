"""The feeder's bounds as a fleet description: what each certifying node is given.

The fleet file (``inv_fleet.fleet``) carries every inverter's plant parameters; the nodes
that certify (admission, controller, dispatcher) and the simulator take them as
``plant.vg_min`` / ``plant.vg_max``. :func:`fleet_document` writes the feeder's bounds
there, so every node uses the same bounds for its inverter.
"""

from __future__ import annotations

import numpy as np

from inv_feeder.bounds import InverterBounds
from inv_feeder.network import FeederNetwork

__all__ = ['fleet_document']


def fleet_document(fn: FeederNetwork, bounds: InverterBounds, *, ts: float | None = None,
                   plant: dict | None = None) -> dict:
    """``{'fleet': {...}}``: one inverter per feeder inverter, ``plant`` (common extra plant
    fields, e.g. r, l) with ``vg_min`` / ``vg_max`` from ``bounds``, and a constant grid at
    the V_G of the loaded base case (no injection, loads at the profile's start)."""
    base = fn.inverter_vg(fn.solve(fn.injections(np.zeros((fn.inv_bus.size, 2)),
                                                 fn.feeder.loads.start)))[0]
    invs = []
    for name, lo, hi, vg in zip(bounds.names, bounds.vg_min, bounds.vg_max, base):
        invs.append({'name': name,
                     'plant': {**(plant or {}), 'vg_min': float(lo), 'vg_max': float(hi)},
                     'grid': {'kind': 'constant', 'vg': float(vg)}})
    top = {'name': fn.feeder.name, 'inverters': invs}
    if ts is not None:
        top['ts'] = float(ts)
    return {'fleet': top}
