"""The identified box as the parameters the suite reads (a ROS 2 parameter file).

The file holds, for the admission node and the controller (the nodes that certify and
re-verify), ``plant.uncertainty.r_lo``, ``r_hi`` (ohm), ``l_lo``, ``l_hi`` (H): the fields of
:class:`inv_certificate.uncertainty.PlantUncertainty` ``(r=(r_lo, r_hi), l=(l_lo, l_hi))``,
and ``control.delay`` (periods) the data chose; comments say where, how and with which
confidence they were identified (and the fitted omega, which is not written as a parameter:
the grid frequency is the grid's, the nodes take the nominal). Start a node with it:
``./run node admission --ros-args --params-file FILE``.
"""

from __future__ import annotations

import math
from pathlib import Path

import yaml

from inv_certificate.uncertainty import PlantUncertainty

from inv_identify.estimate import Identification
from inv_core.yamlfile import read_yaml

__all__ = ['PARAM_NAMES', 'DELAY_PARAM', 'NODES', 'uncertainty_params', 'render', 'write', 'read',
           'ParamFileError']

#: Parameter name of each PlantUncertainty bound.
PARAM_NAMES = {('r', 0): 'plant.uncertainty.r_lo', ('r', 1): 'plant.uncertainty.r_hi',
               ('l', 0): 'plant.uncertainty.l_lo', ('l', 1): 'plant.uncertainty.l_hi'}
DELAY_PARAM = 'control.delay'
#: Node names (any namespace) the file configures.
NODES = ('admission', 'controller')


class ParamFileError(ValueError):
    """A parameter file that does not hold a valid box (names the file and the cause)."""


def uncertainty_params(ident: Identification) -> dict:
    """``{parameter name: value}`` of the identified box and delay."""
    out = {PARAM_NAMES[('r', 0)]: float(ident.r_interval[0]),
           PARAM_NAMES[('r', 1)]: float(ident.r_interval[1]),
           PARAM_NAMES[('l', 0)]: float(ident.l_interval[0]),
           PARAM_NAMES[('l', 1)]: float(ident.l_interval[1])}
    out[DELAY_PARAM] = int(ident.delay)
    return out


def render(ident: Identification, source: str = '') -> str:
    """The file's text (YAML with the identification in comments)."""
    c = ident.confidence * 100
    head = [f'# Plant identified by ./run identify{" from " + source if source else ""} '
            f'(inv_identify, docs/identify.md).']
    head += [f'# {line}' for line in ident.summary()]
    head += [f'# A certificate proved for this box holds with the box\'s confidence ({c:g} %), '
             'not with certainty.',
             '# Use: ./run node admission --ros-args --params-file THIS_FILE (and controller).']
    params = uncertainty_params(ident)
    body = {f'/**/{node}': {'ros__parameters': dict(params)} for node in NODES}
    return '\n'.join(head) + '\n' + yaml.safe_dump(body, sort_keys=False)


def write(ident: Identification, path, source: str = '') -> Path:
    """Write :func:`render` to ``path`` (directories created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(ident, source), encoding='utf-8')
    return path


def _flat(d, prefix=''):
    out = {}
    for k, v in d.items():
        name = f'{prefix}.{k}' if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flat(v, name))
        else:
            out[name] = v
    return out


def read(path, node: str = 'admission') -> tuple:
    """``(PlantUncertainty, delay or None)`` that ``node`` gets from the file at ``path``.

    The section of ``node`` (``/**/node``, ``node``, ``/ns/node`` or ``/**``) with its
    ``ros__parameters``; nested maps are joined with dots, as ROS does.

    Raises
    ------
    ParamFileError
        Unreadable file, no section for the node, a missing or invalid bound.
    """
    path = Path(path)
    data = read_yaml(path, ParamFileError, f'{path} (parameter file)')
    if not isinstance(data, dict):
        raise ParamFileError(f'{path}: not a ROS 2 parameter file (a mapping of nodes)')
    section = None
    for key, val in data.items():
        name = str(key).rstrip('/').rsplit('/', 1)[-1]
        if name in (node, '**') and isinstance(val, dict) and 'ros__parameters' in val:
            section = val['ros__parameters']
            if name == node:
                break
    if not isinstance(section, dict):
        raise ParamFileError(f'{path}: no ros__parameters for the node {node!r}')
    flat = _flat(section)
    vals = {}
    for (field, i), name in PARAM_NAMES.items():
        v = flat.get(name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ParamFileError(f'{path}: {name} must be a finite number, got {v!r}')
        vals.setdefault(field, [0.0, 0.0])[i] = float(v)
    try:
        unc = PlantUncertainty(r=tuple(vals['r']), l=tuple(vals['l']))
    except ValueError as exc:
        raise ParamFileError(f'{path}: {exc}') from None
    delay = flat.get(DELAY_PARAM)
    if delay is not None and (isinstance(delay, bool) or delay not in (0, 1)):
        raise ParamFileError(f'{path}: {DELAY_PARAM} must be 0 or 1, got {delay!r}')
    return unc, delay
