"""Input checks shared by every public entry point of the cores (the one place).

A number accepted by a public function of ``inv_core``, ``inv_certificate``, the
admission core or the controller core is one of ``int``, ``float``,
``numpy.integer`` or ``numpy.floating``. Refused, with a one-line reason naming the
argument: ``bool`` (and ``numpy.bool_``), ``complex``, ``str`` (also ``'nan'``),
``None``, ``decimal.Decimal``, ``fractions.Fraction`` and every other type, integers
beyond the float range (``10**400``), and non-finite values where a finite one is
needed. Subnormal floats (``5e-324``) are ordinary tiny numbers.

A step or count (``steps``, ``max_steps``, a segment's start step,
``fallback_steps``) is an ``int`` or ``numpy.integer``, or a float with an integral
value (``3.0`` is 3: exact, and YAML or JSON writers emit it); a non-integral float
(``2.7``) is refused, never truncated. Every count is capped (:data:`MAX_STEPS`).

Each check raises ``error`` (default ``ValueError``; the certificate passes its
``CertificateError``, a ``ValueError`` subclass) and never any other exception.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ['MAX_STEPS', 'is_real', 'is_finite_real', 'real', 'integer', 'real_array', 'pairs',
           'instance', 'show']

#: Largest step index or step count any public entry point accepts (2^20 steps:
#: 17.5 min at 1 kHz); it is also the certificate walk's step cap.
MAX_STEPS = 1 << 20

_REALS = (int, float, np.integer, np.floating)
_BOOLS = (bool, np.bool_)


def is_real(v) -> bool:
    """True iff ``v`` is an accepted real number type (not bool, complex, str, None...)."""
    return isinstance(v, _REALS) and not isinstance(v, _BOOLS)


def is_finite_real(v) -> bool:
    """True iff ``v`` is an accepted real number, within the float range and finite."""
    if not is_real(v):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def show(v, n: int = 60) -> str:
    """A short description of ``v`` for a refusal (type and value, at most ``n``
    characters of the value; never raises, even for ``10**5000`` whose repr does)."""
    try:
        r = repr(v)
    except Exception:                                   # noqa: BLE001
        r = f'<{type(v).__name__} without a printable value>'
    if isinstance(v, int) and not isinstance(v, bool) and len(r) > n:
        r = f'{r[:12]}... ({len(r)} digits)'
    r = r[:n]
    return r if isinstance(v, (int, float)) and not isinstance(v, bool) else \
        f'{type(v).__name__} {r}'


_show = show


def real(name: str, v, *, error=ValueError, unit: str = '', allow_inf: bool = False,
         lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    """``v`` as a float, or ``error`` with the reason.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    v : object
        The value to check.
    error : type
        Exception raised on refusal (a ``ValueError`` subclass).
    unit : str
        Unit named in messages.
    allow_inf : bool
        Accept ``+-inf`` (NaN is always refused).
    lo, hi : float, optional
        Bounds (``lo <= v <= hi``; ``lo < v`` when ``lo_open``).
    """
    u = f' ({unit})' if unit else ''
    if not is_real(v):
        raise error(f'{name} must be a real number{u}, got {_show(v)}')
    try:
        f = float(v)
    except OverflowError:
        raise error(f'{name} is beyond the float range, got {_show(v)}') from None
    if math.isnan(f) or (math.isinf(f) and not allow_inf):
        raise error(f'{name} must be {"a number (inf allowed)" if allow_inf else "finite"}{u}, '
                    f'got {f!r}')
    if lo is not None and (f <= lo if lo_open else f < lo):
        raise error(f'{name} must be {">" if lo_open else ">="} {lo:g}{u}, got {f!r}')
    if hi is not None and f > hi:
        raise error(f'{name} must be <= {hi:g}{u}, got {f!r}')
    return f


def integer(name: str, v, *, error=ValueError, lo: int = 0, hi: int = MAX_STEPS) -> int:
    """``v`` as an int in ``[lo, hi]``, or ``error`` with the reason.

    Accepts ``int``, ``numpy.integer`` and floats with an integral value; refuses a
    non-integral float (never truncated), bool, NaN, inf and every other type.
    """
    if not is_real(v):
        raise error(f'{name} must be an integer, got {_show(v)}')
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise error(f'{name} must be a finite integer, got {f!r}')
        if not f.is_integer():
            raise error(f'{name} must be an integer, got {f!r} (not truncated: pass a whole '
                        f'number)')
        n = int(f)
    else:
        n = int(v)
    if n < lo or n > hi:
        raise error(f'{name} must be in [{lo}, {hi}], got {_show(v)}')
    return n


def _all_numbers(seq, depth=0) -> bool:
    """Every leaf of a nested list/tuple is an accepted real number."""
    for x in seq:
        if isinstance(x, (list, tuple)):
            if depth > 2 or not _all_numbers(x, depth + 1):
                return False
        elif isinstance(x, np.ndarray):
            if x.dtype.kind not in 'iuf':
                return False
        elif not is_real(x):
            return False
    return True


def real_array(name: str, v, what: str = 'real numbers', *, error=ValueError,
               finite: bool = False) -> np.ndarray:
    """``v`` as a float ndarray (a copy when converted); ``error`` for strings, booleans,
    complex, None, other objects, ragged nesting and integers beyond the float range;
    with ``finite``, also for NaN and inf (otherwise they pass, IEEE semantics)."""
    if isinstance(v, np.ndarray) and v.dtype.kind == 'f':
        a = v.astype(float, copy=False)
    elif is_real(v):
        a = np.asarray(real(name, v, error=error, allow_inf=True) if not isinstance(
            v, (float, np.floating)) else v, dtype=float)
    else:
        if isinstance(v, (str, bytes, bool, np.bool_, dict, set)) or v is None:
            raise error(f'{name} must be {what}, got {_show(v)}')
        if isinstance(v, (list, tuple)) and not _all_numbers(v):
            raise error(f'{name} must be {what} (numbers only, no strings, booleans, complex '
                        f'or None), got {show(v, 80)}')
        try:
            a = np.asarray(v)
        except (TypeError, ValueError, OverflowError):
            raise error(f'{name} must be {what}, got {show(v, 80)}') from None
        if a.dtype.kind == 'O':
            flat = a.ravel().tolist()
            if not all(is_real(x) for x in flat):
                raise error(f'{name} must be {what} (numbers only, no strings, booleans, '
                            f'complex or None), got {show(v, 80)}')
            try:
                a = np.array(flat, dtype=float).reshape(a.shape)
            except (TypeError, ValueError, OverflowError):
                raise error(f'{name} must be {what} (within the float range), '
                            f'got {show(v, 80)}') from None
        elif a.dtype.kind in 'iuf':
            a = a.astype(float)
        else:
            raise error(f'{name} must be {what} (numbers only, no strings, booleans or '
                        f'complex), got dtype {a.dtype}')
    if finite and not np.all(np.isfinite(a)):
        raise error(f'{name} must be finite, got {a.tolist()!r:.80}')
    return a


def pairs(name: str, v, *, error=ValueError) -> np.ndarray:
    """:func:`real_array` of shape (..., 2) (a vector ``[P, Q]`` or ``[u_P, u_Q]``, or a
    stack of them), else ``error``."""
    a = real_array(name, v, 'real numbers of shape (..., 2)', error=error)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise error(f'{name} must have shape (..., 2), got shape {a.shape}')
    return a


def instance(name: str, v, cls):
    """``v`` if it is a ``cls``, else ``TypeError`` naming the argument."""
    if not isinstance(v, cls):
        raise TypeError(f'{name} must be a {cls.__name__}, got {type(v).__name__}')
    return v
