"""The model in force of a loop (a leaf module): what a setpoint is re-verified against.

:class:`LoopModel` is immutable: the plant parameters, the gain K in force, the control
period, the certificate mode that proves the running loop, and the declared assumptions
(grid envelope: rate and measurement error of V_G; per-step sensor-noise bounds). A gain
change makes a new model (:meth:`LoopModel.with_gain`), so a reader on another thread (the
proofs computed ahead of time) always sees one consistent model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from inv_core import PlantParams, as_gain, check_gain, closed_loop_matrix
from inv_certificate import LOOP_MODES, CertificateError, GridEnvelope, SensorNoise

__all__ = ['LoopModel', 'sensor_noise']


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
    """

    params: PlantParams
    gain: np.ndarray
    ts: float
    grid_rate: float = math.inf
    grid_error: float = 0.0
    noise: SensorNoise = SensorNoise()
    mode: str = 'sampled'

    @classmethod
    def build(cls, params: PlantParams, gain, ts: float, *, grid_rate: float = math.inf,
              grid_measurement_error: float = 0.0, noise=(0.0, 0.0, 0.0),
              mode: str = 'sampled') -> 'LoopModel':
        """A checked model.

        Raises
        ------
        ValueError
            With the reason: a gain or period that does not stabilise the sampled loop
            (:func:`inv_core.check_gain`), a bad grid envelope or noise bound
            (:func:`sensor_noise`), a mode that does not prove the running loop.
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
        return cls(params, as_gain(gain), float(ts), float(grid_rate),
                   float(grid_measurement_error), n, mode)

    def with_gain(self, gain) -> 'LoopModel':
        """The same model under another K (checked by the caller: :func:`check_gain`)."""
        return replace(self, gain=as_gain(gain))

    @property
    def flat_gain(self) -> tuple:
        """K row-major as 4 floats (as a certificate and a Setpoint carry it)."""
        return tuple(float(v) for v in self.gain.ravel())

    def key(self) -> tuple:
        """What a proof depends on besides the setpoint: K, ts, plant and assumptions."""
        return (self.flat_gain, float(self.ts), self.params, float(self.grid_rate),
                float(self.grid_error), self.noise.as_tuple())

    def assumptions(self, vg: float) -> dict:
        """``envelope``/``noise``/``x0_box`` of a re-verification from a loop's own
        measurement at the switch (V_G ``vg``, V)."""
        out = {}
        if not math.isinf(self.grid_rate):
            out['envelope'] = GridEnvelope(float(vg), self.grid_rate, 0,
                                           self.grid_error + self.noise.vg)
        if not self.noise.is_zero:
            out['noise'] = self.noise
            out['x0_box'] = (self.noise.p, self.noise.q)
        return out

    def predict(self, x, ref, steps: int) -> np.ndarray:
        """The state ``steps`` commands after ``x`` under the reference ``ref`` held (exact:
        the error dynamics do not depend on V_G)."""
        m = closed_loop_matrix(self.params, self.gain, self.ts)
        r = np.asarray(ref, dtype=float)
        return r + np.linalg.matrix_power(m, int(steps)) @ (np.asarray(x, float) - r)
