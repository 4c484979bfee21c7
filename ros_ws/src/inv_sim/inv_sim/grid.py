"""Grid-voltage profiles V_G(k) for the simulator (ROS-free).

A profile is asked for V_G at consecutive steps k = 0, 1, 2, ... and holds
that value over the step (the ZOH assumption of the certificate). ``hold``
entries (step -> V_G) override the base profile: that is how a certificate's
witness is replayed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ['PLAUSIBLE_FACTOR', 'PROFILES', 'GridProfileConfig', 'GridProfile', 'validate_profile']

PROFILES = ('constant', 'step', 'ramp', 'sine', 'random_walk', 'bang_bang')

#: Grid voltages above this multiple of vg_max are refused as implausible.
PLAUSIBLE_FACTOR = 10.0


@dataclass(frozen=True)
class GridProfileConfig:
    """Profile parameters (volts, steps, hertz).

    kind : one of :data:`PROFILES`
    vg : constant value; the value before the step; ramp start; sine mean; walk start
    vg2 : the value after the step; ramp end (V)
    at_step : step of the step change; ramp start step
    end_step : ramp end step
    amplitude : sine amplitude (V)
    frequency : sine frequency (Hz)
    sigma : random-walk standard deviation per step (V), reflected into [vg_min, vg_max]
    seed : random-walk seed
    period : bang-bang half period (steps), alternating vg_max, vg_min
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
    if cfg.kind == 'ramp' and cfg.end_step <= cfg.at_step:
        errs.append(f'grid.end_step ({cfg.end_step}) must exceed grid.at_step ({cfg.at_step})')
    if cfg.kind == 'bang_bang' and cfg.period < 1:
        errs.append(f'grid.period must be >= 1 step, got {cfg.period}')
    for name, unit in (('amplitude', 'V'), ('frequency', 'Hz'), ('sigma', 'V')):
        v = getattr(cfg, name)
        if isinstance(v, (int, float)) and math.isfinite(v) and v < 0:
            errs.append(f'grid.{name} must be >= 0 {unit}, got {v!r}')
    # V_G may leave [vg_min, vg_max] (that is how faults are simulated), but not by
    # orders of magnitude: such a value is a typo, not a grid.
    cap = PLAUSIBLE_FACTOR * vg_max
    reach = {'vg': cfg.vg, 'vg2': cfg.vg2}
    if cfg.kind == 'sine' and isinstance(cfg.amplitude, (int, float)):
        reach['vg + amplitude'] = cfg.vg + cfg.amplitude
    for name, v in reach.items():
        if isinstance(v, (int, float)) and math.isfinite(v) and v > cap:
            errs.append(f'grid.{name} = {v:g} V is implausible: more than {PLAUSIBLE_FACTOR:g} x '
                        f'vg_max = {cap:g} V (values outside [{vg_min:g}, {vg_max:g}] V are '
                        'allowed, to simulate faults)')
    for item in cfg.hold:
        try:
            k, v = item
            ok = int(k) >= 0 and math.isfinite(float(v)) and float(v) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            errs.append(f'grid.hold entry {item!r} must be (step >= 0, V_G > 0 V)')
        elif float(v) > cap:
            errs.append(f'grid.hold entry {item!r}: V_G = {float(v):g} V is implausible (more '
                        f'than {PLAUSIBLE_FACTOR:g} x vg_max = {cap:g} V)')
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

    def set_hold(self, hold) -> None:
        """Replace the overrides ((step, V_G), ...)."""
        self._hold = {int(k): float(v) for k, v in hold}

    def _random_walk(self, k: int) -> float:
        # Steps are asked in order; a jump forward draws the skipped increments.
        while self._walk_step < k:
            if self._walk_step >= 0:
                v = self._walk + self.cfg.sigma * float(self._rng.standard_normal())
                lo, hi = self.vg_min, self.vg_max
                if hi > lo:
                    span = 2.0 * (hi - lo)
                    v = (v - lo) % span
                    v = lo + (span - v if v > hi - lo else v)
                self._walk = v
            self._walk_step += 1
        return self._walk

    def __call__(self, k: int) -> float:
        """V_G (V) held over step k."""
        if k in self._hold:
            return self._hold[k]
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
        # bang_bang
        return self.vg_max if (k // c.period) % 2 == 0 else self.vg_min
