"""./run admit --p W --q VAR [--mode M] [--dry-run] [--plan]: ask a running suite for a setpoint.

It joins the suite of ``./run up`` (ROS domain and namespace from its state
file; ``--domain``/``--namespace``/``--state`` override), asks the admission
service, and for a scheduled setpoint waits (``--ack-timeout``) for the
controller's SetpointAck of the certificate: the controller re-verifies from
its own state at the switch step and has the final word. With ``--plan``, a
setpoint rejected as one step is answered with a certified transition plan
(printed: segments, duration, proof summary); the controller acks when the plan
starts and once more at its end (completed, or stopped with the reason), and
the command waits for that final ack.

Exit status: 0 applied by the controller (or admitted, for a dry run); 1
rejected, admitted but not applied, or refused by the controller; 2 error (no
suite answering, no ack within the timeout, an invalid request, bad arguments).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from inv_bringup import admit_fleet
from inv_bringup.cli_kinds import resolve_kind
from inv_bringup.isolation import isolate_env, resolve_join
from inv_bringup.key_setup import operator_key
from inv_bringup.names import check_namespace, suite_names
from inv_core.waiting import wait_until
from inv_ros.topics import DEFAULT_NAMESPACE
from inv_auth.signed import RequestFields, sign_message

__all__ = ['main', 'parser', 'run', 'format_response']

EXIT_ADMITTED, EXIT_REJECTED, EXIT_ERROR = 0, 1, 2


def format_response(p: float, q: float, resp, *, dry_run: bool = False,
                    plan: bool = False) -> str:
    """Readable multi-line report of a RequestSetpoint response (the final outcome, with
    the controller's ack, is :func:`format_outcome`). ``plan``: the request asked for a
    plan (else a one-step rejection whose steady state is admissible points to ``--plan``)."""
    lines = [f'request: P_ref = {p:g} W, Q_ref = {q:g} var']
    if resp.refused:
        lines.append(f'REFUSED: {resp.error}')
        return '\n'.join(lines)
    c = resp.certificate
    verdict = 'ADMITTED' if resp.admitted else 'REJECTED'
    if not resp.admitted:
        state = ''
    elif dry_run:
        state = ' (dry run: not applied)'
    elif scheduled(resp):
        state = f' and scheduled for step {c.start_step} (the controller has the final word)'
    else:
        state = ' but not applied'
    lines.append(f'{verdict}{state} (certificate {c.id}, mode {c.mode})')
    lines.append(f'  {c.reason}')
    if resp.error:
        lines.append(f'  note: {resp.error}')
    lines.append(f'  worst-case U over the trajectory and every V_G: [{c.u_min_worst:.3f}, '
                 f'{c.u_max_worst:.3f}] V; limits [{c.params.u_min:g}, {c.params.u_max:g}] V; '
                 f'margins {c.margin_lower:+.3f} V (lower), {c.margin_upper:+.3f} V (upper)')
    if c.binding_step >= 0:
        lines.append(f'  binding: {c.binding_limit} limit at step {c.binding_step} '
                     f'({c.binding_time * 1e3:.1f} ms) with V_G = {c.binding_vg:.2f} V')
    if c.has_witness:
        at = f'step {c.witness_step} ({c.witness_time * 1e3:.1f} ms)' if c.witness_step >= 0 \
            else 'steady state'
        lines.append(f'  witness: at {at} with V_G held at {c.witness_vg:.2f} V, U = '
                     f'{c.witness_u:.3f} V crosses the {c.witness_limit} limit')
    lines.append(f'  from x0 = [{c.x0[0]:.2f}, {c.x0[1]:.2f}] at step {c.start_step}, K = '
                 f'[[{c.gain[0]:g}, {c.gain[1]:g}], [{c.gain[2]:g}, {c.gain[3]:g}]], '
                 f'ts = {c.ts * 1e3:g} ms, horizon {c.horizon_steps} steps, tail bound '
                 f'{c.tail_bound:.2e} V, computed in {c.compute_time_s * 1e6:.0f} us')
    if len(c.solver_status):
        lines.append(f'  solver statuses (P1, P2): {", ".join(c.solver_status)}; multipliers '
                     f'{", ".join(f"{v:.4g}" for v in c.multipliers)}')
    steady = _steady_range(c)
    steady_bad = steady is not None and not resp.admitted and \
        not (steady[0] >= c.params.u_min and steady[1] <= c.params.u_max)
    if steady_bad:
        lines.append(f'  the steady state of [{p:g}, {q:g}] itself is outside the limits '
                     f'(U in [{steady[0]:.3f}, {steady[1]:.3f}] V over V_G): it is '
                     'inadmissible from every state')
    if not resp.admitted and not plan and steady is not None and not steady_bad:
        lines.append(f'  the steady state of [{p:g}, {q:g}] is admissible, only the one-step '
                     'transient is not: a certified transition plan may reach it (ask again '
                     'with --plan)')
    if resp.has_suggestion:
        if steady_bad:
            lines.append(f'  SUGGESTION: [{resp.suggested_p:.1f}, {resp.suggested_q:.1f}] '
                         '(nearest steady-admissible point, admitted from this state)')
        else:
            lines.append(f'  SUGGESTION: [{resp.suggested_p:.1f}, {resp.suggested_q:.1f}] is '
                         'admitted (furthest point toward the request)')
    return '\n'.join(lines)


def scheduled(resp) -> bool:
    """Whether the response sent the setpoint to the controller for its switch step."""
    return bool(resp.scheduled)


def _steady_range(c):
    """(lo, hi) steady-state U of the certificate message, V, or None."""
    lo, hi = float(c.steady_u_min), float(c.steady_u_max)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return None
    return lo, hi


def format_outcome(resp, dry_run: bool, ack, ack_timeout: float) -> tuple[str, int]:
    """(final line, exit status) from the response and the controller's ack (or None)."""
    if resp.refused:
        return f'outcome: REFUSED by the admission node: {resp.error}', EXIT_ERROR
    if not resp.admitted:
        return 'outcome: REJECTED: not applied', EXIT_REJECTED
    if dry_run:
        return 'outcome: ADMITTED (dry run): not applied', EXIT_ADMITTED
    if not scheduled(resp):
        why = f': {resp.error}' if resp.error else ''
        return f'outcome: admitted but NOT APPLIED (not sent to the controller){why}', \
            EXIT_REJECTED
    if ack is None:
        return (f'outcome: UNKNOWN: no ack from the controller within {ack_timeout:g} s '
                f'(scheduled for step {resp.certificate.start_step}; see setpoint_ack)'), \
            EXIT_ERROR
    if ack.accepted:
        return f'outcome: APPLIED by the controller at step {ack.applied_step}', EXIT_ADMITTED
    return f'outcome: REFUSED by the controller: {ack.reason}', EXIT_REJECTED


def format_plan(resp, ts: float) -> str:
    """The plan part of a response (``--plan``): status, segments, duration, proof summary."""
    st = resp.plan_status or 'none'
    lines = [f'plan: {st}']
    segs = list(resp.segments)
    if resp.plan_status == 'unreachable':
        lines.append('  the target is not steady-admissible: no plan reaches it'
                     + ('; plan to the suggestion:' if segs else ''))
    elif resp.plan_status == 'not_found':
        lines.append('  the target is steady-admissible but no plan was found (see the reason)')
    if segs:
        dur = int(resp.plan_duration_steps)
        lines.append(f'  {len(segs)} segment(s), last switch {dur} step(s) '
                     f'({dur * ts * 1e3:.1f} ms) after the plan start; every hold certified: '
                     f'{"yes" if resp.plan_holds_admitted else "no"}')
        show = segs if len(segs) <= 12 else segs[:6] + [None] + segs[-5:]
        for g in show:
            if g is None:
                lines.append(f'    ... ({len(segs) - 11} more)')
            else:
                lines.append(f'    step {int(g.start_step):4d}: [{g.p_ref:9.1f}, {g.q_ref:8.1f}]')
    if resp.plan_status == 'planned':
        c = resp.certificate
        lines.append(f'  proof: every step of every segment and the tail, every V_G in '
                     f'[{c.params.vg_min:g}, {c.params.vg_max:g}] V held per step: U in '
                     f'[{c.u_min_worst:.3f}, {c.u_max_worst:.3f}] V (limits '
                     f'[{c.params.u_min:g}, {c.params.u_max:g}] V), computed in '
                     f'{c.compute_time_s * 1e3:.1f} ms')
    return '\n'.join(lines)


def format_plan_outcome(resp, started, final, timeout: float) -> tuple[str, int]:
    """(final lines, exit status) of a plan from the controller's start and final acks."""
    lines = []
    if started is not None:
        lines.append(f'plan {"STARTED" if started.accepted else "REFUSED"} by the controller at '
                     f'step {started.applied_step}' + ('' if started.accepted else
                                                      f': {started.reason}'))
        if not started.accepted:
            return '\n'.join(lines + ['outcome: REFUSED by the controller']), EXIT_REJECTED
    if final is None:
        lines.append(f'outcome: UNKNOWN: no final ack of the plan within {timeout:g} s '
                     '(see setpoint_ack)')
        return '\n'.join(lines), EXIT_ERROR
    if final.accepted:
        lines.append(f'outcome: PLAN COMPLETED by the controller: the target is in force from '
                     f'step {final.applied_step}')
        return '\n'.join(lines), EXIT_ADMITTED
    lines.append(f'outcome: PLAN STOPPED by the controller at step {final.applied_step}: '
                 f'{final.reason}')
    return '\n'.join(lines), EXIT_REJECTED


def _strict_json(v):
    """``v`` with every non-finite float as ``None`` (JSON has no NaN or infinity: a strict
    parser such as ``jq`` refuses them)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _strict_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_strict_json(x) for x in v]
    return v


#: kind -> {dest: default} of the options only it takes, and of ``--timeout`` (every kind
#: takes it, with a default of its own); :mod:`inv_bringup.cli_kinds`.
KINDS = {
    'suite': {'mode': '', 'ack_timeout': 5.0, 'namespace': DEFAULT_NAMESPACE, 'service': None,
              'json': False, 'no_plot': False, 'timeout': 5.0},
    'fleet': {'timeout': 30.0},
}
#: how an error message names each kind
LABEL = {'suite': 'one suite', 'fleet': '--fleet'}


def parser() -> argparse.ArgumentParser:
    """``./run admit``: whom to ask is a mutually exclusive group (nothing: the suite of
    ``./run up``; ``--fleet``: the dispatcher of ``./run up --fleet``,
    :mod:`inv_bringup.admit_fleet`), then the options every kind takes, then each kind's."""
    ap = argparse.ArgumentParser(prog='./run admit', description=__doc__.splitlines()[0])
    whom = ap.add_mutually_exclusive_group()      # whom to ask; default: one suite
    whom.add_argument('--fleet', action='store_true',
                      help="ask the fleet's dispatcher (./run up --fleet) for a fleet total: "
                           'the split and every certificate (docs/fleet.md)')
    ap.add_argument('--p', type=float, required=True, help='P_ref, W (a fleet: P_total)')
    ap.add_argument('--q', type=float, required=True, help='Q_ref, var (a fleet: Q_total)')
    ap.add_argument('--dry-run', action='store_true', help='certify only, do not apply')
    ap.add_argument('--plan', action='store_true', help='when one step is not admitted, ask '
                    'for a certified transition plan (and wait for its final ack; a fleet: '
                    'each admission plans its own share)')
    ap.add_argument('--timeout', type=float, default=None, metavar='S',
                    help='seconds to wait for the admission service and its answer (default '
                         '5; a fleet: the dispatcher, default 30)')
    ap.add_argument('--domain', type=int, default=None, metavar='N',
                    help='ROS domain id (default: from the state file of ./run up, else '
                         '$ROS_DOMAIN_ID, else 0)')
    ap.add_argument('--state', default=None, metavar='FILE',
                    help='state file of ./run up (default .setup/up/<namespace>.json; a '
                         'fleet: .setup/up/fleet.json)')
    ap.add_argument('--keys', default=None, metavar='DIR',
                    help='key directory whose operator.key signs the request (default '
                         '$INV_KEYS_DIR, else ~/.config/inv-suite/keys; see ./run keys)')
    ap.add_argument('--key', default=None, metavar='FILE',
                    help='operator private key file (default $INV_OPERATOR_KEY, else '
                         'DIR/operator.key)')
    one = ap.add_argument_group('one suite (without --fleet)')
    one.add_argument('--mode', default=None, help='steady | sampled | continuous | paper '
                     '(default: the node\'s)')
    one.add_argument('--ack-timeout', type=float, default=None, metavar='S',
                     help='seconds to wait for the controller\'s ack of a scheduled setpoint '
                          '(default 5)')
    one.add_argument('--namespace', default=None, metavar='NS',
                     help='namespace of the suite (default /inverter; read from the state '
                          'file of ./run up)')
    one.add_argument('--service', default=None, metavar='NAME',
                     help='admission service (default: the suite\'s in its namespace)')
    one.add_argument('--json', action='store_true', default=None,
                     help='stdout: one JSON object (the request, the certificate, the outcome '
                          'and exit status); the human-readable lines go to stderr')
    one.add_argument('--no-plot', action='store_true', default=None,
                     help='no text plot of the predicted worst-case U envelope')
    return ap


def main(argv=None) -> int:
    """``./run admit [--fleet] ...``: the exit status (argument errors: EXIT_ERROR)."""
    ap = parser()
    try:
        args = ap.parse_args(argv)
        resolve_kind(ap, args, 'fleet' if args.fleet else 'suite', KINDS, LABEL, ('timeout',))
    except SystemExit as exc:
        return EXIT_ERROR if exc.code else 0
    return admit_fleet.run(args) if args.kind == 'fleet' else run(args)


def run(args) -> int:
    """Ask the suite (``args``: :func:`parser`'s, resolved for one suite); the exit status."""
    for name in ('timeout', 'ack_timeout'):
        v = getattr(args, name)
        if not (math.isfinite(v) and 0 < v <= 3600):
            print(f'error: --{name.replace("_", "-")} must be in (0, 3600] s, got {v:g}',
                  file=sys.stderr)
            return EXIT_ERROR
    try:
        domain, ns, source = resolve_join(args.domain, check_namespace(args.namespace),
                                          args.state)
        names = suite_names(ns)
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_ERROR
    service = args.service or names['request_setpoint']
    try:
        key = operator_key(args.keys, args.key, dry_run=args.dry_run)
    except ValueError as exc:              # KeyFileError: one line naming the file
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_ERROR
    isolate_env(domain)
    out = sys.stderr if args.json else sys.stdout     # --json: stdout is JSON only
    print(f'ROS domain {domain} ({source}), namespace {ns}', file=out, flush=True)
    report = {'request': {'p_ref': args.p, 'q_ref': args.q, 'mode': args.mode,
                          'dry_run': args.dry_run, 'plan': args.plan},
              'namespace': ns, 'domain': domain}

    def done(line: str, code: int) -> int:
        print(line, file=out)
        if args.json:
            report.update(outcome=line.splitlines()[-1], exit_status=code)
            print(json.dumps(_strict_json(report), indent=1, allow_nan=False))
        return code

    def fail(message: str) -> int:
        """An error (exit 2): the line on stderr; with --json also the report, with it."""
        print(f'error: {message}', file=sys.stderr)
        if args.json:
            report.update(error=message, outcome=f'error: {message}', exit_status=EXIT_ERROR)
            print(json.dumps(_strict_json(report), indent=1, allow_nan=False))
        return EXIT_ERROR

    import threading

    # ROS (and its message types) only to ask: the format_* above import without it
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile
    # on demand: the interfaces (rclpy type support) after the arguments are checked
    from inv_interfaces.msg import SetpointAck
    from inv_interfaces.srv import RequestSetpoint
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node(f'admit_cli_{os.getpid()}', context=ctx)
    try:
        acks = {}
        got_ack = threading.Event()
        want = {'id': None}

        plan_acks = {}

        def final_for(cid) -> bool:
            """The ack that ends the wait for ``cid`` came (a plan: its final one)."""
            if cid not in acks:
                return False
            if not want.get('plan'):
                return True
            st = plan_acks.get((cid, 'started'))
            return (st is not None and not st.accepted) or (cid, 'completed') in plan_acks \
                or (cid, 'stopped') in plan_acks

        def on_ack(msg):
            acks.setdefault(msg.certificate_id, msg)
            if msg.plan_phase:
                plan_acks.setdefault((msg.certificate_id, msg.plan_phase), msg)
            if want['id'] is not None and final_for(want['id']):
                got_ack.set()
        # transient local (as the controller offers it): an ack published before DDS matched
        # this subscription is still delivered once it matches (a loaded host)
        node.create_subscription(SetpointAck, names['setpoint_ack'], on_ack, QoSProfile(
            depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        client = node.create_client(RequestSetpoint, service)
        if not client.wait_for_service(timeout_sec=args.timeout):
            return fail(f'no admission service at {service} on ROS domain {domain} within '
                        f'{args.timeout:g} s: is the suite running (./run up)? Same domain and '
                        'namespace?')
        req = RequestSetpoint.Request(p_ref=args.p, q_ref=args.q, mode=args.mode,
                                      dry_run=args.dry_run, plan=args.plan)
        if key is not None and not math.isnan(args.p) and not math.isnan(args.q):
            sign_message(req, key, RequestFields,
                         ns)     # a NaN has no signed encoding: sent unsigned
        fut = client.call_async(req)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.spin_until_future_complete(fut, timeout_sec=args.timeout)
        if not fut.done():
            client.remove_pending_request(fut)
            return fail(f'no answer within {args.timeout:g} s')
        resp = fut.result()
        print(format_response(args.p, args.q, resp, dry_run=args.dry_run, plan=args.plan),
              file=out)
        if args.plan and not resp.refused:
            print(format_plan(resp, float(resp.certificate.ts) or 1e-3), file=out)
        is_plan = resp.plan_status == 'planned' and len(resp.segments) > 1
        if resp.admitted and not resp.refused and not args.no_plot:
            from inv_view.textplot import certificate_plot   # the view's text plot
            print(certificate_plot(resp.certificate), file=out)
        if args.json:
            report.update(refused=bool(resp.refused), error=resp.error,
                          admitted=bool(resp.admitted), scheduled=scheduled(resp),
                          certificate=None)
            if not resp.refused:
                # on demand: the certificate package, only to draw the text plot
                from inv_ros.conversions import certificate_from_msg
                d = certificate_from_msg(resp.certificate).to_dict()
                d['id'], d['start_step'] = resp.certificate.id, int(resp.certificate.start_step)
                report['certificate'] = d
                report.update(plan_status=resp.plan_status, segments=[
                    [int(g.start_step), float(g.p_ref), float(g.q_ref)] for g in resp.segments])
        ack = None
        if not resp.refused and resp.admitted and scheduled(resp) and not args.dry_run:
            want['plan'] = is_plan
            want['id'] = resp.certificate.id
            cid = want['id']
            if final_for(cid):
                got_ack.set()
            wait = args.ack_timeout + (int(resp.plan_duration_steps) * float(resp.certificate.ts)
                                       if is_plan else 0.0)
            print(f'waiting up to {wait:g} s for the controller\'s '
                  f'{"final " if is_plan else ""}ack '
                  f'(scheduled for step {resp.certificate.start_step})', file=out, flush=True)
            def acked() -> bool:
                executor.spin_once(timeout_sec=0.05)
                return got_ack.is_set()
            if not got_ack.is_set():
                wait_until(acked, timeout=wait, period=0.0)
            ack = acks.get(want['id'])
            if is_plan:
                final = plan_acks.get((cid, 'completed')) or plan_acks.get((cid, 'stopped'))
                line, code = format_plan_outcome(resp, plan_acks.get((cid, 'started')), final,
                                                 wait)
                return done(line, code)
        if ack is not None:
            report['ack'] = {'accepted': bool(ack.accepted), 'applied_step': int(ack.applied_step),
                             'reason': ack.reason}
        line, code = format_outcome(resp, args.dry_run, ack, args.ack_timeout)
        return done(line, code)
    except Exception as exc:      # exit 2 with the reason, never a traceback
        return fail(repr(exc))
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


if __name__ == '__main__':
    raise SystemExit(main())
