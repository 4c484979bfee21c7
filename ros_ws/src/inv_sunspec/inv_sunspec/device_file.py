"""The device file: what SunSpec does not say about an inverter's current loop.

SunSpec has no model for the inner loop, so a YAML file states it (docs/device.md)::

    loop: paper                # the law the device runs (paper eq. 10); the only one supported
    plant: {r: 0.12, l: 0.004, omega: 314.0, vg_min: 105.6, vg_max: 114.4,
            u_min: 104.5, u_max: 115.5}     # nominal plant, SI units, V_G as an amplitude
    uncertainty: {r: 0.0, l: 0.0}           # relative half-widths of the R, L box (0: exact)
    gain: [[0.0288, 0.0937], [0.0978, 0.3207]]  # K of u = -K (x - x_ref) + feedforward
    ts: 0.001                  # control period, s
    delay: 0                   # computation delay, periods (0: command of k acts over k; 1: k+1)
    write_delay: 0             # a 704 write takes effect this many periods after the next
                               # control period (0: from the next one, as the simulated device)
    grid: {rate: 100.0, measurement_error: 0.0}   # V_G envelope: |dV_G/dt| <= rate (V/s),
                               # the device's V_G reading within measurement_error (V); needed
                               # with delay 1 (default: none, V_G anywhere in its bounds)
    snapshot: model_64900      # the device exposes its state and the command in force in one
                               # read (vendor model 64900, the simulated device); needed with
                               # delay 1 (default: none)

A certificate holds only for the loop the file describes. :func:`load_device_file` refuses
anything else with :class:`DeviceFileError` (one line naming the key); never any other error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


from inv_core import PlantParams, as_gain
from inv_core.checks import real
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_core.yamlfile import read_yaml

__all__ = ['DeviceFile', 'DeviceFileError', 'load_device_file', 'device_file_from', 'LOOPS',
           'DEVICE_FILE_KEYS', 'SNAPSHOTS']

#: The loops a device file can describe.
LOOPS = ('paper',)
DEVICE_FILE_KEYS = ('loop', 'plant', 'uncertainty', 'gain', 'ts', 'delay', 'write_delay',
                    'grid', 'snapshot')
#: Where a device exposes a snapshot of its loop (state and the command in force, one read).
SNAPSHOTS = ('model_64900',)


class DeviceFileError(ValueError):
    """A device file that cannot be used (one line naming the key)."""


@dataclass(frozen=True)
class DeviceFile:
    """The inner loop of a device: nominal plant, its uncertainty, gain, period, delay, and
    when a 704 write takes effect (``write_delay`` periods after the next control period);
    the V_G envelope at its terminals (``grid_rate`` V/s, inf: none; ``grid_error`` V) and
    where it exposes a snapshot of its loop (``snapshot``: one of :data:`SNAPSHOTS`, or
    None)."""

    plant: PlantParams = field(default_factory=PlantParams)
    r_rel: float = 0.0
    l_rel: float = 0.0
    gain: tuple = DEFAULT_GAIN
    ts: float = DEFAULT_TS
    delay: int = 0
    loop: str = 'paper'
    write_delay: int = 0
    grid_rate: float = math.inf
    grid_error: float = 0.0
    snapshot: str | None = None

    def box(self):
        """The plant box ``((r_lo, r_hi), (l_lo, l_hi), None)`` (ohm, H) the relative
        half-widths state, or None for the exact nominal plant: the one every node of a
        device's suite (driver, admission) proves."""
        if not (self.r_rel or self.l_rel):
            return None
        r, l = self.plant.r, self.plant.l
        return ((r * (1 - self.r_rel), r * (1 + self.r_rel)),
                (l * (1 - self.l_rel), l * (1 + self.l_rel)), None)

    def as_dict(self) -> dict:
        k = self.gain
        return {'loop': self.loop, 'plant': self.plant.as_dict(),
                'uncertainty': {'r': self.r_rel, 'l': self.l_rel},
                'gain': [[k[0], k[1]], [k[2], k[3]]], 'ts': self.ts, 'delay': self.delay,
                'write_delay': self.write_delay,
                **({'grid': {'rate': self.grid_rate, 'measurement_error': self.grid_error}}
                   if math.isfinite(self.grid_rate) else {}),
                **({'snapshot': self.snapshot} if self.snapshot else {})}


