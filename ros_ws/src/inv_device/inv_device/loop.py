"""The device's inner loop, one control period per :meth:`DeviceLoop.step` (ROS-free, no clock).

Step k: the plant (the **true** one, :attr:`DeviceConfig.plant`) is at x_k, V_G(k) is held over
the period. The law (:class:`inv_core.ControlLaw` with the **nominal** plant and gain of the
device file) computes u_k from the measurement of step k and the reference in force at step k.
With ``delay = 0`` u_k acts over step k; with ``delay = 1`` it acts over step k + 1 (the
command over step 0 is the law's steady-state command at x0). The truth of the step is
``U_k = |u acting| / V_G(k)``, recorded with V_G(k) for every step (:class:`Truth`), and the
plant advances with :class:`inv_core.SampledPlant`.

The state of a step also says where the command in force over it came from
(:attr:`StepState.cmd_p` ... ``cmd_q_ref``): with ``delay = 1`` the measured state and the
reference of the step before, from which the law computed it (before step 0: x0 itself, the
command at rest there); the vendor model exposes them with the state in one read (the
snapshot a delayed window certificate starts from, docs/device.md).

A setpoint handed to :meth:`DeviceLoop.set_reference` between two steps is in force from the
next step on (``write_delay`` steps later with the device file's ``write_delay``), both
components at once (one 704 write is one reference).
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

from inv_core import ControlLaw, SampledPlant

from inv_device.config import DeviceConfig

__all__ = ['DeviceLoop', 'Truth', 'StepState']


@dataclass(frozen=True)
class StepState:
    """What model 701 shows after a step: the state x_k, V_G(k) and the step index k."""

    step: int
    p: float
    q: float
    vg: float
    p_ref: float
    q_ref: float
    cmd_p: float = 0.0
    cmd_q: float = 0.0
    cmd_p_ref: float = 0.0
    cmd_q_ref: float = 0.0


class Truth:
    """Every step's k-ordered U and V_G (and the reference in force), as compact arrays."""

    def __init__(self) -> None:
        self.u = array('d')
        self.vg = array('d')
        self.p_ref = array('d')
        self.q_ref = array('d')
        self.p = array('d')
        self.q = array('d')

    def __len__(self) -> int:
        return len(self.u)

    def append(self, u: float, vg: float, p_ref: float, q_ref: float, p: float, q: float) -> None:
        self.u.append(u)
        self.vg.append(vg)
        self.p_ref.append(p_ref)
        self.q_ref.append(q_ref)
        self.p.append(p)
        self.q.append(q)

    def violations(self, u_min: float, u_max: float, start: int = 0) -> int:
        """Steps from ``start`` whose U left [u_min, u_max]."""
        return sum(1 for v in self.u[start:] if not u_min <= v <= u_max)


class DeviceLoop:
    def __init__(self, cfg: DeviceConfig) -> None:
        self.cfg = cfg
        dev = cfg.device
        self.law = ControlLaw(dev.plant, dev.gain)
        self.plant = SampledPlant(cfg.plant, dev.ts)
        self.ts = self.plant.ts
        self.delay = dev.delay
        self.limits = (dev.plant.u_min, dev.plant.u_max)
        self.k = 0
        self.p, self.q = cfg.x0
        self.p_ref, self.q_ref = cfg.setpoint0
        self.truth = Truth()
        self.violation_count = 0
        #: (step, p_ref, q_ref) of every reference change, the step it was first in force.
        self.applied: list = []
        self._pending = None
        self.write_delay = int(dev.write_delay)
        vg0 = self.vg_at(0)
        self._u_prev = self.law(self.p, self.q, self.p, self.q, vg0 * vg0)
        #: (P, Q, P_ref, Q_ref) the latest command was computed from (delay 1: the one in
        #: force over the next step); before step 0 the command at rest at x0
        self._cmd_from = (self.p, self.q, self.p, self.q)

    def vg_at(self, k: int) -> float:
        c = self.cfg
        if c.vg_amplitude == 0.0:
            return c.vg
        return c.vg + c.vg_amplitude * math.sin(2.0 * math.pi * c.vg_frequency * k * self.ts)

    def set_reference(self, p_ref: float, q_ref: float) -> int:
        """In force from the next step on, ``write_delay`` steps later with one (thread-safe:
        one tuple assignment); the step it is first in force."""
        due = self.k + self.write_delay
        self._pending = (float(p_ref), float(q_ref), due)
        return due

    def state(self) -> StepState:
        c = self._cmd_from
        return StepState(self.k, self.p, self.q, self.vg_at(self.k), self.p_ref, self.q_ref,
                         c[0], c[1], c[2], c[3])

    def step(self) -> StepState:
        """Run control period k and advance to k + 1; the state of k + 1."""
        pend = self._pending
        if pend is not None and self.k >= pend[2]:
            self._pending = None
            self.p_ref, self.q_ref = pend[0], pend[1]
            self.applied.append((self.k, pend[0], pend[1]))
        vg = self.vg_at(self.k)
        d = vg * vg
        u = self.law(self.p, self.q, self.p_ref, self.q_ref, d)
        self._cmd_from = (self.p, self.q, self.p_ref, self.q_ref)
        if self.delay:
            acting, self._u_prev = self._u_prev, u
        else:
            acting = u
        u_mag = math.hypot(acting[0], acting[1]) / vg
        if not self.limits[0] <= u_mag <= self.limits[1]:
            self.violation_count += 1
        self.truth.append(u_mag, vg, self.p_ref, self.q_ref, self.p, self.q)
        self.p, self.q = self.plant.step(self.p, self.q, acting[0], acting[1], d)
        self.k += 1
        return self.state()
