"""Grid node: the feeder's power flow in the loop (logic: :mod:`inv_feeder.feeder_grid`).

Parameters: ``feeder`` (the feeder YAML, docs/feeder.md), ``period_steps`` (M: a solve every
M control steps; 100 = the default grid period 0.1 s at ts = 1 ms), ``rate`` (the declared
``grid.rate``, V/s: V_G moves by at most ``rate x ts`` per step between solves).

The node counts steps: from the first step every inverter reported (0 in lockstep), for
step ``k`` it waits for the measurement of step ``k`` of every inverter of the feeder
(``/<name>/measurement``; a step some inverter's measurement was lost for, seen by a later
one arriving, is skipped and counted), then calls
``FeederGrid.step(k, P_Q)`` (a solve when ``k % M == 0``) and publishes, per inverter,
``/<name>/grid_vg`` (``inv_interfaces/Measurement``: ``step`` k, ``ts``, ``p``, ``q`` the
inverter's P, Q the grid used, ``vg`` its V_G for step k + 1; the other fields 0), and at
each solve every bus voltage on ``bus_voltages`` (``inv_interfaces/BusVoltages``: bus
names, pu and V, the band and the extremes; :meth:`FeederGrid.bus_report`). Once a second
``/diagnostics`` (``<namespace>/grid: power flow``): solves, mean and largest solve time,
the extreme bus voltages of the last solve, the steps skipped and the lag (steps between
the newest measurement and the next step to publish).

A simulator with ``grid.kind: feeder`` takes ``grid_vg`` of step k as its V_G of step
k + 1 and, in lockstep, waits for it as for its command.
"""

from __future__ import annotations

import math

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from inv_core import ParamSpec
from inv_core.defaults import DEFAULT_TS
from inv_feeder.bounds import inverter_bounds
from inv_feeder.feeder import FeederError, load_feeder
from inv_feeder.feeder_grid import FeederGrid
from inv_feeder.network import build
from inv_interfaces.msg import BusVoltage, BusVoltages, Measurement
from inv_ros import topics
from inv_ros.cdr import MEASUREMENT
from inv_ros.guard import guarded
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare

__all__ = ['GridNode', 'SPECS', 'GRID_VG', 'BUS_VOLTAGES', 'bus_voltages_msg', 'main']

#: Relative names of what the node publishes (grid_vg: in each inverter's namespace).
GRID_VG = topics.GRID_VG
BUS_VOLTAGES = topics.BUS_VOLTAGES

SPECS = (
    ParamSpec('feeder', '', 'feeder description (YAML, docs/feeder.md)', read_only=True),
    ParamSpec('period_steps', 100, 'control steps between power-flow solves', 'steps', 1,
              2 ** 31 - 1, read_only=True),
    ParamSpec('ts', DEFAULT_TS, 'control period', 's', 1e-6, 1.0, read_only=True),
    ParamSpec('rate', math.inf, 'largest |dV_G/dt| published between solves (.inf: none)',
              'V/s', read_only=True),
)