def device_file_from(data) -> DeviceFile:
    """A DeviceFile from a parsed mapping (DeviceFileError if anything is off)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise DeviceFileError(f'a device file is a mapping, got {type(data).__name__}')
    unknown = sorted(set(data) - set(DEVICE_FILE_KEYS))
    if unknown:
        raise DeviceFileError(f'unknown device-file keys {unknown} (known: {list(DEVICE_FILE_KEYS)})')
    loop = data.get('loop', 'paper')
    if loop not in LOOPS:
        raise DeviceFileError(f'loop: {loop!r} is not one of {LOOPS} (the certificate holds only '
                              'for the loop the file describes)')
    try:
        plant_d = data.get('plant') or {}
        if not isinstance(plant_d, dict):
            raise DeviceFileError('plant: a mapping of r, l, omega, vg_min, vg_max, u_min, u_max')
        plant = PlantParams(**plant_d)
        unc = data.get('uncertainty') or {}
        if not isinstance(unc, dict) or set(unc) - {'r', 'l'}:
            raise DeviceFileError('uncertainty: a mapping with keys r and l (relative half-widths)')
        r_rel = real('uncertainty.r', unc.get('r', 0.0), lo=0.0, hi=0.5)
        l_rel = real('uncertainty.l', unc.get('l', 0.0), lo=0.0, hi=0.5)
        gain = tuple(float(v) for v in as_gain(data.get('gain', DEFAULT_GAIN)).ravel())
        ts = real('ts', data.get('ts', DEFAULT_TS), unit='s', lo=1e-6, hi=1.0)
    except TypeError as exc:
        raise DeviceFileError(f'plant: {exc}') from None
    except DeviceFileError:
        raise
    except ValueError as exc:
        raise DeviceFileError(str(exc)) from None
    delay = data.get('delay', 0)
    if isinstance(delay, bool) or delay not in (0, 1):
        raise DeviceFileError(f'delay: 0 or 1 control periods, got {delay!r}')
    wd = data.get('write_delay', 0)
    if isinstance(wd, bool) or not isinstance(wd, int) or not 0 <= wd <= 100_000:
        raise DeviceFileError(f'write_delay: an integer number of control periods in [0, '
                              f'100000], got {wd!r}')
    grid = data.get('grid')
    rate, err = math.inf, 0.0
    if grid is not None:
        if not isinstance(grid, dict) or set(grid) - {'rate', 'measurement_error'} \
                or 'rate' not in grid:
            raise DeviceFileError('grid: a mapping with rate (V/s) and optionally '
                                  'measurement_error (V)')
        try:
            rate = real('grid.rate', grid['rate'], unit='V/s', lo=0.0, hi=1e6)
            err = real('grid.measurement_error', grid.get('measurement_error', 0.0), unit='V',
                       lo=0.0, hi=1e3)
        except (TypeError, ValueError) as exc:
            raise DeviceFileError(str(exc)) from None
    snap = data.get('snapshot')
    if snap is not None and snap not in SNAPSHOTS:
        raise DeviceFileError(f'snapshot: {snap!r} is not one of {SNAPSHOTS} (where the device '
                              'exposes its state and the command in force in one read)')
    return DeviceFile(plant=plant, r_rel=r_rel, l_rel=l_rel, gain=gain, ts=ts, delay=int(delay),
                      loop=loop, write_delay=wd, grid_rate=float(rate), grid_error=float(err),
                      snapshot=snap)


def load_device_file(path) -> DeviceFile:
    data = read_yaml(path, DeviceFileError, f'device file {path}')
    try:
        return device_file_from(data)
    except DeviceFileError as exc:
        raise DeviceFileError(f'{path}: {exc}') from None
