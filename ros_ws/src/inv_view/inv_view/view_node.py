"""View node: one suite's topics, and the derived ones, through the Foxglove WebSocket server.

In the suite's namespace (default ``/inverter``, node name ``view``). Subscribes raw to
every suite topic (``inv_ros.topics``), and to ``/diagnostics`` once it appears in the
graph, and serves each one unchanged (CDR, ``ros2msg`` schema) through a read-only
Foxglove WebSocket server (``inv_view.server``; ``host``/``port`` parameters, default
127.0.0.1:8765). Publishes, on ROS and through the server, the derived topics of
``inv_view.names``:

``view/u_envelope`` (VoltageEnvelope)
    one per ``envelope_steps`` truth steps (50 Hz at 1 kHz by default): applied U and
    V_G with their extremes over the window, the limits, the V_G bounds and the
    worst-case U range of the certificate in force;
``view/region`` (AchievableRegion)
    at ``region_rate`` Hz (2 Hz by default): setpoints admitted from the latest measured
    state on a ``region_grid`` grid of the paper domain, one step (mode sampled) and
    steady state, with the per-column outline the layout plots;
``view/decisions_table`` (DecisionTable)
    on every decision: the latest ``table_rows`` decisions, newest first.

A callback never raises: a malformed message is counted and logged (throttled).
"""

from __future__ import annotations

import importlib
import math
from collections import deque

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from inv_core import PLANT_PARAM_SPECS, ParamSpec, as_gain, check_gain, plant_params_from
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_ros import topics
from inv_ros.cdr import MEASUREMENT, VOLTAGE_TRUTH
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare

from inv_view import derive, names

__all__ = ['ViewNode', 'SPECS', 'validate', 'main']

SPECS = PLANT_PARAM_SPECS + (
    ParamSpec('host', names.DEFAULT_HOST, 'address the Foxglove WebSocket server binds '
              '(127.0.0.1: this host only)', read_only=True),
    ParamSpec('port', names.DEFAULT_PORT, 'TCP port of the Foxglove WebSocket server '
              '(0: any free port, logged)', '', 0, 65535, read_only=True),
    ParamSpec('serve', True, 'start the WebSocket server (false: only the derived ROS topics)',
              read_only=True),
    ParamSpec('ts', DEFAULT_TS, 'control period of the controller', 's', 1e-6, 1.0,
              read_only=True),
    ParamSpec('gain', list(DEFAULT_GAIN), 'feedback gain K for the region until a setpoint '
              'acknowledgement names the one in force, row-major', 'V^2/W', read_only=True),
    ParamSpec('envelope_steps', 20, 'truth steps per view/u_envelope message', 'steps', 1,
              100000, read_only=True),
    ParamSpec('forward_every', 1, 'serve every n-th message of the 1 kHz topics (measurement, '
              'command, truth) to the WebSocket clients; the recorder and view/u_envelope '
              'see all of them', 'messages', 1, 10000, read_only=True),
    ParamSpec('region_rate', 2.0, 'rate of view/region', 'Hz', 0.1, 20.0, read_only=True),
    ParamSpec('region_grid', [81, 55], 'grid of the paper domain for view/region: points '
              'in P, in Q', read_only=True),
    ParamSpec('table_rows', 20, 'decisions kept in view/decisions_table', 'rows', 1, 1000,
              read_only=True),
    ParamSpec('decisions_topic', topics.DECISIONS, 'decisions topic of the admission node '
              '(relative: in this namespace)', read_only=True),
    ParamSpec('diagnostics_topic', names.DIAGNOSTICS, 'grid diagnostics, served once it '
              'appears in the graph ("" : not served)', read_only=True),
)


def validate(values: dict) -> list:
    """Reasons the parameter values are refused (empty: valid)."""
    errs = []
    try:
        params = plant_params_from(values)
    except ValueError as exc:
        return [str(exc)]
    why = check_gain(params, values['gain'], values['ts'])
    if why:
        errs.append(why)
    g = values['region_grid']
    if len(g) != 2 or any(int(n) < 2 or int(n) > 1000 for n in g):
        errs.append(f'region_grid must be two counts in [2, 1000], got {list(g)}')
    return errs


_HIGH_RATE = (topics.MEASUREMENT, topics.COMMAND, topics.TRUTH)


def _import_type(type_name: str):
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


