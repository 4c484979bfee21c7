"""Benchmark of request and setpoint signing (issue 14). Not a test.

Run: ``./run bench auth [--n N] [--load-s S] [--no-load] [--no-processes]``.

Part 1 (signing cost, no ROS). Measures, per operation, the median and p99
of: signing a request (operator CLI), verifying it with a file-backed nonce
store (admission; also with ``fsync`` per request), signing a setpoint with a
file-backed sequence counter (admission), verifying a setpoint (controller).
Baseline in the same run: one ``certify`` (mode sampled, from the origin), the
work every request already costs. The figure for the load target (p99 <= 10 ms
at 240 requests/s with signing on) is the added cost of one applied request,
all four operations in a row: its p99 against the 10 ms budget, and the
request rate one core could sustain on signing alone against 240/s.

Part 0 (the baseline of parts 2 and 3, same run): the machine's floor
(``bench/_floor.py``): gaps in a busy loop (the CPU taken from a runnable thread), and
the same load against a trivial service in its own process that refuses every request
at once: no suite can answer faster than that; parts 2 and 3 give their p99 as a ratio
to it.

Part 2 (through the nodes, the issue 14 target): a real-time in-process suite, 4 load
clients at 240 requests/s in total, unsigned and with every request signed
by the operator key (verified by the admission: signature, window, nonce
store), in the order unsigned, signed, signed, unsigned (each kind once early
and once late) in the same suite and run: request latency p50
and p99 of each against the 10 ms target, the signed/unsigned ratio, and the
process CPU time per request of each (signing and verification included; CPU
time is what a loaded machine does not distort), and the request callback's CPU time by
kind of answer. In-process, ONE executor thread runs the 1 kHz simulator and controller
and the admission: a request waits behind the loop's callbacks.

Part 3 (the deployment, ``./run up``): the same load against simulator, controller and
admission as separate processes (``inv_bringup.up``), with a throw-away key set: p50/p99
signed vs unsigned and the admission process's CPU time per request (/proc).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from inv_auth.keys import ephemeral_keyset
from inv_auth.noncestore import NonceStore
from inv_auth.sequence import SequenceCounter
from inv_auth.signed import RequestFields, SetpointFields, sign
from inv_auth.verifiers import NonceVerifier, SetpointVerifier
from inv_certificate.certificate import certify
from inv_core import PlantParams

K = ((0.08, 0.06), (-0.02, 0.16))
BUDGET_S = 10e-3
RATE = 240.0


def _load1() -> float:
    """The 1-minute load average (NaN where the OS has none)."""
    import os
    try:
        return os.getloadavg()[0]
    except OSError:
        return float('nan')


def _stats(times):
    a = np.asarray(times)
    return float(np.median(a)), float(np.percentile(a, 99))


def _fmt(name, times, base=None):
    med, p99 = _stats(times)
    rel = f'; {med / base:.2f}x a certify' if base else ''
    return f'  {name:<44} median {med * 1e6:7.1f} us, p99 {p99 * 1e6:7.1f} us{rel}'


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench auth', description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=3000, help='operations per figure (default 3000)')
    ap.add_argument('--load-s', type=float, default=10.0,
                    help='seconds per load run in part 2 (default 10)')
    ap.add_argument('--rate', type=float, default=RATE, help='requests/s in part 2 (default 240)')
    ap.add_argument('--clients', type=int, default=4, help='load clients in part 2 (default 4)')
    ap.add_argument('--no-load', action='store_true', help='part 1 only (no ROS)')
    ap.add_argument('--no-processes', action='store_true',
                    help='skip part 3 (the suite as separate processes, as ./run up)')
    ap.add_argument('--domain', type=int, default=None, metavar='N',
                    help='ROS domain id for part 2 (default: a free one, reserved)')
    a = ap.parse_args(argv)
    n = max(100, a.n)
    params = PlantParams()
    with tempfile.TemporaryDirectory(prefix='inv-bench-auth-') as tmp:
        ks = ephemeral_keyset(Path(tmp) / 'keys')
        store = NonceStore(Path(tmp) / 'nonces')
        store_sync = NonceStore(Path(tmp) / 'nonces-fsync', fsync=True)
        counter = SequenceCounter(Path(tmp) / 'seq')
        rv = NonceVerifier(RequestFields, ks.trusted(), 10.0, store, namespace='/inverter')
        rv_sync = NonceVerifier(RequestFields, ks.trusted(), 10.0, store_sync,
                                namespace='/inverter')
        sv = SetpointVerifier(ks.admission.public_key(), 1.0, namespace='/inverter',
                              pairing_token='bench')

        certify(params, (500.0, 0.0), (0.0, 0.0), K)
        t_cert = []
        for _ in range(min(n, 1000)):
            t = time.perf_counter()
            certify(params, (500.0, 0.0), (0.0, 0.0), K)
            t_cert.append(time.perf_counter() - t)
        base = statistics.median(t_cert)

        t_sign, t_verify, t_verify_sync, t_ssign, t_sverify, t_total = [], [], [], [], [], []
        refused = 0
        t_cpu = []
        for i in range(n):
            c0 = time.thread_time()
            t0 = time.perf_counter()
            sr = sign(ks.operator, RequestFields(3000.0 + i, -600.0, 'sampled'))
            t1 = time.perf_counter()
            r = rv.verify(sr.fields, sr.key_id, sr.signature, time.time_ns())
            t2 = time.perf_counter()
            f = SetpointFields.single(namespace='/inverter', pairing_token='bench',
                                      certificate_id=f'c{i}', admitted=True, run_id=1,
                                      start_step=20 + i, p_ref=3000.0 + i, q_ref=-600.0,
                                      gain=(0.08, 0.06, -0.02, 0.16), ts=1e-3, params=params,
                                      request_key_id=sr.key_id, request_nonce=sr.fields.nonce)
            ss = sign(ks.admission, f, counter=counter)
            t3 = time.perf_counter()
            s = sv.verify(ss.fields, ss.key_id, ss.signature, time.time_ns())
            t4 = time.perf_counter()
            t_cpu.append(time.thread_time() - c0)
            refused += (r is not None) + (s is not None)
            t_sign.append(t1 - t0)
            t_verify.append(t2 - t1)
            t_ssign.append(t3 - t2)
            t_sverify.append(t4 - t3)
            t_total.append(t4 - t0)
        for i in range(min(n, 300)):
            sr = sign(ks.operator, RequestFields(1.0 + i, 0.0))
            t = time.perf_counter()
            refused += rv_sync.verify(sr.fields, sr.key_id, sr.signature, time.time_ns()) is not None
            t_verify_sync.append(time.perf_counter() - t)
        store.close()
        store_sync.close()

    print(f'signing cost, {n} requests (Ed25519 via cryptography/OpenSSL); baseline certify '
          f'(sampled, from the origin): median {base * 1e6:.1f} us')
    print(_fmt('sign request (operator CLI)', t_sign, base))
    print(_fmt('verify request + nonce store (admission)', t_verify, base))
    print(_fmt('  same, fsync per request', t_verify_sync, base))
    print(_fmt('sign setpoint + sequence (admission)', t_ssign, base))
    print(_fmt('verify setpoint (controller)', t_sverify, base))
    med, p99 = _stats(t_total)
    mean = float(np.mean(t_total))
    capacity = 1.0 / mean
    ok_p99 = p99 <= 0.1 * BUDGET_S
    ok_rate = capacity >= 10 * RATE
    print(_fmt('one applied request, all four', t_total, base))
    print(_fmt('  same, CPU time of the thread (load-robust)', t_cpu, base))
    print(f'  p99 {p99 * 1e3:.3f} ms of the {BUDGET_S * 1e3:g} ms budget ({p99 / BUDGET_S:.1%}; '
          f'target <= 10 %) {"PASS" if ok_p99 else "FAIL"}')
    cmed, cp99 = _stats(t_cpu)
    print(f'  CPU time (load-robust): p99 {cp99 * 1e3:.3f} ms of the budget ({cp99 / BUDGET_S:.1%}; '
          f'target <= 10 %) {"PASS" if cp99 <= 0.1 * BUDGET_S else "FAIL"}; one core at this CPU '
          f'cost: {1.0 / float(np.mean(t_cpu)):.0f} applied requests/s')
    print(f'  one core signs and verifies {capacity:.0f} applied requests/s = '
          f'{capacity / RATE:.0f}x the {RATE:g}/s load (target >= 10x) '
          f'{"PASS" if ok_rate else "FAIL"}')
    print(f'  refused during the run: {refused} (expected 0) {"PASS" if not refused else "FAIL"}')
    ok1 = ok_p99 and ok_rate and not refused
    if a.no_load:
        return 0 if ok1 else 1
    ok2 = _load_part(a)
    ok3 = True if a.no_processes else _process_part(a)
    return 0 if ok1 and ok2 and ok3 else 1


def _load_part(a) -> bool:
    """Part 2: request latency through the nodes, signed vs unsigned, same suite and run."""
    from inv_bringup.isolation import DomainBusy, DomainReservation, isolate_env
    try:
        with DomainReservation(a.domain) as domain:
            isolate_env(domain)
            _floor_part(a)
            return _load_runs(a, domain)
    except (DomainBusy, RuntimeError, ValueError) as exc:
        print(f'error: part 2: {exc}', file=sys.stderr)
        return False


#: The machine's floor measured in this run (``_floor_part``): echo p99 (ms), CPU gaps.
FLOOR: dict = {}


def _floor_part(a) -> None:
    """The baseline of parts 2 and 3, in the same run: what this machine allows at all."""
    from _floor import cpu_gaps, echo_load, format_gaps
    gaps = cpu_gaps(3.0)
    sts = echo_load(clients=a.clients, rate_hz=a.rate, duration_s=a.load_s, runs=2)
    lat = np.concatenate([st.latencies_ms for st in sts])
    FLOOR['echo_p50'] = float(np.percentile(lat, 50)) if lat.size else float('nan')
    FLOOR['echo_p99'] = float(np.percentile(lat, 99)) if lat.size else float('nan')
    print(f'\n0. the machine\'s floor (the baseline of parts 2 and 3): {format_gaps(gaps)}; '
          f'a trivial RequestSetpoint service in its own process that refuses every request '
          f'at once (bench/_floor.py), the same load ({a.clients} clients, {a.rate:g}/s, '
          f'{a.load_s:g} s, twice): p50 {FLOOR["echo_p50"]:.2f} ms, p99 {FLOOR["echo_p99"]:.2f} '
          f'ms ({sum(st.lost for st in sts)} lost); a suite cannot answer faster than this',
          flush=True)


def _vs_floor(p99: float) -> str:
    e = FLOOR.get('echo_p99')
    return f', {p99 / e:.2f}x the echo floor' if e and e == e else ''


def _load_runs(a, domain) -> bool:
    import os

    from inv_bringup.load import run_load
    from inv_bringup.suite import Suite, SuiteConfig
    load = _load1()
    print(f'\n2. through the nodes: real-time suite, {a.clients} clients, {a.rate:g} requests/s '
          f'in total, {a.load_s:g} s per run, unsigned, signed, signed, unsigned (ROS domain '
          f'{domain}; load average {load:.1f} on {os.cpu_count()} cores'
          f'{": LOADED, wall-clock figures are not the quiet-machine target" if load > 1.0 else ""})',
          flush=True)
    runs = {False: [], True: []}
    # where the time goes: the admission's request callback and its signature check, in
    # CPU time of the executor thread (what a loaded machine does not inflate much)
    from inv_admission import authorization
    cb_cpu, auth_cpu = {False: [], True: []}, {False: [], True: []}
    kind_cpu = {}             # (signed, kind of answer) -> CPU times of the callback
    mode = [False]
    check = authorization.check_request

    def timed_check(auth, request):
        t = time.thread_time()
        try:
            return check(auth, request)
        finally:
            auth_cpu[mode[0]].append(time.thread_time() - t)
    with Suite(SuiteConfig(mode='realtime', executor='events',
                           grid={'kind': 'random_walk', 'sigma': 0.05, 'seed': 2})) as suite:
        srv = next(x for x in suite.admission.services
                   if x.srv_name.endswith('request_setpoint'))
        callback = srv.callback

        def timed_callback(req, resp):
            t = time.thread_time()
            try:
                return callback(req, resp)
            finally:
                dt = time.thread_time() - t
                cb_cpu[mode[0]].append(dt)
                kind_cpu.setdefault((mode[0], _kind(req, resp)), []).append(dt)
        srv.callback = timed_callback
        authorization.check_request = timed_check
        time.sleep(1.0)
        try:
            # U S S U: each kind runs once early and once late in the same suite
            for signed in (False, True, True, False):
                mode[0] = signed
                c0 = time.process_time()
                st = run_load(clients=a.clients, rate_hz=a.rate, duration_s=a.load_s,
                              sign_key=suite.keys.operator if signed else None,
                              namespace=suite.namespace)
                cpu = time.process_time() - c0
                runs[signed].append((st, cpu))
                print(f'   {"signed  " if signed else "unsigned"} run: {st.summary()}',
                      flush=True)
        finally:
            authorization.check_request = check
            srv.callback = callback
    ok_all = True
    p99s = {}
    for signed in (False, True):
        lat = np.concatenate([st.latencies_ms for st, _ in runs[signed]])
        answered = sum(st.answered for st, _ in runs[signed])
        cpu_ms = 1e3 * sum(c for _, c in runs[signed]) / max(1, answered)
        ok_runs = all(st.ok for st, _ in runs[signed])
        ok_all = ok_all and ok_runs
        p50, p99 = (float(np.percentile(lat, q)) if lat.size else float('nan') for q in (50, 99))
        p99s[signed] = p99
        verdict = 'PASS' if p99 <= BUDGET_S * 1e3 else 'FAIL'
        print(f'   {"signed   (operator key)" if signed else "unsigned (baseline)    "}: '
              f'p50 {p50:7.2f} ms (target <= 10 ms {"PASS" if p50 <= 10 else "FAIL"}), '
              f'p99 {p99:7.2f} ms (target <= 10 ms {verdict}{_vs_floor(p99)}), {lat.size} '
              f'answered, process CPU {cpu_ms:.3f} ms/request')
    print(f'   signed / unsigned p99: {p99s[True] / max(p99s[False], 1e-9):.2f}x; responses '
          f'well-formed, consistent, none lost: {"yes" if ok_all else "NO"}')
    print('   where the time goes (CPU time of the admission\'s executor thread per request):')
    for signed in (False, True):
        cb = np.asarray(cb_cpu[signed]) * 1e3
        au = np.asarray(auth_cpu[signed]) * 1e3
        if cb.size and au.size:
            print(f'     {"signed  " if signed else "unsigned"}: request callback p50 '
                  f'{np.median(cb):.3f} ms, p99 {np.percentile(cb, 99):.3f} ms, mean '
                  f'{cb.mean():.3f} ms; of it the signature check p50 {np.median(au):.3f} ms, '
                  f'p99 {np.percentile(au, 99):.3f} ms ({au.sum() / cb.sum():.0%} of the '
                  'callback CPU)')
    print('     by kind of request (all dry runs; CPU time of the callback, ms):')
    for (signed, kind), ts_ in sorted(kind_cpu.items()):
        v = np.asarray(ts_) * 1e3
        print(f'       {"signed  " if signed else "unsigned"} {kind:<24} n {v.size:5d}: p50 '
              f'{np.median(v):.3f}, p99 {np.percentile(v, 99):.3f}, mean {v.mean():.3f}')
    print('     the in-process suite is not the deployment: its ONE executor thread runs the '
          'simulator and controller at 1 kHz and the admission (one process, one GIL), so a '
          'request waits behind up to ~2000 loop callbacks/s; part 3 measures separate '
          'processes (./run up)')
    return ok_all


def _kind(req, resp) -> str:
    """What the admission did with one request (for the CPU breakdown)."""
    if resp.refused:
        return 'refused' if not resp.auth_code else 'refused (auth)'
    if resp.admitted:
        return 'admitted' + (' dry run' if req.dry_run else '')
    return 'rejected + suggestion' if resp.has_suggestion else 'rejected'


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU time (s) of process ``pid`` so far (Linux /proc), NaN if unknown."""
    import os
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return float('nan')


