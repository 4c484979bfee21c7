"""The driver's link to one SunSpec device (ROS-free, synchronous, one I/O thread).

:class:`DeviceLink` connects (with exponential backoff after a failure), scans, polls 701
(and 704, to see another master writing, and the vendor model 64900 when the device has it:
read **first**, so that its ``Step`` is at or before the step of the 701 state), and writes
one setpoint as one FC16 request followed by a read-back (704, then 64900: the read-back's
``Step`` is at or after the control period the write took effect in, a write being in force
from the next control period). From the poll's step to the read-back's: the write window
the driver measures (:class:`WriteResult.readback_step`, docs/device.md). With
``snapshot=True`` (a device file's ``snapshot: model_64900``) the same read of the vendor
model is the poll's snapshot (:func:`inv_sunspec.der.read_snapshot`: the state, V_G and the
command in force of its ``Step``, one consistent read), and the poll's P, Q and V_G are the
snapshot's; a device without it fails every poll, naming what is missing. Each successful
(re)connection starts a new **session** (:attr:`DeviceLink.session`): the driver publishes it
as the measurement's ``run_id``, so a certificate computed before a reconnect names another
run and is refused (no write after a reconnect without a fresh proof).

Outcomes of :meth:`DeviceLink.write_setpoint`: :data:`APPLIED` (read back equal),
:data:`REFUSED` (nothing sent: the model lacks a point, a value does not fit, the device could
move the setpoint by itself; or sent and read back different: a device that ignores writes),
:data:`WRITE_FAILED` (the request failed: link lost or a Modbus exception; the read-back, if
any, says what the device holds).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from inv_sunspec.client import DeviceException, LinkError, SunSpecClient
from inv_sunspec.codec import ModelValues
from inv_sunspec.der import (Reading, Snapshot, autonomy_refusals, read_measurement,
                             read_setpoint, read_snapshot, setpoint_raw)
from inv_sunspec.models import VENDOR_MODEL_ID, SunSpecError

__all__ = ['DeviceLink', 'Poll', 'WriteResult', 'APPLIED', 'REFUSED', 'WRITE_FAILED',
           'REQUIRED_MODELS']

APPLIED, REFUSED, WRITE_FAILED = 'applied', 'refused', 'write failed'
REQUIRED_MODELS = (1, 701, 704)


@dataclass(frozen=True)
class Poll:
    """One poll: the reading, the poll's wall time (s, ``time.time``), its latency (s), the
    device step (vendor model, read before 701: at or before the step of the reading; None
    without it), the 704 setpoint the device holds, the session and the poll's start on
    ``time.monotonic`` (s); the snapshot (None: not asked for), whose state and V_G are then
    the reading's P, Q and V_G."""

    reading: Reading
    time: float
    latency: float
    step: int | None
    setpoint: tuple
    session: int
    mono: float = 0.0
    snapshot: Snapshot | None = None


@dataclass(frozen=True)
class WriteResult:
    outcome: str
    reason: str
    p_written: float = math.nan
    q_written: float = math.nan
    latency: float = 0.0
    device_step: int | None = None       # ApplStep: the device's own first step of the write
    readback_step: int | None = None     # Step at the read-back: at or after that step


