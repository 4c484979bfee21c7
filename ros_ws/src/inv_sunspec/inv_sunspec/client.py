"""A SunSpec client over pymodbus (synchronous Modbus TCP): scan, read a model, write points.

:class:`SunSpecClient` finds the base register ("SunS" at 40000, 0 or 50000), walks the
models to the end model (checking each ID's length against its definition), reads one model
in as few Modbus reads as the 125-register limit allows, and writes a set of points of one
model in **one** write-multiple-registers request (function code 16) spanning them: the
registers between them are rewritten with the values just read (:meth:`write_points`), so
that a device applies them together (WSet and VarSet are not adjacent in model 704).

Exceptions (every method): :class:`LinkError` (no connection, timeout, a response that is
not Modbus), :class:`DeviceException` (a Modbus exception response: its function and code),
:class:`~inv_sunspec.models.SunSpecError` (a map or value that is not SunSpec); all three
are ``SunSpecError`` subclasses or it, one line each. Never any other.
"""

from __future__ import annotations

import time

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from inv_sunspec.codec import ModelValues, encode_raw
from inv_sunspec.models import (BASE_ADDRESSES, END_MODEL_ID, MARKER, DeviceLayout, SunSpecError,
                                model_map)

__all__ = ['SunSpecClient', 'LinkError', 'DeviceException', 'MAX_READ', 'MAX_WRITE',
           'EXCEPTION_NAMES']

#: Registers per read (Modbus: 125) and per write-multiple (123).
MAX_READ, MAX_WRITE = 125, 123

#: Modbus exception codes (the specification's names).
EXCEPTION_NAMES = {1: 'illegal function', 2: 'illegal data address', 3: 'illegal data value',
                   4: 'server device failure', 5: 'acknowledge', 6: 'server device busy',
                   8: 'memory parity error', 10: 'gateway path unavailable',
                   11: 'gateway target device failed to respond'}


class LinkError(SunSpecError):
    """The device cannot be reached or did not answer (connection, timeout, garbage)."""


class DeviceException(SunSpecError):
    """The device answered with a Modbus exception response."""

    def __init__(self, function: int, code: int, what: str) -> None:
        self.function = int(function)
        self.code = int(code)
        name = EXCEPTION_NAMES.get(self.code, 'unknown exception')
        super().__init__(f'{what}: Modbus exception {self.code} ({name}) to function '
                         f'{self.function}')