def _process_part(a) -> bool:
    """Part 3: the same load against the suite as separate processes (as ``./run up``)."""
    import os

    from inv_bringup.isolation import DomainBusy, DomainReservation, isolate_env
    from inv_bringup.load import run_load
    from inv_bringup.scenario import config_gain
    from inv_bringup.up import node_commands, start, stop
    load = _load1()
    print(f'\n3. separate processes (as ./run up: simulator, controller, admission each its own '
          f'process and executor), {a.clients} clients, {a.rate:g} requests/s, {a.load_s:g} s per '
          f'run, unsigned, signed, signed, unsigned (load average {load:.1f}'
          f'{": LOADED" if load > 1.0 else ""})', flush=True)
    runs = {False: [], True: []}
    try:
        with DomainReservation(a.domain) as domain, \
                tempfile.TemporaryDirectory(prefix='inv-bench-auth-up-') as tmp:
            isolate_env(domain)
            ks = ephemeral_keyset(Path(tmp) / 'keys')
            env = {**os.environ, **ks.env()}
            gain, ts = config_gain()
            cmds = node_commands(gain=gain, ts=ts, grid={'kind': 'random_walk'})
            procs = start(cmds, env=env, timeout=90.0)
            try:
                time.sleep(1.0)
                for signed in (False, True, True, False):
                    c0 = _proc_cpu_s(procs['admission'].pid)
                    st = run_load(clients=a.clients, rate_hz=a.rate, duration_s=a.load_s,
                                  sign_key=ks.operator if signed else None)
                    cpu = _proc_cpu_s(procs['admission'].pid) - c0
                    runs[signed].append((st, cpu))
                    print(f'   {"signed  " if signed else "unsigned"} run: {st.summary()}',
                          flush=True)
            finally:
                codes = stop(procs)
                if any(c not in (0, -2, 130) for c in codes.values()):
                    print(f'   node exit codes: {codes}')
    except (DomainBusy, RuntimeError, ValueError) as exc:
        print(f'error: part 3: {exc}', file=sys.stderr)
        return False
    ok_all = True
    for signed in (False, True):
        lat = np.concatenate([st.latencies_ms for st, _ in runs[signed]])
        answered = sum(st.answered for st, _ in runs[signed])
        cpu_ms = 1e3 * sum(c for _, c in runs[signed]) / max(1, answered)
        ok_all = ok_all and all(st.ok for st, _ in runs[signed])
        p50, p99 = (float(np.percentile(lat, q)) if lat.size else float('nan') for q in (50, 99))
        print(f'   {"signed   (operator key)" if signed else "unsigned (baseline)    "}: '
              f'p50 {p50:7.2f} ms (target <= 10 ms {"PASS" if p50 <= 10 else "FAIL"}), '
              f'p99 {p99:7.2f} ms (target <= 10 ms {"PASS" if p99 <= BUDGET_S * 1e3 else "FAIL"}'
              f'{_vs_floor(p99)}), '
              f'{lat.size} answered, admission process CPU {cpu_ms:.3f} ms/request '
              '(its 1 kHz measurement subscription included)')
    print(f'   responses well-formed, consistent, none lost: {"yes" if ok_all else "NO"}')
    return ok_all


if __name__ == '__main__':
    sys.exit(main())
