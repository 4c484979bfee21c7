"""Benchmark of request and setpoint signing (issue 14). Not a test.

Run: ``./run bench auth [--n N]``. Measures, per operation, the median and p99
of: signing a request (operator CLI), verifying it with a file-backed nonce
store (admission; also with ``fsync`` per request), signing a setpoint with a
file-backed sequence counter (admission), verifying a setpoint (controller).
Baseline in the same run: one ``certify`` (mode sampled, from the origin), the
work every request already costs. The figure for the load target (p99 <= 10 ms
at 240 requests/s with signing on) is the added cost of one applied request,
all four operations in a row: its p99 against the 10 ms budget, and the
request rate one core could sustain on signing alone against 240/s.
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
from inv_auth.request_auth import RequestFields, RequestVerifier, sign_request
from inv_auth.setpoint_auth import SequenceCounter, SetpointFields, SetpointVerifier, sign_setpoint
from inv_certificate.certificate import certify
from inv_core import PlantParams

K = ((0.08, 0.06), (-0.02, 0.16))
BUDGET_S = 10e-3
RATE = 240.0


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
    a = ap.parse_args(argv)
    n = max(100, a.n)
    params = PlantParams()
    with tempfile.TemporaryDirectory(prefix='inv-bench-auth-') as tmp:
        ks = ephemeral_keyset(Path(tmp) / 'keys')
        store = NonceStore(Path(tmp) / 'nonces')
        store_sync = NonceStore(Path(tmp) / 'nonces-fsync', fsync=True)
        counter = SequenceCounter(Path(tmp) / 'seq')
        rv = RequestVerifier(ks.trusted(), 10.0, store, namespace='/inverter')
        rv_sync = RequestVerifier(ks.trusted(), 10.0, store_sync, namespace='/inverter')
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
        for i in range(n):
            t0 = time.perf_counter()
            sr = sign_request(ks.operator, RequestFields(3000.0 + i, -600.0, 'sampled'))
            t1 = time.perf_counter()
            r = rv.verify(sr.fields, sr.key_id, sr.signature, time.time_ns())
            t2 = time.perf_counter()
            f = SetpointFields.single(namespace='/inverter', pairing_token='bench',
                                      certificate_id=f'c{i}', admitted=True, run_id=1,
                                      start_step=20 + i, p_ref=3000.0 + i, q_ref=-600.0,
                                      gain=(0.08, 0.06, -0.02, 0.16), ts=1e-3, params=params,
                                      request_key_id=sr.key_id, request_nonce=sr.fields.nonce)
            ss = sign_setpoint(ks.admission, f, counter=counter)
            t3 = time.perf_counter()
            s = sv.verify(ss.fields, ss.key_id, ss.signature, time.time_ns())
            t4 = time.perf_counter()
            refused += (r is not None) + (s is not None)
            t_sign.append(t1 - t0)
            t_verify.append(t2 - t1)
            t_ssign.append(t3 - t2)
            t_sverify.append(t4 - t3)
            t_total.append(t4 - t0)
        for i in range(min(n, 300)):
            sr = sign_request(ks.operator, RequestFields(1.0 + i, 0.0))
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
    print(f'  p99 {p99 * 1e3:.3f} ms of the {BUDGET_S * 1e3:g} ms budget ({p99 / BUDGET_S:.1%}; '
          f'target <= 10 %) {"PASS" if ok_p99 else "FAIL"}')
    print(f'  one core signs and verifies {capacity:.0f} applied requests/s = '
          f'{capacity / RATE:.0f}x the {RATE:g}/s load (target >= 10x) '
          f'{"PASS" if ok_rate else "FAIL"}')
    print(f'  refused during the run: {refused} (expected 0) {"PASS" if not refused else "FAIL"}')
    return 0 if ok_p99 and ok_rate and not refused else 1


if __name__ == '__main__':
    sys.exit(main())
