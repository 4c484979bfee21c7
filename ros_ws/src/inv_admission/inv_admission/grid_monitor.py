"""Grid monitor (ROS-free): is the grid keeping the envelope the certificates assumed?

The operator declares a rate bound ``rate`` (V/s) and a measurement error ``e``
(V); certificates are then proved for V_G inside a band around the
measurement they start from (:class:`inv_certificate.GridEnvelope`). The
assumption is the operator's to declare and the suite's to watch. Every
measurement is checked

* against the declared rate: between two consecutive measurements ``dt``
  apart, a violation is ``|dV| > rate dt + 2 e`` (each of the two measurements
  may be off by ``e``), plus :data:`TOL` (1e-9 V) of rounding;
* against the envelope of each certificate still in its transient (until its
  band covers the whole box): at step ``s`` the band is
  ``|V - vg_measured| <= e + rate (s - measured_step) ts`` (the certificate's
  own ``measurement_error`` includes the noise it was built with); a
  measurement outside it (by more than the measurement's own error ``e`` and
  :data:`TOL`) breaks that certificate's assumption: it is flagged.

State: ``ERROR`` at a step with a violation, ``WARN`` while recovering (no
violation for less than ``recovery_s``), ``OK`` otherwise; new admissions are
refused while it is not ``OK`` (:meth:`GridMonitor.blocked`). With
``rate = inf`` nothing can break (always OK).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from inv_certificate.envelope import GridEnvelope

__all__ = ['OK', 'WARN', 'ERROR', 'TOL', 'GridStatus', 'GridMonitor', 'validate_monitor']

OK, WARN, ERROR = 0, 1, 2
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR'}
#: Rounding allowance of every check (V).
TOL = 1e-9


@dataclass
class GridStatus:
    """The monitor's state after a measurement."""

    level: int = OK
    message: str = 'grid within its declared envelope'
    observed_rate: float = 0.0        # |dV|/dt between the last two measurements, V/s
    max_rate: float = 0.0             # largest observed so far, V/s
    violations: int = 0               # measurements that broke the rate or an envelope
    last_violation_step: int | None = None
    tracked: int = 0                  # certificates still in their transient
    flagged: list = field(default_factory=list)   # certificate ids whose envelope broke


def validate_monitor(rate, measurement_error, recovery_s) -> list[str]:
    errs = []
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or math.isnan(rate) \
            or rate <= 0:
        errs.append(f'grid.rate must be > 0 V/s (.inf: no bound), got {rate!r}')
    if not isinstance(measurement_error, (int, float)) or isinstance(measurement_error, bool) \
            or not math.isfinite(measurement_error) or measurement_error < 0:
        errs.append(f'grid.measurement_error must be a finite voltage >= 0 V, got '
                    f'{measurement_error!r}')
    if not isinstance(recovery_s, (int, float)) or isinstance(recovery_s, bool) \
            or not math.isfinite(recovery_s) or recovery_s < 0:
        errs.append(f'grid.recovery must be a finite time >= 0 s, got {recovery_s!r}')
    return errs


class GridMonitor:
    """Watch V_G measurements against the declared rate and the certificates' envelopes.

    Parameters
    ----------
    params : PlantParams
    ts : float
        Step (s).
    rate : float
        Declared rate bound (V/s); inf: nothing is checked.
    measurement_error : float
        Error bound of one measurement (V), ``e`` of the rules above.
    recovery_s : float
        Time (s) the grid must stay within its envelope before admissions resume.
    """

    def __init__(self, params, ts: float, rate: float = math.inf,
                 measurement_error: float = 0.0, recovery_s: float = 0.5) -> None:
        errs = validate_monitor(rate, measurement_error, recovery_s)
        if errs:
            raise ValueError('; '.join(errs))
        self.params, self.ts = params, float(ts)
        self.rate, self.e, self.recovery_s = float(rate), float(measurement_error), \
            float(recovery_s)
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new simulator run)."""
        self.status = GridStatus()
        self._prev = None                 # (step, vg)
        self._tracked = {}                # cert id -> (envelope, measured step, box step)

    @property
    def active(self) -> bool:
        return not math.isinf(self.rate)

    def track(self, cert_id: str, envelope: GridEnvelope, start_step: int) -> None:
        """Watch ``envelope`` (its command step 0 is ``start_step``) until its band is the box."""
        if envelope is None or envelope.is_box:
            return
        measured = int(start_step) - envelope.steps_since_measurement
        box = int(start_step) + envelope.box_step(self.params, self.ts)
        self._tracked[str(cert_id)] = (envelope, measured, box)
        self.status.tracked = len(self._tracked)

    def observe(self, step: int, vg: float) -> GridStatus:
        """Check one measurement (steps in increasing order); returns the status."""
        st = self.status
        broke = []
        if self._prev is not None and step > self._prev[0]:
            dt = (step - self._prev[0]) * self.ts
            dv = abs(vg - self._prev[1])
            st.observed_rate = dv / dt
            st.max_rate = max(st.max_rate, st.observed_rate)
            if self.active and dv > self.rate * dt + 2.0 * self.e + TOL:
                broke.append(f'V_G moved {dv:.4g} V in {dt * 1e3:.4g} ms ({st.observed_rate:.4g} '
                             f'V/s), more than the declared {self.rate:g} V/s (+ 2 x '
                             f'{self.e:g} V measurement error)')
        if self._prev is None or step >= self._prev[0]:
            self._prev = (int(step), float(vg))
        newly = []
        for cid, (env, measured, box) in list(self._tracked.items()):
            if step >= box:
                del self._tracked[cid]
                continue
            hw = env.measurement_error + env.rate * ((step - measured) * self.ts)
            if abs(vg - env.vg_measured) > hw + self.e + TOL:
                newly.append(cid)
                del self._tracked[cid]
                if cid not in st.flagged:
                    st.flagged.append(cid)
        if newly:
            broke.append(f'V_G = {vg:.4f} V left the envelope of certificate(s) '
                         f'{", ".join(newly)}')
        st.tracked = len(self._tracked)
        if broke:
            st.violations += 1
            st.last_violation_step = int(step)
            st.level = ERROR
            st.message = f'grid breaks its declared envelope at step {step}: ' + '; '.join(broke)
        elif st.last_violation_step is not None and \
                (step - st.last_violation_step) * self.ts < self.recovery_s:
            st.level = WARN
            st.message = (f'grid within its envelope since step {st.last_violation_step + 1}, '
                          f'recovering ({self.recovery_s:g} s needed)')
        else:
            st.level = OK
            st.message = 'grid within its declared envelope' if self.active else \
                'no rate bound declared (grid.rate = inf): certificates assume the whole box'
        return st

    def blocked(self) -> str | None:
        """Why new admissions are refused now, or None."""
        st = self.status
        if st.level == OK:
            return None
        return (f'the grid broke its declared envelope (rate {self.rate:g} V/s, measurement '
                f'error {self.e:g} V) at step {st.last_violation_step}; admissions resume '
                f'after {self.recovery_s:g} s within it ({st.message})')
