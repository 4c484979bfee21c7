"""The simulated inverter: exact ZOH plant stepped once per control period (ROS-free).

Step k: the plant is at x_k and V_G(k) is held over the period. The
controller's command for step k (computed from the measurement of step k) is
applied with zero-order hold; the simulator computes the true output voltage
U_k = |u_k| / V_G(k), checks it against the limits (the ground truth), and
advances to x_{k+1} with :class:`inv_core.SampledPlant`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from inv_core import PlantParams, SampledPlant

from inv_sim.grid import GridProfile, GridProfileConfig, MeasurementNoise

__all__ = ['MeasurementData', 'TruthData', 'Simulator']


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
    """

    def __init__(self, params: PlantParams, ts: float, x0, profile: GridProfileConfig,
                 run_id: int = 1, noise: MeasurementNoise | None = None) -> None:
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

    def measurement(self) -> MeasurementData:
        """The measurement of the current step (state, V_G, grid angle)."""
        theta = math.fmod(self.params.omega * self.step * self.ts, 2.0 * math.pi)
        n_p, n_q, n_v = self.noise(self.step)
        vg = self.vg + n_v
        return MeasurementData(self.step, self.run_id, self.p + n_p, self.q + n_q, vg,
                               vg * math.cos(theta), vg * math.sin(theta), theta)

    def apply(self, u_p: float, u_q: float) -> TruthData:
        """Apply the command of the current step, record the truth, advance one step."""
        u_mag = SampledPlant.voltage(u_p, u_q, self.vg)
        violation = not (self.params.u_min <= u_mag <= self.params.u_max)
        if violation:
            self.violation_count += 1
        truth = TruthData(self.step, self.run_id, self.vg, u_mag, violation, self.violation_count)
        self.p, self.q = self.plant.step(self.p, self.q, u_p, u_q, self.vg * self.vg)
        self.grid.observe_offset(u_p - self.vg * self.vg, u_q)
        self.step += 1
        self.vg = self.grid(self.step)
        return truth
