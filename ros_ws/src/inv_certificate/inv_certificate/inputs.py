"""The certificate's input checks (ROS-free): every public entry point of the package
refuses bad input through these, with a one-line CertificateError naming the cause.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from inv_core import PlantParams, checks

from inv_certificate._loop import EPS
from inv_certificate.errors import CertificateError
from inv_certificate.records import LOOP_MODES
from inv_certificate.uncertainty import PlantUncertainty

_F64 = np.dtype(np.float64)

__all__ = ['X_MAX', 'K_MAX', 'TS_MIN', 'TS_MAX', 'MARGIN_MIN', 'MARGIN_MAX', 'MASK_MAX',
           'DELAYS']


#: Largest |P|, |Q| (W, var) of a setpoint or state the certificate accepts.
X_MAX = 1e9
#: Largest |K_ij| (V^2 per W) of a gain the certificate accepts.
K_MAX = 1e6
#: Accepted sample periods (s).
TS_MIN, TS_MAX = 1e-6, 1.0
#: Accepted decision margins (V): down to the 1e-9 V of certificates recorded before the
#: margin was (:data:`LEGACY_EPS`), up to a volt.
MARGIN_MIN, MARGIN_MAX = 1e-12, 1.0
#: Largest number of setpoints ``achievable_mask`` takes in one call.
MASK_MAX = 1 << 20
#: Accepted computation delays (periods).
DELAYS = (0, 1)


def _check_params(params):
    if not isinstance(params, PlantParams):
        raise CertificateError(f'params must be an inv_core.PlantParams, got {type(params).__name__}')


def _check_solver(solver, mode):
    if solver is not None and not isinstance(solver, str):
        raise CertificateError(f'solver must be a name (str) or None, got {type(solver).__name__}')
    if solver is not None and mode != 'paper':
        raise CertificateError(f'solver= only applies to mode "paper", not {mode!r}')


def _is_number(v) -> bool:
    return checks.is_real(v)


def _check_ts(ts):
    return checks.real('sample period ts', ts, error=CertificateError, unit='s', lo=TS_MIN,
                       hi=TS_MAX)


def _check_margin(margin):
    if margin is None:
        return EPS
    return checks.real('margin', margin, error=CertificateError, unit='V', lo=MARGIN_MIN,
                       hi=MARGIN_MAX)


def _numeric(name, v, what):
    """``v`` as a float array; strings, booleans, complex, None and ragged input refused
    (:func:`inv_core.checks.real_array`)."""
    return checks.real_array(name, v, what, error=CertificateError)


def _plain_floats(v, n):
    """``v`` as n Python floats when it is a tuple/list of exactly n finite floats (the hot
    path: no numpy round trip), else None (then the general checks below decide)."""
    if type(v) in (tuple, list) and len(v) == n and all(type(x) is float for x in v):
        if all(math.isfinite(x) for x in v):
            return v
    return None


def _plain_array(v, shape):
    """``v`` as Python floats when it is a float64 ndarray of ``shape`` (the other hot path:
    callers that hold arrays), else None (then the general checks decide)."""
    if v.__class__ is np.ndarray and v.dtype is _F64 and v.shape == shape:
        return v.ravel().tolist()
    return None


def _vector(name, v, unit='W, var'):
    f = _plain_floats(v, 2)
    if f is None:
        f = _plain_array(v, (2,))
    if f is not None and abs(f[0]) <= X_MAX and abs(f[1]) <= X_MAX:    # NaN, inf fail
        return np.array(f)
    a = _numeric(name, v, f'2 numbers [P, Q] ({unit})')
    if a.shape != (2,):
        raise CertificateError(f'{name} must have shape (2,) = [P, Q] ({unit}), got shape {a.shape}')
    if not (math.isfinite(a[0]) and math.isfinite(a[1])):
        raise CertificateError(f'{name} must be finite, got {a.tolist()}')
    if abs(a[0]) > X_MAX or abs(a[1]) > X_MAX:
        raise CertificateError(f'{name} = {a.tolist()} is out of range: |P|, |Q| must be '
                               f'<= {X_MAX:g} ({unit})')
    return a


def _gain(gain):
    flat = None
    if type(gain) in (tuple, list) and len(gain) == 2:
        rows = [_plain_floats(r, 2) for r in gain]
        if rows[0] is not None and rows[1] is not None:
            flat = (*rows[0], *rows[1])
    elif type(gain) in (tuple, list):
        flat = _plain_floats(gain, 4)
    else:
        flat = _plain_array(gain, (2, 2)) or _plain_array(gain, (4,))
        if flat is not None and not all(x - x == 0.0 for x in flat):   # NaN or inf
            flat = None
    if flat is not None and max(abs(x) for x in flat) <= K_MAX:
        return np.array(flat).reshape(2, 2), tuple(flat)
    k = _numeric('gain K', gain, 'a 2x2 matrix (or 4 numbers row-major, V^2 per W)')
    if k.shape == (4,):
        k = k.reshape(2, 2)
    if k.shape != (2, 2):
        raise CertificateError(f'gain K must be 2x2 (or 4 numbers row-major), got shape {k.shape}')
    if not np.all(np.isfinite(k)):
        raise CertificateError(f'gain K must be finite, got {k.tolist()}')
    if np.max(np.abs(k)) > K_MAX:
        raise CertificateError(f'gain K={k.tolist()} is out of range: |K_ij| must be <= {K_MAX:g} '
                               f'V^2 per W')
    return k, tuple(k.ravel().tolist())


def _guarded(fn):
    """Last resort: anything but a CertificateError becomes one (never a traceback)."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CertificateError:
            raise
        except (KeyboardInterrupt, SystemExit, GeneratorExit):
            raise
        except BaseException as exc:          # noqa: BLE001 (e.g. a solver panic)
            raise CertificateError(f'the certificate could not be computed for this input '
                                   f'({type(exc).__name__}: {exc}); refused') from None
    return run


