"""Checks of a run against the ground truth (ROS-free).

* :func:`violation_summary`: from the recorded truth topic, the steps run under
  admitted setpoints and the violations among them (must be zero).
* :func:`replay_witness`: a rejection's witness replayed in the simulator core
  (:class:`inv_sim.simulator.Simulator`, the plant the node runs) with V_G held
  at the witness value, under the law of inv_core: the named limit must be
  crossed at the witness step, with the U the certificate predicted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inv_core import ControlLaw, PlantParams

__all__ = ['ViolationSummary', 'violation_summary', 'WitnessReplay', 'replay_witness']


@dataclass(frozen=True)
class ViolationSummary:
    steps_admitted: int        # truth steps whose command served an admitted setpoint
    violations_admitted: int   # ... of which U left [u_min, u_max]
    steps_hold: int            # steps under the hold setpoint (no certificate)
    violations_hold: int
    first_violation_step: int | None


def violation_summary(run) -> ViolationSummary:
    t = run.truth
    if len(t.get('step', ())) == 0:
        return ViolationSummary(0, 0, 0, 0, None)
    admitted = t['cert'] != ''
    viol = t['violation'] | (t['u_mag'] < t['u_min']) | (t['u_mag'] > t['u_max'])
    bad = np.flatnonzero(admitted & viol)
    return ViolationSummary(int(admitted.sum()), int(bad.size), int((~admitted).sum()),
                            int((~admitted & viol).sum()),
                            int(t['step'][bad[0]]) if bad.size else None)


@dataclass(frozen=True)
class WitnessReplay:
    step: int
    vg: float
    limit: str
    u_certificate: float      # U the certificate predicted, V
    u_simulated: float        # U the simulator produced, V
    violated: bool            # the named limit was crossed at that step


def replay_witness(cert: dict) -> WitnessReplay | None:
    """Replay ``cert['witness']`` (a certificate dict, see Certificate.to_dict)."""
    from inv_sim.grid import GridProfileConfig
    from inv_sim.simulator import Simulator

    w = cert.get('witness')
    if not w or w.get('step') is None or w['step'] < 0:
        return None
    params = PlantParams(**cert['params'])
    k = np.asarray(cert['gain'], dtype=float).reshape(2, 2)
    law = ControlLaw(params, k)
    step, vg = int(w['step']), float(w['vg'])
    sim = Simulator(params, float(cert['ts']), cert['x0'],
                    GridProfileConfig(kind='constant', vg=vg, hold=((step, vg),)))
    p_ref, q_ref = (float(v) for v in cert['x_ref'])
    truth = None
    for _ in range(step + 1):
        u_p, u_q = law(sim.p, sim.q, p_ref, q_ref, sim.vg * sim.vg)
        truth = sim.apply(u_p, u_q)
    crossed = truth.u_mag > params.u_max if w['limit'] == 'upper' else truth.u_mag < params.u_min
    return WitnessReplay(step, vg, w['limit'], float(w['u']), float(truth.u_mag), bool(crossed))
