"""The simulated SunSpec inverter as a program: a Modbus TCP server and the loop on its clock.

``./run device [--port N] [--config FILE] [--host H] [--truth OUT.npz] [--seconds S]``.
Two threads: the **clock** runs :class:`~inv_device.loop.DeviceLoop` at its period on
``time.monotonic`` (deadlines k * ts from the start; a late wake-up runs the steps it missed
at once and counts them late), the **server** answers Modbus TCP (pymodbus) from the
:class:`~inv_device.registers.RegisterBank`. One lock makes a step and a request atomic to
each other: a 704 write lands between two steps and is in force from the next.

:class:`DeviceServer` is what tests start in-process (``start()``, ``stop()``, ``faults``,
``loop.truth``); the program prints ``device listening on HOST:PORT`` when it answers.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
import threading
import time
from array import array

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from inv_device.config import DeviceConfig, DeviceConfigError, load_config
from inv_device.loop import DeviceLoop
from inv_device.registers import RegisterBank
from inv_sunspec.models import VENDOR_MODEL_ID

__all__ = ['DeviceServer', 'main', 'DEFAULT_PORT']

DEFAULT_PORT = 1502
_READ_FC = (3, 4)
_WRITE_FC = (6, 16, 23)


class DeviceServer:
    """The device: loop + registers + Modbus TCP server (``port=0``: a free port)."""

    def __init__(self, cfg: DeviceConfig | None = None, host: str = '127.0.0.1',
                 port: int = DEFAULT_PORT) -> None:
        self.cfg = cfg if cfg is not None else DeviceConfig()
        self.host, self.port = host, int(port)
        self.faults = self.cfg.faults
        self.loop = DeviceLoop(self.cfg)
        self.bank = RegisterBank(self.cfg)
        self.lock = threading.Lock()
        self.bank.refresh(self.loop.state(), 0)
        #: wake-up lateness of every clock tick (s) and the steps run late (> one period).
        self.lateness = array('d')
        self.late_steps = 0
        self.requests = 0
        #: wall time (time.time) at which the clock ran the step of each reference change
        self.applied_wall: list = []
        self._stop = threading.Event()
        self._clock: threading.Thread | None = None
        self._aio: asyncio.AbstractEventLoop | None = None
        self._server: ModbusTcpServer | None = None
        self._server_thread: threading.Thread | None = None
        self._listening = threading.Event()
        self._error: BaseException | None = None

    # --- clock ------------------------------------------------------------------------------
    def _run_clock(self) -> None:
        ts = self.loop.ts
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            deadline = t0 + (k + 1) * ts
            now = time.monotonic()
            if deadline > now:
                self._stop.wait(deadline - now)
                now = time.monotonic()
            due = int((now - t0) / ts)
            self.lateness.append(now - deadline)
            if due <= k:
                continue
            with self.lock:
                n_applied = len(self.loop.applied)
                while k < due:
                    if t0 + (k + 1) * ts < now - ts:
                        self.late_steps += 1
                    s = self.loop.step()
                    k += 1
                self.bank.refresh(s, self.loop.violation_count)
                if len(self.loop.applied) != n_applied:
                    self.applied_wall.append(time.time())

    # --- Modbus -----------------------------------------------------------------------------
    async def _action(self, fc, start, address, count, registers, values):
        self.requests += 1
        f = self.faults
        if f.slow_s > 0:
            await asyncio.sleep(f.slow_s)
        if f.slow_write_s > 0 and fc in _WRITE_FC and values is not None:
            await asyncio.sleep(f.slow_write_s)
        if fc in _WRITE_FC and values is not None:
            if f.write_exception:
                return ExcCodes(f.write_exception)
            with self.lock:
                keep = list(self.bank.regs)
                code, ref = self.bank.write(address, list(values))
                if code:
                    return ExcCodes(code)
                if f.ignore_writes:
                    self.bank.regs[:] = keep
                else:
                    due = self.loop.set_reference(*ref)    # the next step the clock runs
                    self.bank.write_seq += 1                # (+ the file's write_delay)
                    self.bank.applied_step = due
                    self.bank.set_point(VENDOR_MODEL_ID, 'ApplStep', due)
                    self.bank.set_point(VENDOR_MODEL_ID, 'WrSeq', self.bank.write_seq % 65536)
            return None     # pymodbus copies the values into its datastore; reads use the bank
        if fc in _READ_FC:
            if f.read_exception:
                return ExcCodes(f.read_exception)
            with self.lock:
                got = self.bank.read(address, count)
            if isinstance(got, int):
                return ExcCodes(got)
            registers[address - start:address - start + count] = got
            return None
        return ExcCodes.ILLEGAL_FUNCTION

    def _sim_device(self) -> SimDevice:
        # the configured unit id only: another unit gets exception 11 (gateway target failed
        # to respond), as a gateway in front of one device answers (0: every unit id)
        return SimDevice(id=self.cfg.unit_id, simdata=[SimData(self.bank.base, values=list(self.bank.regs),
                                                datatype=DataType.REGISTERS)],
                         action=self._action)

    def _run_server(self) -> None:
        async def serve():
            self._server = ModbusTcpServer(self._sim_device(), address=(self.host, self.port))
            await self._server.serve_forever(background=True)
            sock = self._server.transport.sockets[0] if hasattr(self._server.transport,
                                                                'sockets') else None
            if sock is not None:
                self.port = sock.getsockname()[1]
            self._listening.set()
            await self._server.serving
        try:
            self._aio = asyncio.new_event_loop()
            self._aio.run_until_complete(serve())
        except BaseException as exc:        # noqa: BLE001 - reported by start()
            self._error = exc
            self._listening.set()
        finally:
            if self._aio is not None:
                self._aio.close()

    # --- life -------------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> 'DeviceServer':
        """Start the clock (once) and the server; returns when the server listens."""
        if self._clock is None:
            self._clock = threading.Thread(target=self._run_clock, name='device-clock',
                                           daemon=True)
            self._clock.start()
        self.start_server(timeout)
        return self

    def start_server(self, timeout: float = 10.0) -> None:
        """(Re)start the Modbus server only (the loop keeps running: a link comes back)."""
        self._listening.clear()
        self._error = None
        self._server_thread = threading.Thread(target=self._run_server, name='device-modbus',
                                               daemon=True)
        self._server_thread.start()
        if not self._listening.wait(timeout) or self._error is not None:
            raise RuntimeError(f'device server on {self.host}:{self.port} did not start: '
                               f'{self._error}')

    def stop_server(self) -> None:
        """Close the Modbus server and every connection (the loop keeps running)."""
        if self._aio is not None and self._server is not None and self._server_thread.is_alive():
            fut = asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._aio)
            try:
                fut.result(5.0)
            except Exception:   # noqa: BLE001 - a server already closing
                pass
            self._server_thread.join(5.0)
        self._server = None

    def stop(self) -> None:
        self.stop_server()
        self._stop.set()
        if self._clock is not None:
            self._clock.join(5.0)

    def jitter(self) -> dict:
        """Clock wake-up lateness (s): p50, p99, max, and the steps run late."""
        xs = sorted(self.lateness)
        if not xs:
            return {'ticks': 0, 'late_steps': 0}
        pick = lambda q: xs[min(len(xs) - 1, int(q * len(xs)))]   # noqa: E731
        return {'ticks': len(xs), 'p50': pick(0.5), 'p99': pick(0.99), 'max': xs[-1],
                'steps': self.loop.k, 'late_steps': self.late_steps}

    def save_truth(self, path) -> None:
        import numpy as np
        t = self.loop.truth
        np.savez(path, u=np.frombuffer(t.u), vg=np.frombuffer(t.vg), p=np.frombuffer(t.p),
                 q=np.frombuffer(t.q), p_ref=np.frombuffer(t.p_ref),
                 q_ref=np.frombuffer(t.q_ref), applied=np.array(self.loop.applied, dtype=float),
                 ts=self.loop.ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run device', description='A simulated SunSpec inverter '
                                 '(Modbus TCP, models 1, 701, 702, 704, 64900; docs/device.md).')
    ap.add_argument('--port', type=int, default=DEFAULT_PORT, help='TCP port (default 1502; 0: '
                    'a free one, printed)')
    ap.add_argument('--host', default='127.0.0.1', help='address to listen on (default '
                    '127.0.0.1: Modbus has no authentication)')
    ap.add_argument('--config', help='device configuration YAML (docs/device.md)')
    ap.add_argument('--truth', help='write every step\'s U, V_G, P, Q and reference here (.npz) '
                    'at exit')
    ap.add_argument('--seconds', type=float, default=0.0, help='stop after this long (0: on '
                    'Ctrl-C / SIGTERM)')
    a = ap.parse_args(argv)
    try:
        cfg = load_config(a.config) if a.config else DeviceConfig()
    except DeviceConfigError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    if not 0 <= a.port <= 65535:
        print(f'error: --port {a.port} is not a TCP port', file=sys.stderr)
        return 2
    dev = DeviceServer(cfg, a.host, a.port)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    try:
        dev.start()
    except RuntimeError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(f'device listening on {dev.host}:{dev.port} (unit {cfg.unit_id}, ts {cfg.device.ts} s, '
          f'delay {cfg.device.delay})', flush=True)
    done.wait(a.seconds if a.seconds > 0 else None)
    dev.stop()
    j = dev.jitter()
    print(f'device stopped after {dev.loop.k} steps, {dev.loop.violation_count} violations; '
          f'clock lateness p50 {j.get("p50", 0) * 1e6:.0f} us, p99 {j.get("p99", 0) * 1e6:.0f} us, '
          f'{j["late_steps"]} steps late', flush=True)
    if a.truth:
        dev.save_truth(a.truth)
    return 0


if __name__ == '__main__':
    sys.exit(main())
