"""Closed-loop runs of the ROS-free simulator for the identification's tests and bench.

The simulator (``inv_sim.simulator.Simulator``) runs its true plant with bounded uniform
sensor noise; the control law is computed with the nominal plant (Table I) and the shipped
gain; a new random setpoint every ``period`` steps is the excitation docs/identify.md asks
for (``hold``: one setpoint throughout, no excitation but the noise).
"""

from __future__ import annotations

import numpy as np

from inv_core import ControlLaw, PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_sim.grid import GridProfileConfig, MeasurementNoise
from inv_sim.simulator import Simulator

__all__ = ['NOMINAL', 'simulate']

NOMINAL = PlantParams()


def simulate(true: PlantParams, steps: int, *, delay=0, noise=(2.0, 2.0, 0.05), seed=0,
             period=300, hold=None):
    """Measurement and command columns of a closed-loop run (as inv_bag.bagdata loads them),
    and the true states."""
    law = ControlLaw(NOMINAL, DEFAULT_GAIN)
    prof = GridProfileConfig(kind='random_walk', vg=110.0, sigma=0.2, seed=seed)
    sim = Simulator(true, DEFAULT_TS, (0.0, 0.0), prof,
                    noise=MeasurementNoise(*noise, seed=seed), delay=delay)
    rng = np.random.default_rng(seed)
    meas = {k: [] for k in ('step', 'run_id', 'p', 'q', 'vg')}
    cmd = {k: [] for k in ('step', 'run_id', 'u_p', 'u_q')}
    states = []
    ref = (0.0, 0.0)
    for k in range(steps):
        if hold is not None:
            ref = hold
        elif k % period == 0:
            ref = (rng.uniform(0.0, 2000.0), rng.uniform(-500.0, 500.0))
        states.append((sim.p, sim.q))
        m = sim.measurement()
        for key, v in (('step', m.step), ('run_id', m.run_id), ('p', m.p), ('q', m.q),
                       ('vg', m.vg)):
            meas[key].append(v)
        u = law(m.p, m.q, ref[0], ref[1], m.vg * m.vg)
        for key, v in (('step', m.step), ('run_id', m.run_id), ('u_p', u[0]), ('u_q', u[1])):
            cmd[key].append(v)
        sim.apply(*u)
    return ({k: np.array(v) for k, v in meas.items()}, {k: np.array(v) for k, v in cmd.items()},
            np.array(states))
