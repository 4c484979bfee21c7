"""The shipped controller configuration: one file, ``controller.yaml`` beside this module.

Every node's default gain and period, the in-process runner, ``./run up`` and
the demo read it from here, so they cannot disagree. Installed also as
``share/inv_core/config/controller.yaml``.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from inv_core.control import as_gain

__all__ = ['CONFIG_FILE', 'load_controller_config', 'DEFAULT_GAIN', 'DEFAULT_TS']

CONFIG_FILE = Path(__file__).with_name('controller.yaml')


def load_controller_config(path=CONFIG_FILE) -> tuple[tuple, float]:
    """``(gain row-major 4-tuple, ts)`` from a controller YAML (ValueError if invalid)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f'cannot read controller configuration {path}: {exc}') from None
    k = as_gain(data['gain'])
    ts = float(data.get('ts', 1e-3))
    if not ts > 0:
        raise ValueError(f'{path}: ts must be positive, got {ts}')
    return tuple(float(v) for v in k.ravel()), ts


DEFAULT_GAIN, DEFAULT_TS = load_controller_config()
