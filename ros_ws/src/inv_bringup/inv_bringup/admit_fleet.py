"""./run admit --fleet --p W --q VAR [--dry-run] [--plan]: ask the fleet's dispatcher.

Joins the fleet of ``./run up --fleet`` (ROS domain from its state file
``.setup/up/fleet.json``; ``--domain``/``--state`` override), calls
``/fleet/request_fleet`` and prints the split: every inverter's share, the
state it was certified from, the dispatcher's margin and the inverter's own
certificate (admission's), the bound and gap, and for a commit the outcome of
the two-phase commit.

Exit status (as for one inverter): 0 committed at every inverter (or, for a
dry run, every share certified by its admission); 1 not achievable, or not
applied (aborted or compensated: see the reason); 2 error (no dispatcher
answering, a refused request, bad arguments).
"""

from __future__ import annotations

import math
import os
import sys
import time

from inv_bringup.isolation import isolate_env, read_state, resolve_join, state_path
from inv_bringup.key_setup import operator_key
from inv_bringup.names import FLEET_NAMESPACE
from inv_auth.signed import FleetRequestFields, sign_message

__all__ = ['run', 'format_fleet_response']

EXIT_ADMITTED, EXIT_REJECTED, EXIT_ERROR = 0, 1, 2


def format_fleet_response(p: float, q: float, r, *, dry_run: bool) -> str:
    """Readable report of a RequestFleet response."""
    lines = [f'fleet request: P_total = {p:g} W, Q_total = {q:g} var'
             f'{" (dry run)" if dry_run else ""}']
    if r.refused:
        lines.append(f'REFUSED: {r.error}')
        return '\n'.join(lines)
    if r.applied:
        verdict = 'COMMITTED at every inverter'
    elif r.achievable:
        verdict = 'ACHIEVABLE (dry run: not applied)'
    else:
        verdict = 'NOT ACHIEVABLE' if not r.shares or r.alpha < 1.0 else 'NOT APPLIED'
    lines.append(f'{verdict}: {r.reason}')
    lines.append(f'  current total [{r.current_p:.1f}, {r.current_q:.1f}]; shares total '
                 f'[{r.p_total:.1f}, {r.q_total:.1f}] (alpha {r.alpha:.4f} of the segment)')
    bound = (f'bound {r.bound:+.3f} V, gap {r.gap:.3f} V ({r.bound_status})' if r.has_bound
             else f'no bound ({r.bound_status or "off"})')
    lines.append(f'  smallest margin {r.min_margin:+.3f} V; {bound}; computed in '
                 f'{r.compute_time_s * 1e3:.0f} ms')
    if r.binding:
        lines.append(f'  binding: {", ".join(r.binding)}')
    lines.append(f'  {"inverter":<10} {"P share":>10} {"Q share":>10} {"x0 P":>9} {"x0 Q":>9} '
                 f'{"margin":>8}  its admission')
    for s in r.shares:
        c = s.certificate
        if s.admitted:
            word = (f'{"committed" if r.applied else "certified"} ({c.id or "dry run"}, '
                    f'step {c.start_step}, U in [{c.u_min_worst:.3f}, {c.u_max_worst:.3f}] V)')
        else:
            word = s.error or 'not admitted'
        if s.plan_status:
            word += (f'; plan: {s.plan_status}' + (f', {s.plan_duration_steps} steps, '
                                                   f'{len(s.segments)} segments'
                                                   if s.plan_status == 'planned' else ''))
        lines.append(f'  {s.name:<10} {s.p_ref:>10.1f} {s.q_ref:>10.1f} {s.x0_p:>9.1f} '
                     f'{s.x0_q:>9.1f} {s.margin:>+8.3f}  {word}')
    return '\n'.join(lines)


#: How long to look for a dispatcher when no ./run up --fleet state file says one runs, s.
NO_STATE_WAIT_S = 5.0