class SunSpecClient:
    """One SunSpec device over Modbus TCP.

    Parameters
    ----------
    host, port, unit_id :
        Where the device listens and its Modbus unit (device) id.
    timeout : float
        Seconds per request (pymodbus retries are off: one attempt, the caller decides).
    """

    def __init__(self, host: str, port: int, unit_id: int = 1, timeout: float = 1.0) -> None:
        if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
            raise SunSpecError(f'port must be an integer in [1, 65535], got {port!r}')
        if not isinstance(unit_id, int) or isinstance(unit_id, bool) or not 0 <= unit_id <= 247:
            raise SunSpecError(f'unit id must be an integer in [0, 247], got {unit_id!r}')
        self.host, self.port, self.unit_id = str(host), int(port), int(unit_id)
        self._client = ModbusTcpClient(self.host, port=self.port, timeout=float(timeout),
                                       retries=0, reconnect_delay=0)
        self.layout: DeviceLayout | None = None
        #: Seconds of the last request (read or write), for the driver's diagnostics.
        self.last_latency = 0.0

    # --- link -----------------------------------------------------------------------------
    def connect(self) -> None:
        try:
            ok = self._client.connect()
        except (OSError, ModbusException) as exc:
            raise LinkError(f'cannot connect to {self.host}:{self.port}: {exc}') from None
        if not ok:
            raise LinkError(f'cannot connect to {self.host}:{self.port}')

    def close(self) -> None:
        try:
            self._client.close()
        except (OSError, ModbusException):
            pass

    @property
    def connected(self) -> bool:
        return bool(self._client.connected)

    def _call(self, what: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            rr = fn(*args, device_id=self.unit_id, **kwargs)
        except (OSError, ModbusException) as exc:
            self.close()
            raise LinkError(f'{what}: {type(exc).__name__}: {exc}') from None
        finally:
            self.last_latency = time.perf_counter() - t0
        if rr.isError():
            code = getattr(rr, 'exception_code', None)
            if code is None:
                self.close()
                raise LinkError(f'{what}: {rr}')
            raise DeviceException(getattr(rr, 'function_code', 0) & 0x7F, code, what)
        return rr

    def read(self, address: int, count: int) -> list:
        """``count`` holding registers from ``address`` (several reads if count > 125)."""
        out: list = []
        while count > 0:
            n = min(count, MAX_READ)
            rr = self._call(f'read {n} registers at {address}', self._client.read_holding_registers,
                            address, count=n)
            regs = list(rr.registers)
            if len(regs) != n:
                raise LinkError(f'read at {address}: {len(regs)} registers, asked {n}')
            out += regs
            address += n
            count -= n
        return out

    def write(self, address: int, values) -> None:
        """One write-multiple-registers request (function code 16)."""
        values = [int(v) for v in values]
        if not 1 <= len(values) <= MAX_WRITE:
            raise SunSpecError(f'one write takes 1 to {MAX_WRITE} registers, got {len(values)}')
        self._call(f'write {len(values)} registers at {address}', self._client.write_registers,
                   address, values)

    # --- SunSpec --------------------------------------------------------------------------
    def scan(self) -> DeviceLayout:
        """Find "SunS" and walk the models to the end model; the layout as the device has it."""
        base = None
        for b in BASE_ADDRESSES:
            try:
                if tuple(self.read(b, 2)) == MARKER:
                    base = b
                    break
            except DeviceException:
                continue
        if base is None:
            raise SunSpecError(f'no SunSpec marker "SunS" at {", ".join(map(str, BASE_ADDRESSES))} '
                               f'on {self.host}:{self.port}')
        addr = base + 2
        models, addresses = [], {}
        while True:
            mid, length = self.read(addr, 2)
            if mid == END_MODEL_ID:
                break
            mm = model_map(mid)
            if length != mm.length:
                raise SunSpecError(f'model {mid} at {addr} has length {length}, its definition '
                                   f'{mm.length}')
            if mid in addresses:
                raise SunSpecError(f'model {mid} appears twice (at {addresses[mid]} and {addr})')
            models.append(mm)
            addresses[mid] = addr
            addr += mm.size
            if addr + 2 > 0x10000:
                raise SunSpecError('the model list runs past register 65535 without an end model')
        if not models or models[0].model_id != 1:
            raise SunSpecError('the first model of the device is not model 1 (common)')
        self.layout = DeviceLayout(base=base, models=tuple(models), addresses=addresses)
        return self.layout

    def _layout(self) -> DeviceLayout:
        if self.layout is None:
            raise SunSpecError('the device has not been scanned')
        return self.layout

    def read_model(self, model_id: int) -> ModelValues:
        """Every register of ``model_id`` (checking its ID and L)."""
        lay = self._layout()
        mm = lay.model(model_id)
        regs = self.read(lay.addresses[model_id], mm.size)
        if regs[0] != model_id or regs[1] != mm.length:
            raise SunSpecError(f'model {model_id} moved: read ID {regs[0]}, L {regs[1]}')
        return ModelValues(mm, regs)

    def write_points(self, current: ModelValues, raw: dict) -> tuple[int, list]:
        """Write the raw values of ``raw`` ({point: int or None}) in one FC16 request.

        The request spans the lowest to the highest register of the points; registers between
        them get their values in ``current`` (just read). Returns ``(address, registers)``
        written. SunSpecError (before anything is sent) for a point that is read-only, a value
        that does not fit, or a span beyond one request.
        """
        lay = self._layout()
        mm = current.model
        if not raw:
            raise SunSpecError('nothing to write')
        pts = [mm.point(n) for n in raw]
        for p in pts:
            if not p.writable:
                raise SunSpecError(f'point {p.name} of model {mm.model_id} is read-only')
        lo = min(p.offset for p in pts)
        hi = max(p.offset + p.size for p in pts)
        if hi > len(current.regs):
            raise SunSpecError(f'model {mm.model_id} was not read in full')
        regs = list(current.regs[lo:hi])
        for p in pts:
            regs[p.offset - lo:p.offset - lo + p.size] = encode_raw(p, raw[p.name])
        address = lay.addresses[mm.model_id] + lo
        self.write(address, regs)
        return address, regs
