"""The grid node's logic (ROS-free): V_G of every inverter from the feeder's power flow.

Every ``period_steps`` control steps (lockstep: the node counts steps; real time:
``grid_period / ts``) :meth:`FeederGrid.step` solves the power flow from the loads (the
seeded profile, one value per solve) and the fleet's latest P and Q, and sets each
inverter's target V_G. Between solves the published V_G moves toward its target by at most
``rate x ts`` per step (the declared ``grid.rate`` of the certificate's grid envelope), so
a solve never makes V_G jump; with ``rate = inf`` it jumps to the target at the solve step.
Every published value lies between two targets, so inside the feeder bounds of
:mod:`inv_feeder.bounds` whenever the fleet's P, Q are inside their capability boxes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from inv_feeder.feeder import FeederError
from inv_feeder.network import FeederNetwork, load_factors

__all__ = ['FeederGrid', 'BusReport']


@dataclass(frozen=True)
class BusReport:
    """Every bus voltage of one solve (what the grid node publishes on ``bus_voltages``).

    names : bus names, the solver's bus order; vm_pu : (n,) |V| in pu; v : (n,) line-to-line
    |V| in V; slack : index of the external grid's bus; band : the feeder's (lo, hi) pu;
    lowest, highest : (name, pu) over the buses but the slack; step, solve : the control
    step of the solve (0 for a solve outside :meth:`FeederGrid.step`) and the solve count.
    """

    names: tuple
    vm_pu: np.ndarray
    v: np.ndarray
    slack: int
    band: tuple
    lowest: tuple
    highest: tuple
    step: int
    solve: int


class FeederGrid:
    """Power flow every ``period_steps`` steps, rate-limited V_G in between.

    Parameters
    ----------
    fn : FeederNetwork
    period_steps : int
        Steps between solves (M >= 1).
    ts : float
        Control period, s.
    rate : float
        Largest |dV_G/dt| published, V/s (inf: none).
    max_solves : int
        Length of the load profile drawn (solves beyond it hold its last value).
    """

    def __init__(self, fn: FeederNetwork, period_steps: int, ts: float, rate: float = math.inf,
                 max_solves: int = 100000) -> None:
        if isinstance(period_steps, bool) or not isinstance(period_steps, int) or period_steps < 1:
            raise FeederError(f'grid period must be an integer >= 1 step, got {period_steps!r}')
        if not (isinstance(ts, (int, float)) and math.isfinite(ts) and ts > 0.0):
            raise FeederError(f'ts must be a finite number > 0 s, got {ts!r}')
        if not (isinstance(rate, (int, float)) and rate > 0.0) or math.isnan(rate):
            raise FeederError(f'grid rate must be > 0 V/s (inf: none), got {rate!r}')
        self.fn = fn
        self.period_steps = period_steps
        self.max_step = float(rate) * float(ts)
        self.factors = load_factors(fn.feeder, max_solves, fn.load_bus.size)
        self.vg = None
        self.target = None
        self.bus_vm = None
        self.solve_step = None
        self.solves = 0
        self.solve_times = []

    def solve(self, pq, index: int) -> np.ndarray:
        """Solve at inverter powers ``pq`` (N, 2) and the profile's ``index``-th load
        factors; returns the target V_G (N,) and records the solve time."""
        f = self.factors[min(int(index), self.factors.shape[0] - 1)]
        t0 = time.perf_counter()
        flow = self.fn.solve(self.fn.injections(pq, f))
        self.solve_times.append(time.perf_counter() - t0)
        self.solves += 1
        self.bus_vm = flow.vm[0]
        return self.fn.inverter_vg(flow)[0]

    def step(self, k: int, pq) -> np.ndarray:
        """V_G (N,) to publish for step ``k`` given the fleet's P, Q (N, 2) at step ``k``."""
        k = int(k)
        if self.vg is None:
            self.target = self.solve(pq, k // self.period_steps)
            self.solve_step = k
            self.vg = self.target.copy()
            return self.vg.copy()
        if k % self.period_steps == 0:
            self.target = self.solve(pq, k // self.period_steps)
            self.solve_step = k
        d = np.clip(self.target - self.vg, -self.max_step, self.max_step)
        self.vg = self.vg + d
        return self.vg.copy()

    def bus_report(self) -> BusReport:
        """The bus voltages of the last solve. FeederError before the first."""
        if self.bus_vm is None:
            raise FeederError('no power flow solved yet')
        fn = self.fn
        vm = np.asarray(self.bus_vm, dtype=float)
        others = fn.others
        lo, hi = others[int(np.argmin(vm[others]))], others[int(np.argmax(vm[others]))]
        names = tuple(fn.bus_name[k] for k in range(fn.n))
        return BusReport(names, vm.copy(), vm * fn.bus_vn_kv * 1e3, int(fn.ref),
                         tuple(fn.feeder.limits.vm_pu), (names[lo], float(vm[lo])),
                         (names[hi], float(vm[hi])), 0 if self.solve_step is None else int(self.solve_step),
                         self.solves)

    def diagnostics(self) -> dict:
        """Solve cost: count, mean and max time (s), the last solve's extreme bus voltages."""
        t = np.asarray(self.solve_times) if self.solve_times else np.zeros(1)
        vm = self.bus_vm if self.bus_vm is not None else np.full(1, math.nan)
        return {'solves': self.solves, 'solve_mean_s': float(t.mean()),
                'solve_max_s': float(t.max()), 'vm_min_pu': float(np.min(vm)),
                'vm_max_pu': float(np.max(vm))}
