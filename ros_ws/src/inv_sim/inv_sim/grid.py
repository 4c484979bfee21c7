"""Grid-voltage profiles V_G(k) for the simulator (ROS-free).

A profile is asked for V_G at consecutive steps k = 0, 1, 2, ... and holds
that value over the step (the ZOH assumption of the certificate). ``hold``
entries (step -> V_G) override the base profile: that is how a certificate's
witness is replayed.

Rate bound: with ``rate`` (V/s, default inf) every profile but ``fault`` and the
``hold`` overrides is slew-limited, ``|V_G(k+1) - V_G(k)| <= rate ts``, so a run
honours the grid envelope it declares (the random walk clips its increments;
reflection at the bounds never lengthens a step). ``adversarial`` moves V_G at
``rate`` toward whichever V_G is worst for the command being applied (the
simulator reports each command's offset, :meth:`GridProfile.observe_offset`):
the end point or interior minimiser of U with the smallest margin. ``fault``
holds ``vg`` and jumps to ``vg2`` at ``at_step`` (a step that breaks every
finite rate: the grid monitor must see it).

Sensor noise (:class:`MeasurementNoise`): bounded, seeded errors added to the
published measurement (uniform in the bounds, or adversarial: the V_G error at
``+vg`` and the P/Q errors at the corners, alternating), default off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from inv_core import plausible_grid_band

__all__ = ['PROFILES', 'GridProfileConfig', 'GridProfile', 'validate_profile',
           'MeasurementNoise', 'worst_grid_voltage']

PROFILES = ('constant', 'step', 'ramp', 'sine', 'random_walk', 'bang_bang', 'adversarial',
            'fault', 'feeder')



@dataclass(frozen=True)
class GridProfileConfig:
    """Profile parameters (volts, steps, hertz).

    kind : one of :data:`PROFILES`
    vg : constant value; the value before the step; ramp start; sine mean; walk start;
        feeder: the value until the grid node's first (``feed``)
    vg2 : the value after the step; ramp end (V)
    at_step : step of the step change; ramp start step
    end_step : ramp end step
    amplitude : sine amplitude (V)
    frequency : sine frequency (Hz)
    sigma : random-walk standard deviation per step (V), reflected into [vg_min, vg_max]
    seed : random-walk seed
    period : bang-bang half period (steps), alternating vg_max, vg_min
    rate : slew bound (V/s) of every profile but ``fault``; inf: none
    hold : ((step, V_G), ...) overrides
    """

    kind: str = 'constant'
    vg: float = 110.0
    vg2: float = 110.0
    at_step: int = 0
    end_step: int = 1000
    amplitude: float = 3.0
    frequency: float = 5.0
    sigma: float = 0.05
    seed: int = 0
    period: int = 50
    rate: float = math.inf
    hold: tuple = field(default_factory=tuple)


def validate_profile(cfg: GridProfileConfig, vg_min: float, vg_max: float) -> list[str]:
    """Every problem with ``cfg``, as sentences (empty list: valid)."""
    errs = []
    if cfg.kind not in PROFILES:
        errs.append(f'grid profile {cfg.kind!r} is unknown (one of: {", ".join(PROFILES)})')
    for name in ('vg', 'vg2', 'amplitude', 'frequency', 'sigma'):
        v = getattr(cfg, name)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            errs.append(f'grid.{name} must be a finite number, got {v!r}')
    for name in ('vg', 'vg2'):
        v = getattr(cfg, name)
        if isinstance(v, (int, float)) and math.isfinite(v) and v <= 0:
            errs.append(f'grid.{name} must be positive (V), got {v!r}')
    r = cfg.rate
    if not isinstance(r, (int, float)) or isinstance(r, bool) or math.isnan(r) or r <= 0:
        errs.append(f'grid.rate must be a number > 0 V/s (inf: no bound), got {r!r}')
    if cfg.kind == 'ramp' and cfg.end_step <= cfg.at_step:
        errs.append(f'grid.end_step ({cfg.end_step}) must exceed grid.at_step ({cfg.at_step})')
    if cfg.kind == 'bang_bang' and cfg.period < 1:
        errs.append(f'grid.period must be >= 1 step, got {cfg.period}')
    for name, unit in (('amplitude', 'V'), ('frequency', 'Hz'), ('sigma', 'V')):
        v = getattr(cfg, name)
        if isinstance(v, (int, float)) and math.isfinite(v) and v < 0:
            errs.append(f'grid.{name} must be >= 0 {unit}, got {v!r}')
    # V_G may leave [vg_min, vg_max] (that is how faults are simulated), but not the band in
    # which the controller commands a measurement (inv_core.plausible_grid_band): outside it
    # the loop would stall, waiting for a command that never comes.
    lo, hi = plausible_grid_band(vg_min, vg_max)
    reach = {'vg': cfg.vg, 'vg2': cfg.vg2}
    if cfg.kind == 'sine' and isinstance(cfg.amplitude, (int, float)):
        reach['vg + amplitude'] = cfg.vg + cfg.amplitude
        reach['vg - amplitude'] = cfg.vg - cfg.amplitude
    for name, v in reach.items():
        if isinstance(v, (int, float)) and math.isfinite(v) and v > 0 and not lo <= v <= hi:
            errs.append(f'grid.{name} = {v:g} V is implausible: outside [{lo:g}, {hi:g}] V, '
                        'where the controller commands a measurement (values outside '
                        f'[{vg_min:g}, {vg_max:g}] V are allowed, to simulate faults)')
    for item in cfg.hold:
        try:
            k, v = item
            ok = int(k) >= 0 and math.isfinite(float(v)) and float(v) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            errs.append(f'grid.hold entry {item!r} must be (step >= 0, V_G > 0 V)')
        elif not lo <= float(v) <= hi:
            errs.append(f'grid.hold entry {item!r}: V_G = {float(v):g} V is implausible '
                        f'(outside [{lo:g}, {hi:g}] V, where the controller commands a '
                        'measurement)')
    return errs


class GridProfile:
    """Stateful V_G(k) generator; :meth:`reset` restarts it (same seed, same values)."""

    def __init__(self, cfg: GridProfileConfig, vg_min: float, vg_max: float,
                 ts: float) -> None:
        errs = validate_profile(cfg, vg_min, vg_max)
        if errs:
            raise ValueError('; '.join(errs))
        self.cfg = cfg
        self.vg_min, self.vg_max, self.ts = float(vg_min), float(vg_max), float(ts)
        self._hold = {int(k): float(v) for k, v in cfg.hold}
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.cfg.seed)
        self._walk = float(self.cfg.vg)
        self._walk_step = -1
        self._last = None             # (step, V_G) last value returned by the base profile
        self._offset = None           # offset (V^2) of the last command applied
        self.limits = None            # (u_min, u_max) for the adversarial profile
        self._fed = {}                # feeder: step -> V_G given by the grid node

    def feed(self, k: int, vg: float) -> None:
        """Feeder profile: the grid node's V_G (V) for step ``k`` (and after, until the next)."""
        self._fed[int(k)] = float(vg)

    def fed(self, k: int) -> bool:
        """Feeder profile: whether the grid node's V_G for step ``k`` arrived."""
        return int(k) in self._fed

    def observe_offset(self, w1: float, w2: float) -> None:
        """The offset ``u - [V_G^2, 0]`` (V^2) of the command just applied (adversarial)."""
        self._offset = (float(w1), float(w2))

    def set_hold(self, hold) -> None:
        """Replace the overrides ((step, V_G), ...)."""
        self._hold = {int(k): float(v) for k, v in hold}

    def __call__(self, k: int) -> float:
        """V_G (V) held over step k."""
        if k in self._hold:
            return self._hold[k]
        c = self.cfg
        if c.kind == 'fault':
            v = c.vg if k < c.at_step else c.vg2
            self._last = (k, v)
            return v
        if c.kind == 'adversarial':
            target = self._adversarial_target()
        else:
            target = self._base(k)
        if self._last is not None and k == self._last[0]:
            return self._last[1]
        if self._last is None or math.isinf(c.rate) or k < self._last[0]:
            v = target
        else:
            dv = c.rate * self.ts * (k - self._last[0])
            v = min(max(target, self._last[1] - dv), self._last[1] + dv)
        self._last = (k, v)
        return v

    def _adversarial_target(self) -> float:
        c = self.cfg
        if self._last is None:
            return c.vg
        if self._offset is None:
            return self._last[1]
        lim = self.limits or (104.5, 115.5)
        return worst_grid_voltage(self._offset, self.vg_min, self.vg_max, lim[0], lim[1])

    def _random_walk(self, k: int) -> float:
        # Steps are asked in order; a jump forward draws the skipped increments.
        while self._walk_step < k:
            if self._walk_step >= 0:
                inc = self.cfg.sigma * float(self._rng.standard_normal())
                lim = self.cfg.rate * self.ts
                inc = min(max(inc, -lim), lim)          # honour the declared rate
                v = self._walk + inc
                lo, hi = self.vg_min, self.vg_max
                if hi > lo:
                    span = 2.0 * (hi - lo)
                    v = (v - lo) % span
                    v = lo + (span - v if v > hi - lo else v)
                self._walk = v
            self._walk_step += 1
        return self._walk

    def _base(self, k: int) -> float:
        c = self.cfg
        if c.kind == 'constant':
            return c.vg
        if c.kind == 'step':
            return c.vg if k < c.at_step else c.vg2
        if c.kind == 'ramp':
            if k <= c.at_step:
                return c.vg
            if k >= c.end_step:
                return c.vg2
            return c.vg + (c.vg2 - c.vg) * (k - c.at_step) / (c.end_step - c.at_step)
        if c.kind == 'sine':
            return c.vg + c.amplitude * math.sin(2.0 * math.pi * c.frequency * k * self.ts)
        if c.kind == 'random_walk':
            return self._random_walk(k)
        if c.kind == 'feeder':
            known = [s for s in self._fed if s <= k]
            if not known:
                return c.vg
            last = max(known)
            for s in [s for s in self._fed if s < last]:
                del self._fed[s]
            return self._fed[last]
        # bang_bang
        return self.vg_max if (k // c.period) % 2 == 0 else self.vg_min


def _u(w1, w2, vg):
    d = vg * vg
    return math.hypot(w1 + d, w2) / vg


def worst_grid_voltage(offset, vg_min: float, vg_max: float, u_min: float, u_max: float) -> float:
    """The V_G (V) in ``[vg_min, vg_max]`` that leaves the command with offset ``offset`` (V^2)
    the smallest margin: an end point (largest U) or the interior minimiser of U."""
    w1, w2 = offset
    d_star = min(max(math.hypot(w1, w2), vg_min * vg_min), vg_max * vg_max)
    best, best_m = vg_max, math.inf
    for vg in (vg_min, vg_max, math.sqrt(d_star)):
        u = _u(w1, w2, vg)
        m = min(u_max - u, u - u_min)
        if m < best_m:
            best, best_m = vg, m
    return best


class MeasurementNoise:
    """Bounded, seeded measurement errors (P W, Q var, V_G V) for the published measurement.

    ``adversarial``: V_G error at ``+vg`` (raises the controller's feedforward, hence U),
    P/Q errors at the corners of their box, alternating each step; otherwise uniform in
    the bounds. All zero: off.
    """

    def __init__(self, p: float = 0.0, q: float = 0.0, vg: float = 0.0, seed: int = 0,
                 adversarial: bool = False) -> None:
        for name, v in (('p', p), ('q', q), ('vg', vg)):
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f'noise.{name} must be a finite bound >= 0, got {v!r}')
        self.p, self.q, self.vg = float(p), float(q), float(vg)
        self.seed, self.adversarial = int(seed), bool(adversarial)
        self.reset()

    @property
    def off(self) -> bool:
        return self.p == 0.0 and self.q == 0.0 and self.vg == 0.0

    def reset(self) -> None:
        """Nothing to restart: the error of step k depends on (seed, k) only."""

    def __call__(self, k: int) -> tuple[float, float, float]:
        """Errors ``(n_p, n_q, n_vg)`` added to the measurement of step k (the same for
        every republication of that step's measurement)."""
        if self.off:
            return 0.0, 0.0, 0.0
        if self.adversarial:
            s = 1.0 if k % 2 == 0 else -1.0
            return s * self.p, -s * self.q, self.vg
        a = np.random.default_rng((self.seed, int(k))).uniform(-1.0, 1.0, 3)
        return float(a[0]) * self.p, float(a[1]) * self.q, float(a[2]) * self.vg
