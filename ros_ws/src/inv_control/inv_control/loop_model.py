"""The model in force of a loop (a leaf module): what a setpoint is re-verified against.

:class:`LoopModel` is immutable: the plant parameters, the gain K in force, the control
period, the certificate mode that proves the running loop, and the declared assumptions
(grid envelope: rate and measurement error of V_G; per-step sensor-noise bounds) and the
model of the true plant the loop runs on (the box of R, L and omega around the nominal
``params``, :class:`inv_certificate.PlantUncertainty`; the computation delay). A gain
change makes a new model (:meth:`LoopModel.with_gain`), so a reader on another thread (the
proofs computed ahead of time) always sees one consistent model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from inv_core import (DELAYS, PlantParams, as_gain, check_gain, closed_loop_matrix,
                      feedforward_offset)
from inv_core.model_params import describe_model
from inv_certificate import (LOOP_MODES, CertificateError, GridEnvelope, PlantUncertainty,
                             SensorNoise)

__all__ = ['LoopModel', 'sensor_noise']


def _box(uncertainty):
    """The box tuple of a PlantUncertainty, of its tuple, or None; ValueError naming the
    problem for anything else."""
    if uncertainty is None:
        return None
    if isinstance(uncertainty, PlantUncertainty):
        return uncertainty.as_tuple()
    try:
        return PlantUncertainty(*tuple(uncertainty)).as_tuple()
    except (TypeError, ValueError) as exc:
        raise ValueError(f'plant.uncertainty: {exc}') from None


def sensor_noise(noise=(0.0, 0.0, 0.0), grid_rate: float = math.inf,
                 grid_measurement_error: float = 0.0) -> SensorNoise:
    """The :class:`SensorNoise` of ``noise`` (P W, Q var, V_G V) after checking it and the
    grid envelope's rate (V/s, inf: the box) and V_G measurement error (V).

    Raises ValueError ``'grid envelope / noise: ...'`` naming what is wrong.
    """
    try:
        out = SensorNoise(*tuple(noise))
        GridEnvelope(110.0, grid_rate, 0, grid_measurement_error)
    except (CertificateError, TypeError) as exc:
        raise ValueError(f'grid envelope / noise: {exc}') from None
    return out


@dataclass(frozen=True, eq=False)
class LoopModel:
    """The model a setpoint is re-verified against (build it with :meth:`build`).

    params : PlantParams
    gain : (2, 2) ndarray, V^2/W (K in force)
    ts : control period, s
    grid_rate : declared bound on abs(dV_G/dt), V/s (inf: the box)
    grid_error : error bound of one V_G measurement, V
    noise : per-step measurement-error bounds (P, Q, V_G)
    mode : the certificate mode of a re-verification (one of ``LOOP_MODES``)
    uncertainty : the box of the true plant, ``((r_lo, r_hi), (l_lo, l_hi), omega band or
        None)`` (:meth:`PlantUncertainty.as_tuple`); None: the nominal ``params`` exactly
    delay : periods of computation delay (one of :data:`inv_core.DELAYS`)
    """

    params: PlantParams
    gain: np.ndarray
    ts: float
    grid_rate: float = math.inf
    grid_error: float = 0.0
    noise: SensorNoise = SensorNoise()
    mode: str = 'sampled'
    uncertainty: tuple | None = None
    delay: int = 0

    @classmethod
    def build(cls, params: PlantParams, gain, ts: float, *, grid_rate: float = math.inf,
              grid_measurement_error: float = 0.0, noise=(0.0, 0.0, 0.0),
              mode: str = 'sampled', uncertainty=None, delay: int = 0) -> 'LoopModel':
        """A checked model.

        Raises
        ------
        ValueError
            With the reason: a gain or period that does not stabilise the sampled loop
            (:func:`inv_core.check_gain`), a bad grid envelope or noise bound
            (:func:`sensor_noise`), a mode that does not prove the running loop, a plant box
            that is not one (:class:`PlantUncertainty`'s reason) or a delay not in
            :data:`inv_core.DELAYS`, and the combination no certificate proves:
            ``delay = 1`` without a finite ``grid_rate`` (V_G could cross its whole range
            within a period).
        TypeError
            If ``params`` is not a :class:`~inv_core.PlantParams`.
        """
        n = sensor_noise(noise.as_tuple() if isinstance(noise, SensorNoise) else noise,
                         grid_rate, grid_measurement_error)
        reason = check_gain(params, gain, ts)
        if reason:
            raise ValueError(reason)
        if not isinstance(mode, str) or mode not in LOOP_MODES:
            raise ValueError(f'mode {mode!r} does not prove the running loop; one of '
                             f'{list(LOOP_MODES)}')
        box = _box(uncertainty)
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) \
                or int(delay) not in DELAYS:
            raise ValueError(f'control.delay must be one of {list(DELAYS)} periods, got '
                             f'{delay!r:.40}')
        delay = int(delay)
        if delay and math.isinf(float(grid_rate)):
            raise ValueError('control.delay = 1 needs a finite grid.rate: with the whole '
                             'command delayed the plant sees the V_G change between two '
                             'samples, unbounded in the box model (at rest U = vg_max^2 / '
                             f'vg_min = {params.vg_max ** 2 / params.vg_min:.1f} V)')
        return cls(params, as_gain(gain), float(ts), float(grid_rate),
                   float(grid_measurement_error), n, mode, box, delay)

    def with_gain(self, gain) -> 'LoopModel':
        """The same model under another K (checked by the caller: :func:`check_gain`)."""
        return replace(self, gain=as_gain(gain))

    @property
    def flat_gain(self) -> tuple:
        """K row-major as 4 floats (as a certificate and a Setpoint carry it)."""
        return tuple(float(v) for v in self.gain.ravel())

    def key(self) -> tuple:
        """What a proof depends on besides the setpoint: K, ts, plant, model and assumptions."""
        return (self.flat_gain, float(self.ts), self.params, float(self.grid_rate),
                float(self.grid_error), self.noise.as_tuple(), self.uncertainty, self.delay)

    @property
    def is_nominal(self) -> bool:
        """True for the nominal plant exactly, without delay (the predictions are exact)."""
        return self.uncertainty is None and not self.delay

    def model_words(self) -> str:
        """The plant model in words (``'nominal plant, no delay'``, the box, the delay)."""
        return describe_model(self.uncertainty, self.delay)

    def model_kw(self) -> dict:
        """``uncertainty``/``delay`` keyword arguments of a certificate under this model
        (empty for the nominal plant without delay: the nominal proof, bit-identical)."""
        out = {}
        if self.uncertainty is not None:
            out['uncertainty'] = PlantUncertainty(*self.uncertainty)
        if self.delay:
            out['delay'] = self.delay
        return out

    def assumptions(self, vg: float, x=None, held=None) -> dict:
        """``envelope``/``noise``/``x0_box`` of a re-verification from a loop's own
        measurement at the switch (V_G ``vg``, V).

        ``x``, ``held``: with one period of delay, the measured state and the state the
        command in force holds (``w_inf(held)`` is its offset; :meth:`held_state`): the
        delayed certificate takes the command in force as the one holding a state of its
        ``x0_box`` around ``x``, so the box covers ``held - x`` too (and the noise bounds).
        None: the command in force taken as the one holding ``x`` (the loop at rest there)."""
        out = {}
        if not math.isinf(self.grid_rate):
            out['envelope'] = GridEnvelope(float(vg), self.grid_rate, 0,
                                           self.grid_error + self.noise.vg)
        if not self.noise.is_zero:
            out['noise'] = self.noise
            out['x0_box'] = (self.noise.p, self.noise.q)
        if self.delay and held is not None and x is not None:
            d = np.abs(np.asarray(held, dtype=float) - np.asarray(x, dtype=float))
            if np.all(np.isfinite(d)) and np.any(d > 0.0):
                p0, q0 = out.get('x0_box', (0.0, 0.0))
                out['x0_box'] = (float(p0 + d[0]) * (1.0 + 1e-9),
                                 float(q0 + d[1]) * (1.0 + 1e-9))
        return out

    def held_state(self, offset) -> tuple | None:
        """The state whose holding command has the offset ``offset`` (V^2: a command less
        ``[d, 0]``, ``d`` the V_G^2 it fed forward): ``w_inf(h) = -B^-1 A h`` is linear and
        invertible, so every command in force holds one state (W, var); None for no offset."""
        if offset is None:
            return None
        w = feedforward_offset(self.params, np.eye(2)).T
        h = np.linalg.solve(w, np.asarray(offset, dtype=float))
        return (float(h[0]), float(h[1]))

    def predict(self, x, ref, steps: int) -> np.ndarray:
        """The state ``steps`` commands after ``x`` under the reference ``ref`` held (exact
        for the nominal plant without delay: the error dynamics do not depend on V_G; under
        a box or a delay it is the nominal plant's, a point of the set the state can be in:
        what applies is re-proved from the measured state)."""
        m = closed_loop_matrix(self.params, self.gain, self.ts)
        r = np.asarray(ref, dtype=float)
        return r + np.linalg.matrix_power(m, int(steps)) @ (np.asarray(x, float) - r)
