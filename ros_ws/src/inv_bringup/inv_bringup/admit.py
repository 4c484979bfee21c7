"""./run admit --p W --q VAR [--mode M] [--dry-run]: ask a running suite for a setpoint.

Exit status: 0 admitted, 1 rejected, 2 error (no suite answering within the
timeout, a refused request, bad arguments).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

__all__ = ['main', 'format_response']

EXIT_ADMITTED, EXIT_REJECTED, EXIT_ERROR = 0, 1, 2


def format_response(p: float, q: float, resp) -> str:
    """Readable multi-line report of a RequestSetpoint response."""
    lines = [f'request: P_ref = {p:g} W, Q_ref = {q:g} var']
    if resp.refused:
        lines.append(f'REFUSED: {resp.error}')
        return '\n'.join(lines)
    c = resp.certificate
    verdict = 'ADMITTED' if resp.admitted else 'REJECTED'
    lines.append(f'{verdict}{" and scheduled" if resp.scheduled else ""} '
                 f'(certificate {c.id}, mode {c.mode})')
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
    if resp.has_suggestion:
        lines.append(f'  suggestion: [{resp.suggested_p:.1f}, {resp.suggested_q:.1f}] is admitted '
                     '(furthest point toward the request)')
    return '\n'.join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run admit', description=__doc__.splitlines()[0])
    ap.add_argument('--p', type=float, required=True, help='P_ref, W')
    ap.add_argument('--q', type=float, required=True, help='Q_ref, var')
    ap.add_argument('--mode', default='', help='steady | sampled | continuous | paper '
                    '(default: the node\'s)')
    ap.add_argument('--dry-run', action='store_true', help='certify only, do not apply')
    ap.add_argument('--timeout', type=float, default=5.0, help='seconds to wait for the suite')
    ap.add_argument('--service', default='/admission/request_setpoint')
    ap.add_argument('--json', action='store_true', help='print the certificate as JSON too')
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return EXIT_ERROR if exc.code else 0
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from inv_interfaces.srv import RequestSetpoint
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'admit_cli_{os.getpid()}', context=ctx)
    try:
        client = node.create_client(RequestSetpoint, args.service)
        if not client.wait_for_service(timeout_sec=args.timeout):
            print(f'error: no admission service at {args.service} within {args.timeout:g} s: '
                  'is the suite running (./run up)? Same ROS_DOMAIN_ID?', file=sys.stderr)
            return EXIT_ERROR
        req = RequestSetpoint.Request(p_ref=args.p, q_ref=args.q, mode=args.mode,
                                      dry_run=args.dry_run)
        fut = client.call_async(req)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.spin_until_future_complete(fut, timeout_sec=args.timeout)
        if not fut.done():
            client.remove_pending_request(fut)
            print(f'error: no answer within {args.timeout:g} s', file=sys.stderr)
            return EXIT_ERROR
        resp = fut.result()
        print(format_response(args.p, args.q, resp))
        if args.json and not resp.refused:
            from inv_ros.conversions import certificate_from_msg
            d = certificate_from_msg(resp.certificate).to_dict()
            d['id'], d['start_step'] = resp.certificate.id, int(resp.certificate.start_step)
            print(json.dumps(d, indent=1))
        if resp.refused:
            return EXIT_ERROR
        return EXIT_ADMITTED if resp.admitted else EXIT_REJECTED
    except Exception as exc:      # exit 2 with the reason, never a traceback
        print(f'error: {exc!r}', file=sys.stderr)
        return EXIT_ERROR
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


if __name__ == '__main__':
    raise SystemExit(main())