class ViewNode(Node):
    """Thin ROS wrapper: subscriptions -> :mod:`inv_view.derive` -> publishers and server."""

    def __init__(self, *, context=None, namespace: str = topics.DEFAULT_NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('view', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        from inv_bag.mcap_bag import schema_text
        from inv_interfaces.msg import (AchievableRegion, Decision, DecisionTable, SetpointAck,
                                        VoltageEnvelope)
        v = declare(self, SPECS)
        errs = validate(v)
        if errs:
            raise ValueError('inv_view: invalid parameters: ' + '; '.join(errs))
        self._v = v
        self._params = plant_params_from(v)
        self._gain = tuple(as_gain(v['gain']).ravel().tolist())
        self._ts = float(v['ts'])
        self._grid = derive.region_grid(*[int(n) for n in v['region_grid']])
        self._windows = derive.WindowExtremes(int(v['envelope_steps']))
        self._rows = deque(maxlen=int(v['table_rows']))
        self._x = None                 # (step, run_id, p, q) of the latest measurement
        self._in_force = None          # (x_ref, u_lo, u_hi, gain) of the acknowledged setpoint
        self.malformed = 0
        self.counts = {}
        self._schema_text = schema_text
        self._Decision, self._SetpointAck = Decision, SetpointAck
        self._Envelope, self._Region, self._Table = VoltageEnvelope, AchievableRegion, DecisionTable
        self._clock = self.get_clock()

        self.server = None
        if v['serve']:
            from inv_view.server import ViewServer
            try:
                self.server = ViewServer(host=v['host'], port=v['port'],
                                         name=f'inv_view {self.get_namespace()}')
            except RuntimeError as exc:      # e.g. the port is taken: exit 2 with the reason
                raise ValueError(f'{exc} (choose another with -p port:=N, or ./run up '
                                 '--view N)') from None
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._qos = qos
        handlers = {topics.MEASUREMENT: self._on_measurement, topics.TRUTH: self._on_truth,
                    topics.SETPOINT_ACK: self._on_ack}
        self.served = {}                         # fully qualified topic -> type
        for rel, type_name in topics.TOPIC_TYPES.items():
            name = v['decisions_topic'] if rel == topics.DECISIONS else rel
            hook = self._on_decision if rel == topics.DECISIONS else handlers.get(rel)
            self._serve(name, type_name, hook)
        self._pubs = {}
        for rel, type_name in names.VIEW_TOPICS.items():
            full = self.resolve_topic_name(rel)
            self._pubs[rel] = (self.create_publisher(_import_type(type_name), rel,
                                                     QoSProfile(depth=100)), full)
            self._advertise(full, type_name)
        self._diag = v['diagnostics_topic']
        if self._diag:
            self.create_timer(1.0, self._look_for_diagnostics)
        self.create_timer(1.0 / float(v['region_rate']), self._publish_region)
        where = (f'ws://{self.server.host}:{self.server.port}' if self.server is not None
                 else 'no server')
        self.get_logger().info(f'live view of {self.get_namespace()} on {where} (read-only), '
                               f'{len(self.served)} topics ({len(self._pubs)} derived)')

    # -- serving -------------------------------------------------------------------------
    def _advertise(self, full: str, type_name: str) -> None:
        self.served[full] = type_name
        if self.server is not None:
            self.server.add_ros_topic(full, type_name, self._schema_text(type_name))

    def _serve(self, name: str, type_name: str, hook) -> None:
        full = self.resolve_topic_name(name)
        self._advertise(full, type_name)
        server = self.server
        clock = self._clock
        counts = self.counts
        counts[full] = 0
        every = int(self._v['forward_every']) if name in _HIGH_RATE else 1

        def callback(data, full=full):
            try:
                counts[full] += 1
                if server is not None and (every == 1 or counts[full] % every == 1):
                    server.log(full, data, clock.now().nanoseconds)
                if hook is not None:
                    hook(data)
            except Exception as exc:     # nothing raises out of a callback
                self.malformed += 1
                self.get_logger().warning(f'{full}: message not handled: {exc}',
                                          throttle_duration_sec=1.0)
        self.create_subscription(_import_type(type_name), name, callback, self._qos, raw=True)

    def _look_for_diagnostics(self) -> None:
        if self._diag in self.served:
            return
        for topic, types in self.get_topic_names_and_types():
            if topic == self._diag and types:
                try:
                    self._serve(topic, types[0], None)
                except Exception as exc:
                    self.get_logger().warning(f'cannot serve {topic} ({types[0]}): {exc}',
                                              throttle_duration_sec=10.0)
                return

    def _publish(self, rel: str, msg) -> None:
        pub, full = self._pubs[rel]
        pub.publish(msg)
        if self.server is not None:
            self.server.log(full, serialize_message(msg), self._clock.now().nanoseconds)

    # -- inputs --------------------------------------------------------------------------
    def _on_measurement(self, data: bytes) -> None:
        _, _, m, _ = MEASUREMENT.decode(data)
        if math.isfinite(m[3]) and math.isfinite(m[4]):
            self._x = (int(m[0]), int(m[1]), float(m[3]), float(m[4]))

    def _on_ack(self, data: bytes) -> None:
        ack = deserialize_message(data, self._SetpointAck)
        if not ack.accepted:
            return
        c = ack.certificate
        gain = tuple(float(g) for g in c.gain)
        if len(gain) != 4 or not all(map(math.isfinite, gain)) or check_gain(
                self._params, gain, self._ts):
            gain = self._gain
        self._in_force = ((float(ack.p_ref), float(ack.q_ref)), float(c.u_min_worst),
                          float(c.u_max_worst), gain)

    def _on_truth(self, data: bytes) -> None:
        stamp, _, t, cid = VOLTAGE_TRUTH.decode(data)
        step, run_id, vg, u, u_min, u_max, violation, _count = t
        for w in self._windows.add(step, run_id, u, vg, violation, cid):
            self._publish_envelope(w, stamp, u_min, u_max)

    def _publish_envelope(self, w, stamp_ns: int, u_min: float, u_max: float) -> None:
        m = self._Envelope()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        m.run_id, m.first_step, m.last_step, m.samples = w.run_id, w.first_step, w.last_step, w.samples
        m.u, m.u_lo, m.u_hi, m.u_min, m.u_max = w.u, w.u_lo, w.u_hi, float(u_min), float(u_max)
        nan = float('nan')
        m.u_pred_lo, m.u_pred_hi = (self._in_force[1:3] if self._in_force else (nan, nan))
        m.vg, m.vg_lo, m.vg_hi = w.vg, w.vg_lo, w.vg_hi
        m.vg_min, m.vg_max = self._params.vg_min, self._params.vg_max
        m.violations = w.violations
        m.certificate_id = w.certificate_id
        self._publish(names.U_ENVELOPE, m)

    def _on_decision(self, data: bytes) -> None:
        from inv_interfaces.msg import DecisionRow
        d = deserialize_message(data, self._Decision)
        c = d.certificate
        # Decision.applied is renamed `scheduled` on main ("One encoding"); read either
        applied = bool(getattr(d, 'scheduled', getattr(d, 'applied', False)))
        row = DecisionRow()
        row.stamp = d.header.stamp
        row.request_seq = d.request_seq
        row.p_ref, row.q_ref = float(d.p_ref_requested), float(d.q_ref_requested)
        row.mode = c.mode if not d.refused and c.mode else d.mode_requested
        row.verdict = derive.verdict(refused=d.refused, admitted=d.admitted, applied=applied,
                                     dry_run=d.dry_run)
        nan = float('nan')
        if d.refused:
            row.u_min_worst = row.u_max_worst = row.margin = nan
            row.reason = d.error
        else:
            row.u_min_worst, row.u_max_worst = float(c.u_min_worst), float(c.u_max_worst)
            row.margin = min(float(c.margin_lower), float(c.margin_upper))
            row.certificate_id = c.id
            row.reason = c.reason + (f' [{d.error}]' if d.error else '')
        self._rows.appendleft(row)
        t = self._Table()
        t.header.stamp = self._clock.now().to_msg()
        t.rows = list(self._rows)
        self._publish(names.DECISIONS_TABLE, t)

    # -- region --------------------------------------------------------------------------
    def _publish_region(self) -> None:
        if self._x is None:
            return
        try:
            step, run_id, p, q = self._x
            x_ref, gain = (self._in_force[0], self._in_force[3]) if self._in_force else (
                (float('nan'), float('nan')), self._gain)
            reg = derive.achievable_region(self._params, self._grid, (p, q), gain, self._ts)
            m = self._Region()
            m.header.stamp = self._clock.now().to_msg()
            m.run_id, m.step = run_id, step
            m.x0, m.x_ref, m.gain, m.ts = [p, q], list(x_ref), list(gain), self._ts
            m.p = reg.points[:, 0].tolist()
            m.q = reg.points[:, 1].tolist()
            m.one_step = reg.one_step.tolist()
            m.steady = reg.steady.tolist()
            col, lo1, hi1 = derive.column_outline(reg.points, reg.one_step)
            _, lo2, hi2 = derive.column_outline(reg.points, reg.steady)
            m.column_p = col.tolist()
            m.one_step_q_lo, m.one_step_q_hi = lo1.tolist(), hi1.tolist()
            m.steady_q_lo, m.steady_q_hi = lo2.tolist(), hi2.tolist()
            m.one_step_count, m.steady_count = int(reg.one_step.sum()), int(reg.steady.sum())
            m.compute_time_s = reg.compute_time_s
            m.planned = ''
            self._publish(names.REGION, m)
        except Exception as exc:         # nothing raises out of a timer
            self.get_logger().warning(f'region not computed: {exc}', throttle_duration_sec=5.0)

    def destroy_node(self):
        if self.server is not None:
            self.server.stop()
            self.server = None
        return super().destroy_node()


def main(args=None) -> int:
    return run_node(ViewNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