class GridNode(Node):
    """Thin ROS wrapper around :class:`inv_feeder.feeder_grid.FeederGrid` (lockstep)."""

    def __init__(self, *, context=None, namespace: str = topics.FEEDER_NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('grid', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        v = declare(self, SPECS)
        if not v['feeder']:
            raise ValueError('inv_grid: parameter feeder (the feeder YAML) is required')
        if not (v['rate'] > 0.0):
            raise ValueError(f'inv_grid: rate must be > 0 V/s (.inf: none), got {v["rate"]!r}')
        try:
            fn = build(load_feeder(v['feeder']))
            self.bounds = inverter_bounds(fn)
            self.grid = FeederGrid(fn, int(v['period_steps']), float(v['ts']), float(v['rate']))
        except FeederError as exc:
            raise ValueError(f'inv_grid: {exc}') from None
        self.fn = fn
        self.names = fn.feeder.names
        self.ts = float(v['ts'])
        self.next_step = 0
        self.started = False
        self.skipped_steps = 0            # steps some inverter's measurement never came for
        self.newest_step = -1             # the newest step any inverter reported
        self._latest = {n: {} for n in self.names}     # name -> {step: (p, q)}
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._pubs = {}
        # per-step traffic as CDR bytes (inv_ros.cdr): rclpy's own (de)serialisation of
        # 2 N messages a step would cost more than the power flow
        for n in self.names:
            ns = '/' + n
            self.create_subscription(
                Measurement, topics.qualified(ns, topics.MEASUREMENT),
                guarded(self, f'measurement of {n}', lambda d, n=n: self._on_measurement(n, d)),
                qos, raw=True)
            self._pubs[n] = self.create_publisher(Measurement, topics.qualified(ns, GRID_VG),
                                                  qos)
        self._pub_bus = self.create_publisher(BusVoltages, BUS_VOLTAGES, qos)
        self.bus_voltages_published = 0
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics',
                                               QoSProfile(depth=100))
        self.diagnostics_published = 0
        self.diagnostics_timer = self.create_timer(
            1.0, guarded(self, 'diagnostics', self._publish_diagnostics))
        self.get_logger().info(
            f'feeder {fn.feeder.name} ({fn.feeder.network}): {len(self.names)} inverters, a '
            f'solve every {v["period_steps"]} steps, rate {v["rate"]:g} V/s; V_G bounds '
            + ', '.join(f'{n} {lo:.2f}-{hi:.2f} V' for n, lo, hi in
                        zip(self.names, self.bounds.vg_min, self.bounds.vg_max)))

    def _on_measurement(self, name: str, data: bytes) -> None:
        _stamp, _frame, v, _ = MEASUREMENT.decode(data)
        k, p, q = int(v[0]), float(v[3]), float(v[4])
        if k < self.next_step or not (math.isfinite(p) and math.isfinite(q)):
            return
        latest = self._latest
        latest[name][k] = (p, q)
        if k > self.newest_step:
            self.newest_step = k
        if not self.started:
            # the first step every inverter reported (0 in lockstep, where the simulators
            # wait for the grid; in real time they may have stepped before it subscribed)
            if not all(latest[n] for n in self.names):
                return
            self.started = True
            self.next_step = max(min(latest[n]) for n in self.names)
        while True:
            k = self.next_step
            if all(k in latest[n] for n in self.names):
                self._advance(k)
            elif any(k not in latest[n] and latest[n] and max(latest[n]) > k
                     for n in self.names):
                # an inverter's step k was lost (it reported a later one): skip the step
                self.skipped_steps += 1
                for n in self.names:
                    latest[n].pop(k, None)
                self.next_step = k + 1
            else:
                return

    def _advance(self, k: int) -> None:
        pq = [self._latest[n].pop(k) for n in self.names]
        for n in self.names:                           # drop anything older
            for stale in [s for s in self._latest[n] if s < k]:
                del self._latest[n][stale]
        solves = self.grid.solves
        vg = self.grid.step(k, pq)
        now = self.get_clock().now()
        stamp_ns = now.nanoseconds
        for n, (p, q), x in zip(self.names, pq, vg):
            self._pubs[n].publish(MEASUREMENT.encode(
                stamp_ns, b'', (k, 0, self.ts, p, q, float(x), 0.0, 0.0, 0.0)))
        if self.grid.solves != solves:
            msg = bus_voltages_msg(self.grid.bus_report(), self.fn.feeder.name)
            msg.header.stamp = now.to_msg()
            self._pub_bus.publish(msg)
            self.bus_voltages_published += 1
        self.next_step = k + 1

    def _publish_diagnostics(self) -> None:
        d = self.grid.diagnostics()
        st = DiagnosticStatus()
        st.level = DiagnosticStatus.OK
        st.name = f'{self.get_namespace().rstrip("/")}/grid: power flow'
        st.hardware_id = self.fn.feeder.name
        st.message = (f'{d["solves"]} solves, mean {1e3 * d["solve_mean_s"]:.3f} ms, '
                      f'max {1e3 * d["solve_max_s"]:.3f} ms')
        d['skipped_steps'] = self.skipped_steps
        # steps between the newest any inverter reported and the next one to publish (in
        # lockstep at most 1; in real time how far V_G lags the injections)
        d['lag_steps'] = max(self.newest_step - self.next_step + 1, 0)
        st.values = [KeyValue(key=k, value=f'{val:g}') for k, val in d.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self._pub_diag.publish(arr)
        self.diagnostics_published += 1


def bus_voltages_msg(rep, feeder: str) -> BusVoltages:
    """``BusVoltages`` of a :class:`inv_feeder.feeder_grid.BusReport` (header unset)."""
    m = BusVoltages()
    m.feeder = str(feeder)
    m.step, m.solve = int(rep.step), int(rep.solve)
    m.band_min_pu, m.band_max_pu = (float(x) for x in rep.band)
    m.lowest_bus, m.lowest_pu = rep.lowest[0], float(rep.lowest[1])
    m.highest_bus, m.highest_pu = rep.highest[0], float(rep.highest[1])
    m.buses = [BusVoltage(name=n, vm_pu=float(vm), v=float(v), slack=(k == rep.slack))
               for k, (n, vm, v) in enumerate(zip(rep.names, rep.vm_pu, rep.v))]
    return m


def main(args=None) -> int:
    return run_node(GridNode, args, specs=SPECS, name='grid')


if __name__ == '__main__':
    raise SystemExit(main())
