"""Configuration of the simulated SunSpec inverter (``./run device --config FILE``).

YAML, every key optional (docs/device.md)::

    device: {...}              # the device file the device runs (inv_sunspec.device_file)
    true_plant: {r: 0.13, l: 0.0038}   # the plant it really has (default: the nominal one)
    x0: [0.0, 0.0]             # initial P, Q (W, var)
    setpoint0: [0.0, 0.0]      # the reference while 704's WSetEna / VarSetEna are off
    vg: 110.0                  # grid voltage amplitude V_G (V), constant ...
    vg_sine: {amplitude: 0.0, frequency: 5.0}   # ... plus a sine (V, Hz)
    capacity: {w_max: 3000.0, var_max: 3000.0}  # 702 ratings; 704 writes beyond are refused
    scale: {W_SF: -1, Var_SF: -1, V_SF: -2, Hz_SF: -3, WSet_SF: -2, VarSet_SF: -2,
            Sn_SF: -2, SnV_SF: -4}    # Sn*: the vendor model's snapshot (state, command)
    unit_id: 1
    faults: {ignore_writes: false, write_exception: 0, read_exception: 0, slow_s: 0.0,
             slow_write_s: 0.0}

:class:`DeviceConfigError` (one line naming the key) for anything else; never another error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace


from inv_core import PlantParams
from inv_core.checks import real
from inv_sunspec.device_file import DeviceFile, DeviceFileError, device_file_from
from inv_core.yamlfile import read_yaml

__all__ = ['DeviceConfig', 'DeviceConfigError', 'Faults', 'load_config', 'config_from',
           'SCALE_DEFAULTS']

SCALE_DEFAULTS = {'W_SF': -1, 'Var_SF': -1, 'VA_SF': -1, 'PF_SF': -3, 'A_SF': -2, 'V_SF': -2,
                  'Hz_SF': -3, 'WSet_SF': -2, 'VarSet_SF': -2, 'Sn_SF': -2, 'SnV_SF': -4}
_KEYS = ('device', 'true_plant', 'x0', 'setpoint0', 'vg', 'vg_sine', 'capacity', 'scale',
         'unit_id', 'faults')


class DeviceConfigError(ValueError):
    """A device configuration that cannot be run (one line naming the key)."""


@dataclass
class Faults:
    """Faults the device can play (tests set them at run time too).

    ignore_writes: answer writes but keep the registers (read-back shows the old setpoint);
    write_exception / read_exception: answer every write / read with this Modbus exception
    code (0: off); slow_s: delay every answer by this much (s); slow_write_s: take a write
    this much later (s; it lands, and is answered, that late: a device applying late).
    """

    ignore_writes: bool = False
    write_exception: int = 0
    read_exception: int = 0
    slow_s: float = 0.0
    slow_write_s: float = 0.0


@dataclass(frozen=True)
class DeviceConfig:
    device: DeviceFile = field(default_factory=DeviceFile)
    true_plant: PlantParams | None = None
    x0: tuple = (0.0, 0.0)
    setpoint0: tuple = (0.0, 0.0)
    vg: float = 110.0
    vg_amplitude: float = 0.0
    vg_frequency: float = 5.0
    w_max: float = 3000.0
    var_max: float = 3000.0
    scale: dict = field(default_factory=lambda: dict(SCALE_DEFAULTS))
    unit_id: int = 1
    faults: Faults = field(default_factory=Faults)

    @property
    def plant(self) -> PlantParams:
        """The plant the device really has."""
        return self.true_plant if self.true_plant is not None else self.device.plant


def _pair(name, v):
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise DeviceConfigError(f'{name}: two numbers [P, Q], got {v!r}')
    return tuple(real(f'{name}[{i}]', x) for i, x in enumerate(v))


def config_from(data) -> DeviceConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise DeviceConfigError(f'a device configuration is a mapping, got {type(data).__name__}')
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise DeviceConfigError(f'unknown keys {unknown} (known: {list(_KEYS)})')
    try:
        dev = device_file_from(data.get('device'))
        true_plant = None
        if data.get('true_plant'):
            tp = data['true_plant']
            if not isinstance(tp, dict):
                raise DeviceConfigError('true_plant: a mapping of plant fields (r, l, ...)')
            true_plant = replace(dev.plant, **tp)
        sine = data.get('vg_sine') or {}
        cap = data.get('capacity') or {}
        scale = dict(SCALE_DEFAULTS)
        for k, v in (data.get('scale') or {}).items():
            if k not in SCALE_DEFAULTS:
                raise DeviceConfigError(f'scale: unknown {k!r} (known: {list(SCALE_DEFAULTS)})')
            if isinstance(v, bool) or not isinstance(v, int) or not -10 <= v <= 10:
                raise DeviceConfigError(f'scale.{k}: an integer in [-10, 10], got {v!r}')
            scale[k] = v
        f = data.get('faults') or {}
        faults = Faults(**f)
        cfg = DeviceConfig(
            device=dev, true_plant=true_plant,
            x0=_pair('x0', data.get('x0', [0.0, 0.0])),
            setpoint0=_pair('setpoint0', data.get('setpoint0', [0.0, 0.0])),
            vg=real('vg', data.get('vg', 110.0), unit='V', lo=1.0),
            vg_amplitude=real('vg_sine.amplitude', sine.get('amplitude', 0.0), unit='V', lo=0.0),
            vg_frequency=real('vg_sine.frequency', sine.get('frequency', 5.0), unit='Hz', lo=0.0),
            w_max=real('capacity.w_max', cap.get('w_max', 3000.0), unit='W', lo=1.0),
            var_max=real('capacity.var_max', cap.get('var_max', 3000.0), unit='var', lo=1.0),
            scale=scale, unit_id=int(data.get('unit_id', 1)), faults=faults)
    except DeviceFileError as exc:
        raise DeviceConfigError(f'device: {exc}') from None
    except DeviceConfigError:
        raise
    except (TypeError, ValueError, AttributeError) as exc:
        raise DeviceConfigError(str(exc)) from None
    if not 0 <= cfg.unit_id <= 247:
        raise DeviceConfigError(f'unit_id: 0 ... 247, got {cfg.unit_id}')
    if cfg.vg - cfg.vg_amplitude <= 0 or not math.isfinite(cfg.vg + cfg.vg_amplitude):
        raise DeviceConfigError('vg - vg_sine.amplitude must stay positive')
    return cfg


def load_config(path) -> DeviceConfig:
    data = read_yaml(path, DeviceConfigError, f'device configuration {path}')
    try:
        return config_from(data)
    except DeviceConfigError as exc:
        raise DeviceConfigError(f'{path}: {exc}') from None
