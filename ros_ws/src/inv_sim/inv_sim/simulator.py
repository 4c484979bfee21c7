"""The simulated inverter: exact ZOH plant stepped once per control period (ROS-free).

Step k: the plant is at x_k and V_G(k) is held over the period. The
controller's command for step k (computed from the measurement of step k) is
applied with zero-order hold; the simulator computes the true output voltage
U_k = |u_k| / V_G(k), checks it against the limits (the ground truth), and
advances to x_{k+1} with :class:`inv_core.SampledPlant`.

The plant is the simulator's own ``params`` (its true plant): the controller may compute its
law with another, nominal, one.

Computation delay (``delay=1``): the command received for step k acts over step k + 1, as
on a DSP that updates its PWM one period after sampling; over step 0 the command in force
before acts, taken as the one that holds the plant at rest at x0 under V_G(0),
``u_-1 = (Gamma B)^-1 (I - Phi) x0 + [V_G(0)^2, 0]`` (``[V_G(0)^2, 0]`` from the origin: the
inverter's voltage equal to the grid's). Then the truth of step k is
``U_k = |u_{k-1}| / V_G(k)``, of the command in force over that step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_core import DELAYS, PlantParams, SampledPlant   # DELAYS: the one list (model_params)

from inv_sim.grid import GridProfile, GridProfileConfig, MeasurementNoise

__all__ = ['MeasurementData', 'TruthData', 'Simulator', 'DELAYS']

#: Periods of computation delay the simulator can apply.


@dataclass(frozen=True)
class MeasurementData:
    step: int
    run_id: int
    p: float
    q: float
    vg: float
    v_alpha: float
    v_beta: float
    theta: float


@dataclass(frozen=True)
class TruthData:
    step: int
    run_id: int
    vg: float
    u_mag: float
    violation: bool
    violation_count: int
    #: the tag given with the command applied over this step (with delay 1: the previous one)
    tag: object = None


class Simulator:
    """Plant state, step counter and grid profile.

    Parameters
    ----------
    params : PlantParams
    ts : float
        Control period = simulation step, s.
    x0 : (float, float)
        Initial [P, Q] (W, var).
    profile : GridProfileConfig
    run_id : int
        Identifies this run; :meth:`restart` takes a new one.
    noise : MeasurementNoise, optional
        Errors added to the published measurement (the plant is not affected).
    delay : int
        Periods of computation delay, 0 or 1 (module docstring).

    Raises
    ------
    ValueError
        A non-finite x0, a bad profile, a delay not in :data:`DELAYS`.
    """

    def __init__(self, params: PlantParams, ts: float, x0, profile: GridProfileConfig,
                 run_id: int = 1, noise: MeasurementNoise | None = None,
                 delay: int = 0) -> None:
        if isinstance(delay, bool) or delay not in DELAYS:
            raise ValueError(f'control.delay must be 0 or 1 (periods), got {delay!r}')
        self.delay = int(delay)
        self.params = params
        self.plant = SampledPlant(params, ts)
        self.ts = self.plant.ts
        self.x0 = (float(x0[0]), float(x0[1]))
        if not all(math.isfinite(v) for v in self.x0):
            raise ValueError(f'initial state x0 must be finite, got {x0!r}')
        self.grid = GridProfile(profile, params.vg_min, params.vg_max, self.ts)
        self.noise = noise if noise is not None else MeasurementNoise()
        self.restart(run_id)

    def restart(self, run_id: int) -> None:
        """Back to x0 at step 0, with a new run id and a fresh grid profile."""
        self.run_id = int(run_id)
        self.step = 0
        self.p, self.q = self.x0
        self.violation_count = 0
        self.grid.reset()
        self.grid.limits = (self.params.u_min, self.params.u_max)
        self.noise.reset()
        self.vg = self.grid(0)
        self.pending = self.rest_command() if self.delay else None

    def rest_command(self) -> tuple:
        """``(u_P, u_Q, tag)``: the command that holds the plant at rest at x0 under the
        V_G of the current step (the command in force before step 0 with delay 1)."""
        disc = self.plant.disc
        w = np.linalg.solve(disc.gamma_b, (np.eye(2) - disc.phi) @ np.array(self.x0))
        return float(w[0]) + self.vg * self.vg, float(w[1]), None

    def measurement(self) -> MeasurementData:
        """The measurement of the current step (state, V_G, grid angle)."""
        theta = math.fmod(self.params.omega * self.step * self.ts, 2.0 * math.pi)
        n_p, n_q, n_v = self.noise(self.step)
        vg = self.vg + n_v
        return MeasurementData(self.step, self.run_id, self.p + n_p, self.q + n_q, vg,
                               vg * math.cos(theta), vg * math.sin(theta), theta)

    def apply(self, u_p: float, u_q: float, tag=None) -> TruthData:
        """Take the command of the current step (``tag``: carried to the truth of the step it
        acts over), apply the command in force (this one; with delay 1 the previous one),
        record the truth, advance one step."""
        if self.delay:
            (u_p, u_q, tag), self.pending = self.pending, (u_p, u_q, tag)
        u_mag = SampledPlant.voltage(u_p, u_q, self.vg)
        violation = not (self.params.u_min <= u_mag <= self.params.u_max)
        if violation:
            self.violation_count += 1
        truth = TruthData(self.step, self.run_id, self.vg, u_mag, violation, self.violation_count,
                          tag)
        self.p, self.q = self.plant.step(self.p, self.q, u_p, u_q, self.vg * self.vg)
        self.grid.observe_offset(u_p - self.vg * self.vg, u_q)
        self.step += 1
        self.vg = self.grid(self.step)
        return truth