class DeviceLink:
    def __init__(self, host: str, port: int, unit_id: int = 1, *, timeout: float = 0.5,
                 backoff_min: float = 0.1, backoff_max: float = 5.0,
                 snapshot: bool = False) -> None:
        self.snapshot = bool(snapshot)
        self.client = SunSpecClient(host, port, unit_id, timeout=timeout)
        self.backoff_min, self.backoff_max = float(backoff_min), float(backoff_max)
        self.backoff = self.backoff_min
        self.next_attempt = 0.0
        self.connected = False
        self.session = 0
        self.last_error = ''
        self.attempts = 0
        self.m704: ModelValues | None = None
        self.has_vendor = False
        self.last_write_latency = 0.0

    # --- connection -------------------------------------------------------------------------
    def lost(self, why: str) -> None:
        """Drop the link (closed, backoff before the next attempt) with the reason."""
        self.client.close()
        self.connected = False
        self.last_error = why
        self.next_attempt = time.monotonic() + self.backoff
        self.backoff = min(self.backoff * 2.0, self.backoff_max)

    def ensure(self) -> bool:
        """Connected and scanned (a (re)connection only when its backoff time has come)."""
        if self.connected:
            return True
        if time.monotonic() < self.next_attempt:
            return False
        self.attempts += 1
        try:
            self.client.connect()
            lay = self.client.scan()
            missing = [m for m in REQUIRED_MODELS if m not in lay.addresses]
            if missing:
                raise SunSpecError(f'the device lacks model(s) {missing}')
            self.has_vendor = VENDOR_MODEL_ID in lay.addresses
            self.m704 = self.client.read_model(704)
        except SunSpecError as exc:
            self.lost(str(exc))
            return False
        self.connected = True
        self.session += 1
        self.backoff = self.backoff_min
        self.last_error = ''
        return True

    def close(self) -> None:
        self.client.close()
        self.connected = False

    # --- reading ----------------------------------------------------------------------------
    def poll(self) -> Poll:
        """Read 701, 704 (and 64900); LinkError / DeviceException / SunSpecError as raised
        (a link error or a Modbus exception drops the connection: backoff, new session)."""
        t = time.time()
        t0 = time.perf_counter()
        mono = time.monotonic()
        if self.snapshot and not self.has_vendor:
            raise SunSpecError(f'the device file declares snapshot: model_{VENDOR_MODEL_ID}, '
                               f'the device has no model {VENDOR_MODEL_ID}')
        try:
            step = vendor = None
            if self.has_vendor:
                vendor = self.client.read_model(VENDOR_MODEL_ID)
                step = int(vendor.raw('Step'))
            m701 = self.client.read_model(701)
            self.m704 = self.client.read_model(704)
        except (LinkError, DeviceException) as exc:
            self.lost(str(exc))
            raise
        latency = time.perf_counter() - t0
        reading = read_measurement(m701)
        snap = None
        if self.snapshot:
            snap = read_snapshot(vendor)
            reading = Reading(p=snap.x[0], q=snap.x[1], vg=snap.vg,
                              v_rms=snap.vg / math.sqrt(2.0), hz=reading.hz)
        return Poll(reading, t, latency, step, read_setpoint(self.m704), self.session, mono,
                    snap)

    # --- writing ----------------------------------------------------------------------------
    def quantised(self, p: float, q: float) -> tuple[float, float]:
        """The setpoint the device would run for (p, q): the values to certify."""
        if self.m704 is None:
            raise SunSpecError('the device has not been read')
        _raw, pw, qw = setpoint_raw(self.m704, p, q)
        return pw, qw

    def write_setpoint(self, p: float, q: float) -> WriteResult:
        """One FC16 write of WSetEna ... VarSet, then a read-back of 704."""
        if not self.connected or self.m704 is None:
            return WriteResult(WRITE_FAILED, f'not connected: {self.last_error or "no link"}')
        try:
            m704 = self.client.read_model(704)
            why = autonomy_refusals(m704)
            if why:
                return WriteResult(REFUSED, '; '.join(why))
            raw, pw, qw = setpoint_raw(m704, p, q)
        except (LinkError, DeviceException) as exc:
            self.lost(str(exc))
            return WriteResult(WRITE_FAILED, f'reading 704 before the write: {exc}')
        except SunSpecError as exc:
            return WriteResult(REFUSED, str(exc))
        t0 = time.perf_counter()
        try:
            self.client.write_points(m704, raw)
        except DeviceException as exc:
            self.last_write_latency = time.perf_counter() - t0
            return WriteResult(WRITE_FAILED, str(exc), pw, qw, self.last_write_latency)
        except LinkError as exc:
            self.last_write_latency = time.perf_counter() - t0
            self.lost(str(exc))
            return WriteResult(WRITE_FAILED, str(exc), pw, qw, self.last_write_latency)
        except SunSpecError as exc:
            return WriteResult(REFUSED, str(exc))
        self.last_write_latency = time.perf_counter() - t0
        try:
            back = self.client.read_model(704)
            self.m704 = back
            got = read_setpoint(back)
            step = back_step = None
            if self.has_vendor:
                vendor = self.client.read_model(VENDOR_MODEL_ID)
                step, back_step = int(vendor.raw('ApplStep')), int(vendor.raw('Step'))
        except (LinkError, DeviceException) as exc:
            self.lost(str(exc))
            return WriteResult(WRITE_FAILED, f'read-back after the write: {exc}', pw, qw,
                               self.last_write_latency)
        except SunSpecError as exc:
            return WriteResult(REFUSED, f'read-back: {exc}', pw, qw, self.last_write_latency)
        if got != (pw, qw):
            return WriteResult(REFUSED, f'read-back mismatch: wrote [{pw:g}, {qw:g}], the device '
                               f'holds {list(got)} (it ignores writes, or another master wrote)',
                               pw, qw, self.last_write_latency)
        return WriteResult(APPLIED, '', pw, qw, self.last_write_latency, step, back_step)