def _check_model(uncertainty, delay, mode, envelope, noise, x0_box, params):
    """The plant model proved: ``(uncertainty or None, delay)``, or a refusal.

    ``uncertainty=None`` and ``delay=0`` are the nominal model (the walk without them). A
    box needs mode sampled; a delay of one period needs a V_G envelope with a finite rate (in
    the box model V_G may cross its whole range within a period: at rest the delayed command
    gives ``U = vg_max^2 / vg_min``). Every combination with sensor noise and a box around x0
    is proved, by ``certify``, the mask and the plans alike (``noise`` and ``x0_box`` are
    checked by the grid model, :func:`inv_certificate._grid._grid_model`).
    """
    if uncertainty is not None and not isinstance(uncertainty, PlantUncertainty):
        raise CertificateError(f'uncertainty must be an inv_certificate.PlantUncertainty or None, '
                               f'got {type(uncertainty).__name__}')
    delay = checks.integer('delay (periods of computation delay)', delay, error=CertificateError,
                           lo=min(DELAYS), hi=max(DELAYS))
    if uncertainty is None and delay == 0:
        return None, 0
    if mode not in LOOP_MODES:
        raise CertificateError(f'mode {mode!r} cannot prove an uncertain plant or a delay: only the '
                               f'sampled walk (mode "sampled") models the loop the nodes run; refused')
    if delay == 1:
        is_box = envelope is None or getattr(envelope, 'is_box', False)
        if is_box:
            at_rest = params.vg_max ** 2 / params.vg_min
            raise CertificateError(
                f'delay=1 needs a bound on the rate of V_G: in the box model V_G may cross '
                f'[{params.vg_min:.2f}, {params.vg_max:.2f}] V within a period, and the delayed '
                f'command then gives U = vg_max^2 / vg_min = {at_rest:.1f} V at rest (limits '
                f'[{params.u_min:.2f}, {params.u_max:.2f}] V); give an envelope with a finite '
                f'rate; refused')
        return uncertainty, 1
    return uncertainty, delay
