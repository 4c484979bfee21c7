"""The model a certificate proves, as node parameters (plain data, no ROS).

Three nodes certify or re-verify setpoints (admission, controller, dispatcher); each declares
:data:`MODEL_PARAM_SPECS` beside :data:`inv_core.PLANT_PARAM_SPECS` and reads them with
:func:`loop_model_from`:

* ``plant.uncertainty.r_lo``, ``r_hi`` (ohm), ``l_lo``, ``l_hi`` (H), ``omega_lo``,
  ``omega_hi`` (rad/s): the box the *true* plant's constant R, L (and grid frequency) lie
  in; the controller's law keeps computing with the nominal ``plant.*``. A bound left at
  0 is the nominal value (``r_lo = 0``: R's lower bound is ``plant.r``); all six at 0 is
  the nominal plant exactly (no box: today's certificate, bit-identical); both omega bounds
  at 0 is the nominal omega (no band).
* ``control.delay``: periods of computation delay of the loop (0: the command computed
  from the measurement of step k acts over step k; 1: over step k + 1, as a DSP that
  updates its PWM one period after sampling).

The box is returned as ``((r_lo, r_hi), (l_lo, l_hi), omega band or None)``, the tuple
``inv_certificate.PlantUncertainty.as_tuple`` and ``Certificate.uncertainty`` use
(``PlantUncertainty(*box)`` builds it), so a certificate's model and the model in force
compare as tuples.
"""

from __future__ import annotations

import math

from inv_core import checks
from inv_core.params import PlantParams
from inv_core.paramspec import ParamSpec

__all__ = ['MODEL_PARAM_SPECS', 'DELAYS', 'loop_model_from', 'model_box', 'describe_model']

#: The computation delays a certificate proves (periods).
DELAYS = (0, 1)

_BOUNDS = (('r', 'R', 'ohm'), ('l', 'L', 'H'), ('omega', 'omega', 'rad/s'))

MODEL_PARAM_SPECS = tuple(
    ParamSpec(f'plant.uncertainty.{n}_{side}', 0.0,
              f'{"lower" if side == "lo" else "upper"} bound of the true plant\'s {sym} '
              f'(0: the nominal plant.{n}; all plant.uncertainty.* 0: the nominal plant exactly)',
              unit, 0.0, 1e12, read_only=True)
    for n, sym, unit in _BOUNDS for side in ('lo', 'hi')) + (
    ParamSpec('control.delay', 0, 'periods between the measurement a command is computed from '
              'and the period it acts over, minus one (0: none; 1: the whole command of '
              'step k acts over step k + 1; needs a finite grid.rate)', 'periods', 0, 1,
              read_only=True),
)


def model_box(params: PlantParams, r=(0.0, 0.0), l=(0.0, 0.0), omega=(0.0, 0.0)):
    """The box ``((r_lo, r_hi), (l_lo, l_hi), omega band or None)`` of the given bounds
    (0: the nominal value), or None when it is the nominal plant exactly.

    Raises
    ------
    ValueError
        A bound that is not a finite number >= 0, or a pair whose lower bound exceeds its
        upper one (after the nominal values are filled in), naming the parameter.
    """
    if not isinstance(params, PlantParams):
        raise ValueError(f'plant parameters must be a PlantParams, got {type(params).__name__}')
    given = {'r': r, 'l': l, 'omega': omega}
    out = {}
    for n, _sym, unit in _BOUNDS:
        pair = given[n]
        if isinstance(pair, (str, bytes)) or not isinstance(pair, (tuple, list)) \
                or len(pair) != 2:
            raise ValueError(f'plant.uncertainty.{n}_lo/_hi: two bounds, got '
                             f'{checks.show(pair, 80)}')
        vals = []
        for side, v in zip(('lo', 'hi'), pair):
            if not checks.is_finite_real(v) or float(v) < 0.0:
                raise ValueError(f'plant.uncertainty.{n}_{side} must be a finite number '
                                 f'>= 0 ({unit}; 0: the nominal value), got '
                                 f'{checks.show(v, 80)}')
            vals.append(float(v))
        out[n] = vals
    if not any(v for vals in out.values() for v in vals):
        return None
    box = []
    for n, sym, unit in _BOUNDS:
        nominal = float(getattr(params, n))
        if n == 'omega' and not any(out[n]):
            box.append(None)
            continue
        lo, hi = (v if v else nominal for v in out[n])
        if lo > hi:
            raise ValueError(f'plant.uncertainty.{n}_lo = {lo:g} {unit} exceeds '
                             f'plant.uncertainty.{n}_hi = {hi:g} {unit} (0 stands for the '
                             f'nominal plant.{n} = {nominal:g} {unit})')
        box.append((lo, hi))
    if box[0] == (params.r, params.r) and box[1] == (params.l, params.l) and box[2] is None:
        return None
    return tuple(box)


def loop_model_from(values: dict, params: PlantParams) -> tuple:
    """``(box or None, delay)`` from a node's declared ``plant.uncertainty.*`` and
    ``control.delay`` values (:data:`MODEL_PARAM_SPECS`) around the nominal ``params``.

    Raises
    ------
    ValueError
        One sentence naming the parameter: a bound that is not a finite number >= 0, a
        lower bound above its upper one, a delay not in :data:`DELAYS`.
    """
    if not isinstance(values, dict):
        raise ValueError(f'model parameters must be a dict, got {type(values).__name__}')
    g = {n: (values.get(f'plant.uncertainty.{n}_lo', 0.0),
             values.get(f'plant.uncertainty.{n}_hi', 0.0)) for n, _s, _u in _BOUNDS}
    box = model_box(params, **g)
    delay = values.get('control.delay', 0)
    if isinstance(delay, bool) or not isinstance(delay, int) or delay not in DELAYS:
        raise ValueError(f'control.delay must be one of {list(DELAYS)} periods, got '
                         f'{checks.show(delay, 40)}')
    return box, int(delay)


def describe_model(box, delay: int) -> str:
    """The model in words: ``'nominal plant, no delay'``, ``'R in [..] ohm, L in [..] mH,
    delay 1 period'``."""
    if box is None:
        words = 'nominal plant'
    else:
        (r_lo, r_hi), (l_lo, l_hi), om = box
        words = f'R in [{r_lo:.4g}, {r_hi:.4g}] ohm, L in [{l_lo * 1e3:.4g}, {l_hi * 1e3:.4g}] mH'
        if om is not None:
            words += f', omega in [{om[0]:.6g}, {om[1]:.6g}] rad/s'
    return words + (', no delay' if not delay else f', delay {delay} period')
