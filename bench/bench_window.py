"""./run bench window: what a write window costs of the paper domain (docs/device.md).

For typical device states (at rest at a reference in force, and still moving 5 or 20 control
periods after a step between two references; 20 periods is one 50 Hz poll after a write), the fraction of the paper domain
(:func:`inv_certificate.domain.paper_domain`, 9755 setpoints) admitted

* from the exact state at an exact switch step (the controller's certificate),
* over a write window of W = 0, 1, 2, 5, 20, 50 periods from the box of states
  (:func:`inv_certificate.window.window_box`, with the simulated device's register
  quantisation of 0.05 W, 0.05 var),

each with the shipped gain and period. The box does not depend on the setpoint, so each
(state, W) is one ``achievable_mask`` over the domain from the box (``x0_box``; the same
decision as ``certify``, checked here against ``certify_window`` on a sample).

``--delay RATE``: the cost of one period of computation delay over the window, a device that
exposes its state and the command in force in one snapshot (vendor model 64900, quantisation
0.005 W, 0.005 var): for the same device states (the moving ones on the delayed loop's own
trajectory, V_G held), the fraction admitted over W periods without delay under the box of
V_G, without delay under the envelope (110 V measured, RATE V/s, 0.01 V), and with the delay
under that envelope (:func:`inv_certificate.window.window_box` with ``delay=1``, then
``achievable_mask(..., delay=1)``, checked against ``certify_window`` on a sample).

``--live N``: the window itself, measured as the driver measures it, on the simulated device
in this process over Modbus TCP (the driver's link, ROS aside): N writes, each a poll, the
window certificate of the quantised value from it, one FC16 write and the read-back; the
span from the poll's device step to the read-back's, and the device's own apply step after
the poll (its truth), p50 / p99 / max in control periods.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from inv_certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_certificate.plan_proof import predict_states
from inv_certificate.envelope import GridEnvelope
from inv_certificate.window import CommandInForce, certify_window, window_box, window_envelope
from inv_core import ControlLaw, PlantParams, SampledPlant
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

WINDOWS = (0, 1, 2, 5, 20, 50)
QUANT = (0.05, 0.05)
#: references in force: the device at rest at each, and moving from one to the next
REFS = ((0.0, 0.0), (2000.0, -300.0), (4000.0, -800.0), (6000.0, -1200.0))


def _states(params):
    out = [(f'at rest at [{r[0]:g}, {r[1]:g}]', r, r) for r in REFS]
    for a, b in zip(REFS, REFS[1:]):
        xs = predict_states(params, ((0, b),), a, DEFAULT_GAIN, ts=DEFAULT_TS, steps=20)
        for j in (5, 20):
            out.append((f'moving [{a[0]:g}, {a[1]:g}] -> [{b[0]:g}, {b[1]:g}], {j} periods in',
                        b, tuple(map(float, xs[j]))))
    return out


SNAP_Q = (0.005, 0.005)


def _delayed_states(params):
    """(name, reference, x_k, x_{k-1}): at rest, and moving on the delayed loop (the command
    computed one period before from x_{k-1} under the reference), V_G held at 110 V."""
    out = [(f'at rest at [{r[0]:g}, {r[1]:g}]', r, r, r) for r in REFS]
    law, plant = ControlLaw(params, DEFAULT_GAIN), SampledPlant(params, DEFAULT_TS)
    d = 110.0 ** 2
    for a, b in zip(REFS, REFS[1:]):
        x, u_prev = a, law(a[0], a[1], a[0], a[1], d)
        traj = [x]
        for _ in range(20):
            u = law(x[0], x[1], b[0], b[1], d)
            x = plant.step(x[0], x[1], u_prev[0], u_prev[1], d)
            u_prev = u
            traj.append(x)
        for j in (5, 20):
            out.append((f'moving [{a[0]:g}, {a[1]:g}] -> [{b[0]:g}, {b[1]:g}], {j} periods in',
                        b, tuple(map(float, traj[j])), tuple(map(float, traj[j - 1]))))
    return out


def _delay_table(params, dom, rate, n_check, rng) -> None:
    """The ``--delay`` table (module docstring)."""
    env = GridEnvelope(110.0, rate, 0, 0.01)
    kinds = (('no delay, V_G box', None, 0), (f'no delay, {rate:g} V/s', env, 0),
             (f'delay 1, {rate:g} V/s', env, 1))
    rows, checked = [], 0
    t0 = time.perf_counter()
    for name, ref, x, x_prev in _delayed_states(params):
        for kname, e, delay in kinds:
            fr = []
            for w in WINDOWS:
                kw = dict(delay=1, command=CommandInForce(x_prev, ref, SNAP_Q), envelope=e) \
                    if delay else {}
                box = window_box(params, x, ref, DEFAULT_GAIN, ts=DEFAULT_TS, steps=w,
                                 quantisation=SNAP_Q, **kw)
                m = achievable_mask(params, dom, box.center, DEFAULT_GAIN, ts=DEFAULT_TS,
                                    x0_box=box.half_widths,
                                    envelope=window_envelope(e, w, delay),
                                    **({'delay': 1} if delay else {}))
                for i in rng.choice(len(dom), size=min(n_check, len(dom)), replace=False):
                    c = certify_window(params, dom[i], x, ref, DEFAULT_GAIN, ts=DEFAULT_TS,
                                       steps=w, quantisation=SNAP_Q, envelope=e, **(
                                           {'delay': 1, 'command': kw['command']}
                                           if delay else {}))
                    assert c.admitted == m[i], f'{name}, {kname}, W={w}: mask and certify differ'
                    checked += 1
                fr.append(m.mean())
            rows.append((name, kname, fr))
    dt = time.perf_counter() - t0
    head = ' | '.join(f'W = {w}' for w in WINDOWS)
    print(f'\nthe delay: fraction of the paper domain ({len(dom)} setpoints) admitted over W '
          f'periods from a snapshot (quantisation +-{SNAP_Q[0]:g} W, +-{SNAP_Q[1]:g} var); '
          f'envelope 110 V, {rate:g} V/s, 0.01 V ({checked} decisions checked against '
          f'certify_window; {dt:.1f} s)\n')
    print(f'| device state | model | {head} |')
    print('|' + '---|' * (len(WINDOWS) + 2))
    for name, kname, fr in rows:
        print(f'| {name} | {kname} | ' + ' | '.join(f'{100 * f:.2f} %' for f in fr) + ' |')
    for kname, _e, _d in kinds:
        mean = np.mean([fr for _, k, fr in rows if k == kname], axis=0)
        print(f'| **mean** | {kname} | ' + ' | '.join(f'**{100 * f:.2f} %**' for f in mean)
              + ' |')
    base = np.mean([fr for _, k, fr in rows if k == kinds[1][0]], axis=0)
    dl = np.mean([fr for _, k, fr in rows if k == kinds[2][0]], axis=0)
    print('| **delay 1 / no delay, same envelope** | | ' + ' | '.join(
        f'{100 * r:.1f} %' for r in dl / base) + ' |')


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def _live(n: int, steps: int) -> None:
    """The write window measured on the simulated device (module docstring)."""
    from inv_device.config import DeviceConfig
    from inv_device.device_server import DeviceServer
    from inv_driver.link import APPLIED, DeviceLink
    params = PlantParams()
    dev = DeviceServer(DeviceConfig(), port=0).start()
    link = DeviceLink('127.0.0.1', dev.port)
    spans, actual, admitted = [], [], 0
    targets = ((400.0, -100.0), (800.0, -200.0))
    try:
        if not link.ensure():
            raise SystemExit(f'error: the simulated device: {link.last_error}')
        for i in range(n):
            time.sleep(0.02)                                  # the next 50 Hz poll
            poll = link.poll()
            ref = poll.setpoint if None not in poll.setpoint else \
                (poll.reading.p, poll.reading.q)
            pw, qw = link.quantised(*targets[i % 2])
            c = certify_window(params, (pw, qw), (poll.reading.p, poll.reading.q), ref,
                               DEFAULT_GAIN, ts=DEFAULT_TS, steps=steps, quantisation=QUANT)
            admitted += c.admitted
            res = link.write_setpoint(pw, qw)
            if res.outcome != APPLIED:
                raise SystemExit(f'error: write {i}: {res.outcome}: {res.reason}')
            spans.append(res.readback_step - poll.step)
            actual.append(res.device_step - poll.step)
    finally:
        link.close()
        dev.stop()
    print(f'\nlive: {n} writes to the simulated device (poll, window certificate over {steps} '
          f'periods, FC16 write, read-back; {admitted} admitted), control periods of '
          f'{DEFAULT_TS * 1e3:g} ms:')
    for name, xs in (('poll step -> read-back step (the measured span)', spans),
                     ('poll step -> the device\'s own apply step (its truth)', actual)):
        print(f'  {name}: p50 {_pct(xs, .5)}, p99 {_pct(xs, .99)}, max {max(xs)}')
    inside = sum(a <= s for a, s in zip(actual, spans))
    print(f'  apply step within the measured span: {inside} of {n}')


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--check', type=int, default=40,
                    help='setpoints per row checked against certify_window (default 40)')
    ap.add_argument('--delay', type=float, default=0.0, metavar='RATE',
                    help='also the cost of one period of delay under an envelope of RATE V/s')
    ap.add_argument('--live', type=int, default=0, metavar='N',
                    help='also measure the window: N writes to the simulated device')
    ap.add_argument('--live-window', type=int, default=50, metavar='W',
                    help='the window the live writes are certified over (default 50)')
    args = ap.parse_args(argv)
    params = PlantParams()
    dom = paper_domain()
    rng = np.random.default_rng(2026)
    t0 = time.perf_counter()
    rows, checked = [], 0
    for name, ref, x in _states(params):
        exact = achievable_mask(params, dom, x, DEFAULT_GAIN, ts=DEFAULT_TS)
        fr = [exact.mean()]
        for w in WINDOWS:
            box = window_box(params, x, ref, DEFAULT_GAIN, ts=DEFAULT_TS, steps=w,
                             quantisation=QUANT)
            m = achievable_mask(params, dom, box.center, DEFAULT_GAIN, ts=DEFAULT_TS,
                                x0_box=box.half_widths)
            assert not np.any(m & ~exact), f'{name}, W={w}: the box admits what x does not'
            for i in rng.choice(len(dom), size=min(args.check, len(dom)), replace=False):
                c = certify_window(params, dom[i], x, ref, DEFAULT_GAIN, ts=DEFAULT_TS,
                                   steps=w, quantisation=QUANT)
                assert c.admitted == m[i], f'{name}, W={w}, {dom[i]}: mask and certify differ'
                checked += 1
            fr.append(m.mean())
        rows.append((name, fr))
    dt = time.perf_counter() - t0
    head = ' | '.join(['exact'] + [f'W = {w}' for w in WINDOWS])
    print(f'fraction of the paper domain ({len(dom)} setpoints) admitted; W periods of '
          f'{DEFAULT_TS * 1e3:g} ms, quantisation +-{QUANT[0]:g} W, +-{QUANT[1]:g} var '
          f'({checked} decisions checked against certify_window; {dt:.1f} s)\n')
    print(f'| device state | {head} |')
    print('|' + '---|' * (len(WINDOWS) + 2))
    for name, fr in rows:
        cells = ' | '.join(f'{100 * f:.2f} %' for f in fr)
        print(f'| {name} | {cells} |')
    mean = np.mean([fr for _, fr in rows], axis=0)
    rel = mean / mean[0]
    print('| **mean** | ' + ' | '.join(f'**{100 * f:.2f} %**' for f in mean) + ' |')
    print('| **of the exact** | ' + ' | '.join(f'{100 * r:.1f} %' for r in rel) + ' |')
    if args.delay > 0:
        _delay_table(params, dom, args.delay, max(1, args.check // 4), rng)
    if args.live:
        _live(args.live, args.live_window)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
