"""The grid model of a certificate (ROS-free): the V_G envelope, the sensor noise and the box
around x0, checked once and turned into the per-step arrays the one walk takes.

Shared by :mod:`inv_certificate.certificate` and the plans (:mod:`inv_certificate.plan_proof`,
:mod:`inv_certificate.plan`), so that a certificate and a plan assume the same grid.
"""

from __future__ import annotations

import numpy as np

from inv_certificate import envelope as _envelope
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import X_MAX, _numeric
from inv_certificate.records import LOOP_MODES

__all__ = []

def _grid_model(envelope, noise, x0_box, mode):
    """Checked (envelope, noise, x0_box, certificate fields); refuses modes that cannot use them.

    A box envelope (``rate = inf``), zero noise and a zero box are the plain
    certificate and are accepted by every mode.
    """
    envelope = _envelope.check_envelope(envelope)
    noise = _envelope.check_noise(noise)
    if x0_box is not None:
        b = _numeric('x0_box', x0_box, 'two half widths (dP W, dQ var)')
        if b.shape != (2,) or not np.all(np.isfinite(b)) or np.any(b < 0) or np.any(b > X_MAX):
            raise CertificateError(f'x0_box must be two finite half widths in [0, {X_MAX:g}] '
                                   f'(W, var), got {x0_box!r:.80}')
        x0_box = (float(b[0]), float(b[1]))
        if x0_box == (0.0, 0.0):
            x0_box = None
    if envelope is not None and envelope.is_box:
        envelope = None
    if noise is not None and noise.is_zero:
        noise = None
    if mode not in LOOP_MODES and (envelope is not None or noise is not None
                                   or x0_box is not None):
        what = ', '.join(n for n, v in (('a grid envelope with a finite rate', envelope),
                                        ('sensor noise', noise), ('a box around x0', x0_box))
                         if v is not None)
        raise CertificateError(f'mode {mode!r} cannot use {what}: only the sampled walk '
                               f'(mode "sampled") bounds the trajectory per step; refused')
    fields_ = dict(envelope=None if envelope is None else envelope.as_tuple(),
                   noise=None if noise is None else noise.as_tuple(), x0_box=x0_box)
    return envelope, noise, x0_box, fields_


def _grid_arrays(grid, ld, params, ts):
    """``(vg_lo, vg_hi, radius)`` for the walk (None where not needed)."""
    envelope, noise, x0_box, _ = grid
    vg_lo, vg_hi = _envelope.band_arrays(envelope, params, ts)
    rad = _envelope.noise_radius(ld, noise, vg_hi, x0_box)
    return vg_lo, vg_hi, rad


def _grid_words(grid, params, ts):
    envelope, noise, x0_box, _ = grid
    parts = []
    if envelope is not None:
        parts.append(f'within the envelope ({envelope.describe(params, ts)})')
    else:
        parts.append(f'in [{params.vg_min:.2f}, {params.vg_max:.2f}] V')
    if noise is not None:
        parts.append(f'with {noise.describe()}')
    if x0_box is not None:
        parts.append(f'from any state within +-({x0_box[0]:g} W, {x0_box[1]:g} var) of x0')
    return ' and '.join(parts)
