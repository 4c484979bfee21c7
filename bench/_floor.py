"""What the machine itself allows: baselines measured in the same run as a benchmark.

* :func:`cpu_gaps`: a busy loop on one thread for S seconds (it never sleeps), and every
  gap in its progress longer than a threshold: the CPU taken away from a runnable
  thread (the hypervisor descheduling the virtual CPU, or the kernel preempting it). No
  code in a process can answer within a gap; a 1 kHz loop loses a period in one.
* :func:`echo_load`: the load of :func:`inv_bringup.load.run_load` against a trivial
  ``RequestSetpoint`` service in a separate process that refuses every request at once
  (no certificate, no signature): the floor of a service round trip through rclpy and
  DDS on this machine, to set the suite's figures against.

``python bench/_floor.py`` prints both.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

__all__ = ['cpu_gaps', 'format_gaps', 'echo_load']


def cpu_gaps(seconds: float = 3.0, threshold_s: float = 2e-3) -> dict:
    """Gaps longer than ``threshold_s`` in a busy loop of ``seconds``: count, per second,
    max and p99 (ms), and the fraction of the time lost in them."""
    gaps = []
    t_end = time.perf_counter() + seconds
    prev = time.perf_counter()
    while True:
        now = time.perf_counter()
        if now - prev > threshold_s:
            gaps.append(now - prev)
        prev = now
        if now > t_end:
            break
    g = np.asarray(gaps) * 1e3
    return {'seconds': seconds, 'threshold_ms': threshold_s * 1e3, 'count': int(g.size),
            'per_s': g.size / seconds, 'max_ms': float(g.max()) if g.size else 0.0,
            'p99_ms': float(np.percentile(g, 99)) if g.size else 0.0,
            'lost': float(g.sum() / 1e3 / seconds)}


def format_gaps(r: dict) -> str:
    return (f'CPU gaps > {r["threshold_ms"]:g} ms in a {r["seconds"]:g} s busy loop: '
            f'{r["count"]} ({r["per_s"]:.1f}/s), longest {r["max_ms"]:.1f} ms, '
            f'{r["lost"]:.1%} of the time lost')


def _serve_echo() -> int:
    """A RequestSetpoint service in /inverter that refuses every request at once."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from inv_bringup.load import _service_qos
    from inv_interfaces.srv import RequestSetpoint
    from inv_ros.nodemain import default_executor
    rclpy.init()
    node = rclpy.create_node('echo', namespace=os.environ.get('ECHO_NS', '/inverter'))

    def answer(_req, resp):
        resp.refused = True
        resp.error = 'echo'
        return resp
    node.create_service(RequestSetpoint, 'request_setpoint', answer, qos_profile=_service_qos())
    ex = default_executor(node.context)
    ex.add_node(node)
    try:
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def echo_load(*, clients: int, rate_hz: float, duration_s: float, runs: int = 1,
              namespace: str = '/inverter_echo'):
    """LoadStats of ``runs`` loads against the echo service (a separate process on the
    current ROS domain, started and stopped here)."""
    from inv_bringup.load import run_load
    env = {**os.environ, 'ECHO_NS': namespace}
    p = subprocess.Popen([sys.executable, os.path.abspath(__file__), 'echo-server'], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = []
        for _ in range(runs):
            out.append(run_load(clients=clients, rate_hz=rate_hz, duration_s=duration_s,
                                service=f'{namespace}/request_setpoint', check=False))
        return out
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ['echo-server']:
        return _serve_echo()
    print(format_gaps(cpu_gaps(5.0)))
    from inv_bringup.isolation import DomainReservation, isolate_env
    with DomainReservation(None) as d:
        isolate_env(d)
        for st in echo_load(clients=4, rate_hz=240.0, duration_s=10.0, runs=2):
            print(f'echo service, 4 clients, 240 requests/s, 10 s: p50 {st.p50_ms:.2f} ms, '
                  f'p99 {st.p99_ms:.2f} ms, max {st.max_ms:.1f} ms, {st.lost} lost')
    return 0


if __name__ == '__main__':
    sys.exit(main())