def _wait_for_dispatcher(client, service: str, domain: int, wait_s: float, no_state: bool,
                         *, every_s: float = 5.0) -> bool:
    """Wait up to ``wait_s`` for ``service``, saying on stderr what it waits for and, every
    ``every_s``, that it still waits. True once the dispatcher is there."""
    why = ' (no ./run up --fleet state file: looking briefly)' if no_state else ''
    print(f'waiting up to {wait_s:g} s for the fleet dispatcher at {service} on ROS domain '
          f'{domain}{why}', file=sys.stderr, flush=True)
    t0 = time.monotonic()
    while True:
        left = wait_s - (time.monotonic() - t0)
        if left <= 0:
            return False
        if client.wait_for_service(timeout_sec=min(every_s, left)):
            return True
        if wait_s - (time.monotonic() - t0) > 0:
            print(f'  still no dispatcher after {time.monotonic() - t0:.0f} s', file=sys.stderr,
                  flush=True)


def exit_code(r) -> int:
    if r.refused:
        return EXIT_ERROR
    if r.applied or (r.achievable and r.shares and all(s.admitted for s in r.shares)):
        return EXIT_ADMITTED
    return EXIT_REJECTED


def run(args) -> int:
    """Ask the fleet's dispatcher (``args``: :func:`inv_bringup.admit.parser`'s, resolved
    for ``--fleet``); the exit status."""
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 3600):
        print(f'error: --timeout must be in (0, 3600] s, got {args.timeout:g}', file=sys.stderr)
        return EXIT_ERROR
    try:
        domain, _ns, source = resolve_join(args.domain, FLEET_NAMESPACE, args.state)
        # no --domain, no --state and no state file of ./run up --fleet: most likely no fleet
        # runs at all; look for a dispatcher briefly instead of for the whole --timeout
        no_state = args.domain is None and args.state is None and \
            read_state(state_path(FLEET_NAMESPACE)) is None
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_ERROR
    try:                                  # the operator signs (unsigned: dry runs only)
        key = operator_key(args.keys, args.key, dry_run=args.dry_run)
    except ValueError as exc:             # KeyFileError: one line naming the file
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_ERROR
    isolate_env(domain)
    print(f'ROS domain {domain} ({source})', flush=True)
    # ROS (and its message types) only to ask: format_fleet_response imports without it
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from inv_interfaces.srv import RequestFleet
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node(f'admit_fleet_cli_{os.getpid()}', context=ctx)
    service = f'{FLEET_NAMESPACE}/request_fleet'
    try:
        client = node.create_client(RequestFleet, service)
        wait = min(args.timeout, NO_STATE_WAIT_S) if no_state else args.timeout
        if not _wait_for_dispatcher(client, service, domain, wait, no_state):
            if no_state:
                print(f'error: no fleet: no state file of ./run up --fleet at '
                      f'{state_path(FLEET_NAMESPACE)} and no dispatcher at {service} on ROS '
                      f'domain {domain} within {wait:g} s: start one with ./run up --fleet '
                      'FLEET.yaml (or pass --domain N of a running fleet)', file=sys.stderr)
            else:
                print(f'error: no dispatcher at {service} on ROS domain {domain} within '
                      f'{wait:g} s: is the fleet running (./run up --fleet FLEET.yaml)?',
                      file=sys.stderr)
            return EXIT_ERROR
        req = RequestFleet.Request(p_total=args.p, q_total=args.q, mode='',
                                   dry_run=args.dry_run, plan=args.plan)
        if key is not None:
            sign_message(req, key, FleetRequestFields, '/fleet')
        fut = client.call_async(req)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.spin_until_future_complete(fut, timeout_sec=args.timeout)
        if not fut.done():
            client.remove_pending_request(fut)
            print(f'error: no answer from the dispatcher within {args.timeout:g} s',
                  file=sys.stderr)
            return EXIT_ERROR
        r = fut.result()
        print(format_fleet_response(args.p, args.q, r, dry_run=args.dry_run))
        return exit_code(r)
    except Exception as exc:      # exit 2 with the reason, never a traceback
        print(f'error: {exc!r}', file=sys.stderr)
        return EXIT_ERROR
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)

