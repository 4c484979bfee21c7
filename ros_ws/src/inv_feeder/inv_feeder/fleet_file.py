"""The feeder's bounds as a fleet description: what each certifying node is given.

The fleet file (``inv_fleet.fleet``) carries every inverter's plant parameters; the nodes
that certify (admission, controller, dispatcher) and the simulator take them as
``plant.vg_min`` / ``plant.vg_max``. :func:`fleet_document` writes the feeder's bounds
there, so every node uses the same bounds for its inverter.
"""

from __future__ import annotations

import numpy as np

from inv_feeder.bounds import InverterBounds, inverter_bounds
from inv_feeder.feeder import FeederError, load_feeder
from inv_feeder.network import FeederNetwork, build

__all__ = ['fleet_document']


def fleet_document(fn: FeederNetwork, bounds: InverterBounds, *, ts: float | None = None,
                   plant: dict | None = None, on_feeder: bool = False) -> dict:
    """``{'fleet': {...}}``: one inverter per feeder inverter, ``plant`` (common extra plant
    fields, e.g. r, l) with ``vg_min`` / ``vg_max`` from ``bounds``, and a constant grid at
    the V_G of the loaded base case (no injection, loads at the profile's start); with
    ``on_feeder`` the grid is ``kind: feeder`` (V_G from the grid node, that value until its
    first)."""
    base = fn.inverter_vg(fn.solve(fn.injections(np.zeros((fn.inv_bus.size, 2)),
                                                 fn.feeder.loads.start)))[0]
    invs = []
    for name, lo, hi, vg in zip(bounds.names, bounds.vg_min, bounds.vg_max, base):
        invs.append({'name': name,
                     'plant': {**(plant or {}), 'vg_min': float(lo), 'vg_max': float(hi)},
                     'grid': {'kind': 'feeder' if on_feeder else 'constant',
                              'vg': float(vg)}})
    top = {'name': fn.feeder.name, 'inverters': invs}
    if ts is not None:
        top['ts'] = float(ts)
    return {'fleet': top}


def main(argv=None) -> int:
    """``python -m inv_feeder.fleet_file FEEDER.yaml [--out FLEET.yaml] [--ts S]``: the fleet
    file of a feeder, every inverter's plant with its feeder V_G bounds (exit 2 and one line
    on a bad feeder)."""
    import argparse
    import sys

    import yaml


    ap = argparse.ArgumentParser(prog='python -m inv_feeder.fleet_file',
                                 description='write the fleet file of a feeder (V_G bounds '
                                             'from its power flow)')
    ap.add_argument('feeder', help='feeder YAML (docs/feeder.md)')
    ap.add_argument('--out', help='fleet YAML to write (default: stdout)')
    ap.add_argument('--ts', type=float, default=None, help='control period, s')
    args = ap.parse_args(argv)
    try:
        fn = build(load_feeder(args.feeder))
        doc = fleet_document(fn, inverter_bounds(fn), ts=args.ts)
    except FeederError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    text = (f'# fleet of feeder {fn.feeder.name} ({args.feeder}): plant.vg_min / vg_max are '
            f'its V_G bounds over the\n# capability boxes and the load range '
            f'(inv_feeder.bounds); grid: the loaded base case\n'
            + yaml.safe_dump(doc, sort_keys=False))
    if args.out:
        try:
            with open(args.out, 'w') as f:
                f.write(text)
        except OSError as exc:
            print(f'error: {args.out}: cannot write: {exc.strerror or exc}', file=sys.stderr)
            return 2
    else:
        sys.stdout.write(text)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
