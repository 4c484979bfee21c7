"""Load on the admission service: concurrent paced clients, latency and correctness.

:func:`run_load` starts ``clients`` client nodes, each in its own rclpy Context
with its own executor thread and its own paced sender thread, which together
send ``rate_hz`` requests per second for ``duration_s`` seconds. Every request
is timed from ``call_async`` to the response (ms, ``time.perf_counter``), after one
untimed warm-up request per client (the server matches a new client's response reader
some time after the client sees the service). Each client
spins rclpy's EventsExecutor (where available), so that the harness adds as little of
its own latency as it can. After the run (outside the timed window) each response is
checked:

* lost: no response within ``timeout_s`` after the last send;
* malformed: fields that contradict each other or the request (a refusal
  without a reason; a certificate whose id, JSON, setpoint, decision or U range
  do not agree; a dry run that was scheduled; ...);
* inconsistent: the decision does not follow from the state the service used:
  the certificate is re-run with its own x0, gain, period and parameters
  (:func:`inv_bag.recertify.recertify`) and must give the same decision and
  worst-case U range (1e-6 V); a valid request refused, or an invalid one
  (non-finite, out of range, unknown mode) not refused, also counts. A valid
  request refused because the measurement is stale (an overloaded suite) is
  consistent: that is the documented answer.

``./run bench suite`` uses :attr:`LoadStats.p50_ms` / ``p99_ms`` / ``max_ms``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from inv_core.waiting import wait_until
from inv_auth.signed import RequestFields, sign_message
from inv_bag.recertify import recertify
from inv_bringup.names import suite_names
from inv_certificate.certificate import MODES
from inv_interfaces.srv import RequestSetpoint
from inv_ros.conversions import certificate_from_msg
from inv_ros.nodemain import default_executor

__all__ = ['LoadRequest', 'DEFAULT_REQUESTS', 'LoadStats', 'run_load']


@dataclass(frozen=True)
class LoadRequest:
    """One request of the cycle each client sends (W, var)."""

    p: float
    q: float
    mode: str = ''
    dry_run: bool = True


#: A mix of admitted, rejected (with a suggestion) and invalid requests, all dry runs
#: so that the state the suite is in does not change under the load.
DEFAULT_REQUESTS = (
    LoadRequest(500.0, 0.0),
    LoadRequest(300.0, -200.0),
    LoadRequest(900.0, 100.0),
    LoadRequest(1000.0, 0.0, 'steady'),
    LoadRequest(math.nan, 0.0),
)


@dataclass
class LoadStats:
    """Result of :func:`run_load`."""

    clients: int
    rate_hz: float
    duration_s: float
    sent: int = 0
    answered: int = 0
    lost: int = 0
    malformed: int = 0
    inconsistent: int = 0
    refused: int = 0
    admitted: int = 0
    rejected: int = 0
    wall_s: float = 0.0                     # first send to last send
    latencies_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    refusals: Counter = field(default_factory=Counter)
    problems: list = field(default_factory=list)   # first few, as sentences

    def _q(self, q: float) -> float:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms.size else math.nan

    @property
    def p50_ms(self) -> float:
        return self._q(50)

    @property
    def p99_ms(self) -> float:
        return self._q(99)

    @property
    def max_ms(self) -> float:
        return float(self.latencies_ms.max()) if self.latencies_ms.size else math.nan

    @property
    def achieved_rate_hz(self) -> float:
        return self.sent / self.wall_s if self.wall_s > 0 else math.nan

    @property
    def ok(self) -> bool:
        return self.sent > 0 and self.lost == 0 and self.malformed == 0 and self.inconsistent == 0

    def summary(self) -> str:
        lines = [
            f'load: {self.clients} clients, {self.rate_hz:g} requests/s asked, {self.duration_s:g} s: '
            f'{self.sent} sent ({self.achieved_rate_hz:.1f}/s achieved), {self.answered} answered, '
            f'{self.lost} lost, {self.malformed} malformed, {self.inconsistent} inconsistent',
            f'  decisions: {self.admitted} admitted, {self.rejected} rejected, {self.refused} refused'
            + (' (' + '; '.join(f'{n} x {r[:70]}' for r, n in self.refusals.most_common(4)) + ')'
               if self.refusals else ''),
            f'  latency: p50 {self.p50_ms:.2f} ms, p99 {self.p99_ms:.2f} ms, max {self.max_ms:.2f} ms',
        ]
        lines += [f'  problem: {p}' for p in self.problems]
        return '\n'.join(lines)


@dataclass
class _Call:
    request: LoadRequest
    t_send: float
    t_done: float = math.nan
    response: object = None


def _service_qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                      reliability=ReliabilityPolicy.RELIABLE)


class _Client:
    def __init__(self, index: int, service: str, context, sign_key=None,
                 namespace: str = '/inverter') -> None:
        import rclpy
        self.own = context is None
        self.sign_key, self.namespace = sign_key, namespace
        if context is None:
            context = rclpy.Context()
            rclpy.init(context=context)
        self.context = context
        self.node = rclpy.create_node(f'load_client_{index}', context=context)
        # Deep history: with the default services QoS (KEEP_LAST 10) a request or
        # response whose first transmission is dropped can be overwritten before the
        # reliable repair, and is lost.
        self.client = self.node.create_client(RequestSetpoint, service,
                                              qos_profile=_service_qos())
        # rclpy's EventsExecutor where available: the SingleThreadedExecutor's Python
        # wait-set loop added its own tens of ms to the p99 of the load (measured against
        # a trivial echo service: bench/_floor.py)
        self.executor = default_executor(context)
        self.executor.add_node(self.node)
        self.calls: list[_Call] = []
        self.futures = []
        self._stop = threading.Event()
        self._spin = threading.Thread(target=self._loop, daemon=True)
        self._spin.start()

    def _loop(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def send(self, req: LoadRequest) -> None:
        msg = RequestSetpoint.Request(p_ref=float(req.p), q_ref=float(req.q), mode=req.mode,
                                      dry_run=bool(req.dry_run))
        t_send = time.perf_counter()
        if self.sign_key is not None and not (math.isnan(req.p) or math.isnan(req.q)):
            sign_message(msg, self.sign_key, RequestFields,
                         self.namespace)  # NaN: no signed encoding
        call = _Call(req, t_send)
        fut = self.client.call_async(msg)

        def done(f, call=call) -> None:
            call.t_done = time.perf_counter()
            call.response = f.result()
        fut.add_done_callback(done)
        self.calls.append(call)
        self.futures.append(fut)

    def warm_up(self, timeout_s: float) -> bool:
        """Send one request (refused at once: P is NaN) and wait for its answer, bounded;
        True if it came. Not recorded."""
        done = threading.Event()
        fut = self.client.call_async(RequestSetpoint.Request(p_ref=math.nan, q_ref=0.0,
                                                             dry_run=True))
        fut.add_done_callback(lambda _f: done.set())
        if done.wait(timeout_s):
            return True
        self.client.remove_pending_request(fut)
        return False

    def close(self) -> None:
        import rclpy
        for f in self.futures:
            if not f.done():
                self.client.remove_pending_request(f)
        self._stop.set()
        self._spin.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        if self.own:
            rclpy.try_shutdown(context=self.context)


def _valid(req: LoadRequest, max_abs_power: float) -> bool:
    return (math.isfinite(req.p) and math.isfinite(req.q) and abs(req.p) <= max_abs_power
            and abs(req.q) <= max_abs_power and (req.mode == '' or req.mode in MODES))


def _check(call: _Call, *, tol: float, max_abs_power: float) -> tuple[str, str]:
    """('malformed' | 'inconsistent' | '', why) for one answered call."""
    r, req = call.response, call.request
    valid = _valid(req, max_abs_power)
    if r.refused:
        if not r.error:
            return 'malformed', 'refused without a reason'
        if r.admitted or r.scheduled:
            return 'malformed', 'refused but admitted/scheduled set'
        if valid and 'max_measurement_age' in r.error:
            # overload: the request waited so long that the measurement it would be
            # certified from is stale; refusing is the documented, consistent answer
            return '', ''
        if valid:
            return 'inconsistent', f'a valid request was refused: {r.error}'
        return '', ''
    if not valid:
        return 'inconsistent', f'invalid request [{req.p}, {req.q}, {req.mode!r}] was not refused'
    c = r.certificate
    try:
        d = certificate_from_msg(c)
    except (TypeError, ValueError) as exc:
        return 'malformed', f'certificate does not decode: {exc}'
    if not c.id:
        return 'malformed', 'certificate has no id'
    if bool(r.admitted) != bool(c.admitted):
        return 'malformed', 'response and certificate disagree on the decision'
    if req.dry_run and r.scheduled:
        return 'malformed', 'a dry run was scheduled'
    if not (c.u_min_worst <= c.u_max_worst):
        return 'malformed', f'worst-case U range [{c.u_min_worst}, {c.u_max_worst}] is empty'
    if not _same_pair(c.x_ref, (req.p, req.q)):
        return 'malformed', f'certificate is for {list(c.x_ref)}, the request was [{req.p}, {req.q}]'
    if req.mode and c.mode != req.mode:
        return 'malformed', f'certificate mode {c.mode!r}, requested {req.mode!r}'
    rep = recertify([{'seq': 0, 'p': req.p, 'q': req.q, 'refused': False,
                      'admitted': bool(r.admitted), 'scheduled': bool(r.scheduled),
                      'dry_run': req.dry_run, 'certificate': d, 'cert_id': c.id}], tol=tol)
    if not rep.ok:
        return 'inconsistent', '; '.join(rep.items[0].problems)
    return '', ''


def _same_pair(a, b) -> bool:
    return len(a) == 2 and all(math.isclose(x, y, rel_tol=1e-12, abs_tol=1e-9) for x, y in zip(a, b))


def run_load(*, clients: int, rate_hz: float, duration_s: float,
             service: str | None = None, requests=DEFAULT_REQUESTS,
             context=None, timeout_s: float = 5.0, discovery_timeout_s: float = 10.0,
             check: bool = True, tol: float = 1e-6, max_abs_power: float = 1e6,
             max_problems: int = 5, sign_key=None, namespace: str = '/inverter') -> LoadStats:
    """Send paced requests from ``clients`` concurrent clients; see the module docstring.

    Parameters
    ----------
    clients : int
        Client nodes (>= 1), each with its own executor thread and sender thread.
    rate_hz : float
        Requests per second in total (> 0), spread evenly over the clients.
    duration_s : float
        Sending time, s (> 0).
    service : str, optional
        The RequestSetpoint service (default: the suite's in namespace /inverter).
    requests : sequence of LoadRequest
        Cycled by every client (client i starts at entry i).
    context : rclpy.Context, optional
        Put every client in this context; default: one new Context per client.
    timeout_s : float
        After the last send, wait this long for outstanding responses; later = lost.
    discovery_timeout_s : float
        Wait this long for the service before starting (RuntimeError if absent).
    check : bool
        Check every response (malformed / inconsistent); False: latency only.
    max_abs_power : float
        The admission node's ``max_abs_power`` (which requests must be refused).
    sign_key : Ed25519PrivateKey, optional
        Sign every request with this key (for suite ``namespace``; the latency then
        includes signing and the admission's verification); None: unsigned.
    """
    if int(clients) < 1:
        raise ValueError(f'clients must be >= 1, got {clients!r}')
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f'rate_hz must be > 0, got {rate_hz!r}')
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f'duration_s must be > 0, got {duration_s!r}')
    if service is None:
        service = suite_names()['request_setpoint']
    requests = tuple(requests)
    if not requests:
        raise ValueError('requests must not be empty')
    clients = int(clients)
    stats = LoadStats(clients, float(rate_hz), float(duration_s))
    cs: list[_Client] = []
    try:
        for i in range(clients):
            cs.append(_Client(i, service, context, sign_key, namespace))
        deadline = time.monotonic() + discovery_timeout_s
        for c in cs:
            if not c.client.wait_for_service(timeout_sec=max(0.0, deadline - time.monotonic())):
                raise RuntimeError(f'service {service} not available within '
                                   f'{discovery_timeout_s} s')
        # Warm-up, not timed: one answered request per client. That the client sees the
        # service does not mean the server has matched the client's response reader yet;
        # a request sent before that waits for discovery (seconds, or is lost), which is
        # not the latency under load this measures.
        for c in cs:
            c.warm_up(max(0.0, deadline - time.monotonic()))
        period = clients / float(rate_hz)
        n_each = max(1, int(round(duration_s * rate_hz / clients)))
        t0 = time.perf_counter() + 0.05
        start = threading.Barrier(clients)

        def sender(i: int, c: _Client) -> None:
            start.wait()
            for k in range(n_each):
                due = t0 + (k + i / clients) * period
                delay = due - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                c.send(requests[(i + k) % len(requests)])

        threads = [threading.Thread(target=sender, args=(i, c), daemon=True)
                   for i, c in enumerate(cs)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        t_last = max((call.t_send for c in cs for call in c.calls), default=t0)
        stats.wall_s = max(t_last - t0, 1e-9)
        wait_until(lambda: all(f.done() for c in cs for f in c.futures), timeout=timeout_s,
                   period=0.01)
        time.sleep(0.02)     # let the last done-callbacks finish
        calls = [call for c in cs for call in c.calls]
    finally:
        for c in cs:
            c.close()

    stats.sent = len(calls)
    done = [c for c in calls if c.response is not None]
    stats.answered = len(done)
    stats.lost = stats.sent - stats.answered
    stats.latencies_ms = np.array([(c.t_done - c.t_send) * 1e3 for c in done], dtype=float)
    for c in done:
        r = c.response
        if r.refused:
            stats.refused += 1
            stats.refusals[r.error] += 1
        elif r.admitted:
            stats.admitted += 1
        else:
            stats.rejected += 1
        if check:
            kind, why = _check(c, tol=tol, max_abs_power=max_abs_power)
            if kind:
                setattr(stats, kind, getattr(stats, kind) + 1)
                if len(stats.problems) < max_problems:
                    stats.problems.append(f'{kind}: [{c.request.p}, {c.request.q}, '
                                          f'{c.request.mode!r}]: {why}')
    if stats.lost and len(stats.problems) < max_problems:
        stats.problems.append(f'{stats.lost} requests got no response within {timeout_s} s')
    return stats
