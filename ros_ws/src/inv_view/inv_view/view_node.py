"""View node: one suite's topics (or a fleet's), and the derived ones, through the Foxglove
WebSocket server.

In the suite's namespace (default ``/inverter``, node name ``view``). Subscribes raw to
every suite topic (``inv_ros.topics``), and to ``/diagnostics`` once it appears in the
graph, and serves each one unchanged (CDR, ``ros2msg`` schema) through a read-only
Foxglove WebSocket server (``inv_view.server``; ``host``/``port`` parameters, default
127.0.0.1:8765). Publishes, on ROS and through the server, the derived topics of
``inv_view.view_topics`` (per namespace served):

``view/u_envelope`` (VoltageEnvelope)
    one per ``envelope_steps`` truth steps (50 Hz at 1 kHz by default): applied U and
    V_G with their extremes over the window, the limits, the V_G bounds and the
    worst-case U range of the certificate in force;
``view/region`` (AchievableRegion)
    at ``region_rate`` Hz (2 Hz by default): setpoints admitted from the latest measured
    state on a ``region_grid`` grid of the paper domain, one step (mode sampled) and
    steady state, with the per-column outline the layout plots; and the latest *plan map*
    (the planned region) a background worker computes at most ``plan_rate`` times a
    second and within ``plan_duty`` of one core, on every ``plan_stride``-th point;
``view/decisions_table`` (DecisionTable)
    on every decision: the latest ``table_rows`` decisions, newest first.

With ``feeder_topic`` (a fleet on a feeder, e.g. ``/feeder/bus_voltages``) it also serves the
grid node's bus voltages (``BusVoltages``, every bus at each power-flow solve) unchanged.

A fleet (``namespaces`` = ``"/inv1,/inv2,..."``, from the fleet file, not discovery): one
node and one server for every namespace, each with its own plant, gain and decisions topic
(``ns.<name>.plant.*``, ``ns.<name>.gain``, ``ns.<name>.decisions_topic``), every channel
named with its namespace (``/inv1/measurement``, ``/inv1/view/region``, ...).

A callback never raises: a malformed message is counted and logged (throttled).
"""

from __future__ import annotations

import importlib
import math
import os
import threading
import time
from collections import deque
from dataclasses import replace

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from inv_core import PLANT_PARAM_SPECS, ParamSpec, as_gain, check_gain, plant_params_from
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_ros import topics
from inv_ros.cdr import MEASUREMENT, VOLTAGE_TRUTH
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare

from inv_view import derive, view_topics
from inv_bag.msg_schemas import schema_text
from inv_interfaces.msg import (AchievableRegion, Decision, DecisionRow, DecisionTable,
                                SetpointAck, VoltageEnvelope)

__all__ = ['ViewNode', 'SPECS', 'NAMESPACES', 'unit_specs', 'parse_namespaces', 'validate',
           'main']

SPECS = PLANT_PARAM_SPECS + (
    ParamSpec('host', view_topics.DEFAULT_HOST, 'address the Foxglove WebSocket server binds '
              '(127.0.0.1: this host only)', read_only=True),
    ParamSpec('port', view_topics.DEFAULT_PORT, 'TCP port of the Foxglove WebSocket server '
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
    ParamSpec('client_backlog', 10000, 'messages the server queues per WebSocket client before '
              'it drops that client\'s oldest (a slow client loses messages, the suite does '
              'not wait for it): about 3 s of the 1 kHz topics', 'messages', 16, 1000000,
              read_only=True),
    ParamSpec('region_rate', 2.0, 'rate of view/region', 'Hz', 0.1, 20.0, read_only=True),
    ParamSpec('region_grid', [81, 55], 'grid of the paper domain for view/region: points '
              'in P, in Q', read_only=True),
    ParamSpec('table_rows', 20, 'decisions kept in view/decisions_table', 'rows', 1, 1000,
              read_only=True),
    ParamSpec('decisions_topic', topics.DECISIONS, 'decisions topic of the admission node '
              '(relative: in this namespace)', read_only=True),
    ParamSpec('diagnostics_topic', view_topics.DIAGNOSTICS, 'grid diagnostics, served once it '
              'appears in the graph ("" : not served)', read_only=True),
    ParamSpec('feeder_topic', '', 'bus voltages of a feeder\'s grid node (BusVoltages, e.g. '
              f'{view_topics.FEEDER_BUS_VOLTAGES}), served from the start ("" : no feeder)',
              read_only=True),
    ParamSpec('plan_rate', 0.5, 'plan maps (planned region) started per second at most, all '
              'namespaces together (0: no planned region)', 'Hz', 0.0, 20.0, read_only=True),
    ParamSpec('plan_duty', 0.1, 'largest average fraction of one core the plan worker '
              'uses (it sleeps compute_time * (1/duty - 1) after each map)', '', 0.01, 1.0,
              read_only=True),
    ParamSpec('plan_stride', 2, 'the plan map decides every n-th distinct P and Q of '
              'region_grid', 'points', 1, 1000, read_only=True),
    ParamSpec('plan_max_steps', 1000, 'longest plan counted as planned (steps to its last '
              'switch)', 'steps', 1, 100000, read_only=True),
)

#: The fleet's namespaces (read first: it decides which per-namespace parameters exist).
NAMESPACES = ParamSpec('namespaces', '', 'fleet: the namespaces served, comma separated '
                       '(e.g. "/inv1,/inv2"; each with parameters ns.<name>.plant.*, '
                       'ns.<name>.gain, ns.<name>.decisions_topic); empty: this node\'s own '
                       'namespace with the parameters plant.*, gain, decisions_topic',
                       read_only=True)


def _key(ns: str) -> str:
    return ns.strip('/').replace('/', '.')


def unit_specs(namespace: str) -> tuple:
    """The parameters of one namespace of a fleet view (``ns.<name>.*``)."""
    k = _key(namespace)
    return tuple(replace(s, name=f'ns.{k}.{s.name}') for s in PLANT_PARAM_SPECS) + (
        ParamSpec(f'ns.{k}.gain', list(DEFAULT_GAIN), f'feedback gain K of {namespace} '
                  'until an acknowledgement names the one in force, row-major', 'V^2/W',
                  read_only=True),
        ParamSpec(f'ns.{k}.decisions_topic', topics.qualified(namespace, topics.DECISIONS),
                  f'decisions topic of the admission node of {namespace}', read_only=True),
    )


def parse_namespaces(text: str) -> list:
    """``"/inv1, inv2"`` -> ``['/inv1', '/inv2']``; ValueError naming a bad or repeated one."""
    out = []
    for part in str(text).replace(',', ' ').split():
        ns = '/' + part.strip('/')
        segs = ns[1:].split('/')
        if ns == '/' or any(not p or not (p[0].isalpha() or p[0] == '_')
                            or not all(c.isalnum() or c == '_' for c in p) for p in segs):
            raise ValueError(f'namespaces: {part!r} is not a ROS namespace like /inv1')
        if ns in out:
            raise ValueError(f'namespaces: {ns} is listed twice')
        out.append(ns)
    return out


def validate(values: dict, prefix: str = '') -> list:
    """Reasons the parameter values are refused (empty: valid); ``prefix`` ``ns.<name>.``
    for one namespace of a fleet (its plant and gain)."""
    errs = []
    try:
        params = plant_params_from({k[len(prefix):]: v for k, v in values.items()
                                    if k.startswith(prefix + 'plant.')})
    except (ValueError, KeyError) as exc:
        return [f'{prefix}{exc}' if prefix else str(exc)]
    why = check_gain(params, values[prefix + 'gain'], values['ts'])
    if why:
        errs.append(f'{prefix}gain: {why}' if prefix else why)
    if not prefix:
        g = values['region_grid']
        if len(g) != 2 or any(int(n) < 2 or int(n) > 1000 for n in g):
            errs.append(f'region_grid must be two counts in [2, 1000], got {list(g)}')
    return errs


_HIGH_RATE = (topics.MEASUREMENT, topics.COMMAND, topics.TRUTH)


def _import_type(type_name: str):
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


class _Unit:
    """What the view keeps for one namespace (one inverter)."""

    def __init__(self, ns: str, params, gain: tuple, decisions: str, grid, every: int,
                 rows: int, plan_eval) -> None:
        self.ns, self.params, self.gain, self.decisions = ns, params, gain, decisions
        self.grid, self.plan_eval = grid, plan_eval
        self.windows = derive.WindowExtremes(every)
        self.rows = deque(maxlen=rows)
        self.x = None                 # (step, run_id, p, q, arrival monotonic s) latest measurement
        self.in_force = None          # (x_ref, u_lo, u_hi, gain) of the acknowledged setpoint
        self.plan = None              # (step, run_id, PlanMap, arrival monotonic s) latest map
        self.pubs = {}                # relative derived topic -> (publisher, full name)


class ViewNode(Node):
    """Thin ROS wrapper: subscriptions -> :mod:`inv_view.derive` -> publishers and server."""

    def __init__(self, *, context=None, namespace: str = topics.DEFAULT_NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('view', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        nss = self.declare_parameter(NAMESPACES.name, NAMESPACES.default).value
        try:
            fleet = parse_namespaces(nss)
        except ValueError as exc:
            raise ValueError(f'inv_view: invalid parameters: {exc}') from None
        specs = SPECS + tuple(s for ns in fleet for s in unit_specs(ns))
        v = declare(self, specs)
        errs = validate(v) + [e for ns in fleet for e in validate(v, f'ns.{_key(ns)}.')]
        if errs:
            raise ValueError('inv_view: invalid parameters: ' + '; '.join(errs))
        self._v = v
        self._ts = float(v['ts'])
        grid = derive.region_grid(*[int(n) for n in v['region_grid']])
        plan_eval = derive.subgrid_mask(grid, int(v['plan_stride']))
        every, rows = int(v['envelope_steps']), int(v['table_rows'])
        if fleet:
            self.units = [_Unit(ns, plant_params_from({k[len(p):]: x for k, x in v.items()
                                                       if k.startswith(p + 'plant.')}),
                                tuple(as_gain(v[p + 'gain']).ravel().tolist()),
                                self.resolve_topic_name(v[p + 'decisions_topic']), grid, every,
                                rows, plan_eval)
                          for ns, p in ((ns, f'ns.{_key(ns)}.') for ns in fleet)]
        else:
            self.units = [_Unit(self.get_namespace(), plant_params_from(v),
                                tuple(as_gain(v['gain']).ravel().tolist()),
                                self.resolve_topic_name(v['decisions_topic']), grid, every,
                                rows, plan_eval)]
        self.malformed = 0
        self.counts = {}
        self._schema_text = schema_text
        self._Decision, self._SetpointAck = Decision, SetpointAck
        self._Envelope, self._Region, self._Table = VoltageEnvelope, AchievableRegion, DecisionTable
        self._clock = self.get_clock()

        self.server = None
        if v['serve']:
            from inv_view.server import ViewServer   # on demand: the Foxglove SDK, only to serve
            try:
                self.server = ViewServer(host=v['host'], port=v['port'],
                                         backlog=v['client_backlog'],
                                         name=f'inv_view {", ".join(u.ns for u in self.units)}')
            except RuntimeError as exc:      # e.g. the port is taken: exit 2 with the reason
                raise ValueError(f'{exc} (choose another with -p port:=N, or ./run up '
                                 '--view N)') from None
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._qos = qos
        self.served = {}                         # fully qualified topic -> type
        for u in self.units:
            handlers = {topics.MEASUREMENT: self._on_measurement, topics.TRUTH: self._on_truth,
                        topics.SETPOINT_ACK: self._on_ack, topics.DECISIONS: self._on_decision}
            for rel, type_name in topics.TOPIC_TYPES.items():
                name = u.decisions if rel == topics.DECISIONS else topics.qualified(u.ns, rel)
                hook = handlers.get(rel)
                self._serve(name, type_name, None if hook is None else
                            (lambda data, hook=hook, u=u: hook(u, data)),
                            every=int(v['forward_every']) if rel in _HIGH_RATE else 1)
            for rel, type_name in view_topics.VIEW_TOPICS.items():
                full = topics.qualified(u.ns, rel)
                u.pubs[rel] = (self.create_publisher(_import_type(type_name), full,
                                                     QoSProfile(depth=100)), full)
                self._advertise(full, type_name)
        if v['feeder_topic']:               # a feeder under the fleet: its bus voltages
            self._serve(v['feeder_topic'], topics.BUS_VOLTAGES_TYPE, None)
        self._diag = v['diagnostics_topic']
        if self._diag:
            self.create_timer(1.0, self._look_for_diagnostics)
        self.create_timer(1.0 / float(v['region_rate']), self._publish_regions)
        self._stop = threading.Event()
        self.plan_maps = 0                       # plan maps completed (all namespaces)
        self.plan_cpu_s = 0.0                    # their CPU time, s
        self._planner = None
        if float(v['plan_rate']) > 0:
            self._planner = threading.Thread(target=self._plan_loop, name='view-plans',
                                             daemon=True)
            self._planner.start()
        where = (f'ws://{self.server.host}:{self.server.port}' if self.server is not None
                 else 'no server')
        self.get_logger().info(
            f'live view of {", ".join(u.ns for u in self.units)} on {where} (read-only), '
            f'{len(self.served)} topics ({sum(len(u.pubs) for u in self.units)} derived)')

    # -- serving -------------------------------------------------------------------------
    def _advertise(self, full: str, type_name: str) -> None:
        self.served[full] = type_name
        if self.server is not None:
            self.server.add_ros_topic(full, type_name, self._schema_text(type_name))

    def _serve(self, name: str, type_name: str, hook, every: int = 1) -> None:
        full = self.resolve_topic_name(name)
        if full in self.served:
            return
        self._advertise(full, type_name)
        server = self.server
        log = server.log if server is not None else None
        counts = self.counts
        counts[full] = 0
        now_ns = time.time_ns              # = the node's ROS clock (system time, no sim time)

        def callback(data, full=full):
            try:
                n = counts[full] = counts[full] + 1
                if log is not None and (every == 1 or n % every == 1):
                    log(full, data, now_ns())
                if hook is not None:
                    hook(data)
            except Exception as exc:     # nothing raises out of a callback
                self.malformed += 1
                self.get_logger().warning(f'{full}: message not handled: {exc}',
                                          throttle_duration_sec=1.0)
        self.create_subscription(_import_type(type_name), full, callback, self._qos, raw=True)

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

    def _publish(self, u: _Unit, rel: str, msg) -> None:
        pub, full = u.pubs[rel]
        pub.publish(msg)
        if self.server is not None:
            self.server.log(full, serialize_message(msg), time.time_ns())

    # -- inputs --------------------------------------------------------------------------
    def _on_measurement(self, u: _Unit, data: bytes) -> None:
        _, _, m, _ = MEASUREMENT.decode(data)
        if math.isfinite(m[3]) and math.isfinite(m[4]):
            u.x = (int(m[0]), int(m[1]), float(m[3]), float(m[4]), time.monotonic())

    def _on_ack(self, u: _Unit, data: bytes) -> None:
        ack = deserialize_message(data, self._SetpointAck)
        if not ack.accepted:
            return
        c = ack.certificate
        gain = tuple(float(g) for g in c.gain)
        if len(gain) != 4 or not all(map(math.isfinite, gain)) or check_gain(
                u.params, gain, self._ts):
            gain = u.gain
        ref = (float(ack.p_ref), float(ack.q_ref))
        if not all(map(math.isfinite, ref)):
            return
        u.in_force = (ref, float(c.u_min_worst), float(c.u_max_worst), gain)

    def _on_truth(self, u: _Unit, data: bytes) -> None:
        stamp, _, t, cid = VOLTAGE_TRUTH.decode(data)
        step, run_id, vg, um, u_min, u_max, violation, _count = t
        for w in u.windows.add(step, run_id, um, vg, violation, cid):
            self._publish_envelope(u, w, stamp, u_min, u_max)

    def _publish_envelope(self, u: _Unit, w, stamp_ns: int, u_min: float, u_max: float) -> None:
        m = self._Envelope()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        m.run_id, m.first_step, m.last_step, m.samples = w.run_id, w.first_step, w.last_step, w.samples
        m.u, m.u_lo, m.u_hi, m.u_min, m.u_max = w.u, w.u_lo, w.u_hi, float(u_min), float(u_max)
        nan = float('nan')
        m.u_pred_lo, m.u_pred_hi = (u.in_force[1:3] if u.in_force else (nan, nan))
        m.vg, m.vg_lo, m.vg_hi = w.vg, w.vg_lo, w.vg_hi
        m.vg_min, m.vg_max = u.params.vg_min, u.params.vg_max
        m.violations = w.violations
        m.certificate_id = w.certificate_id
        self._publish(u, view_topics.U_ENVELOPE, m)

    def _on_decision(self, u: _Unit, data: bytes) -> None:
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
        u.rows.appendleft(row)
        t = self._Table()
        t.header.stamp = self._clock.now().to_msg()
        t.rows = list(u.rows)
        self._publish(u, view_topics.DECISIONS_TABLE, t)

    # -- region --------------------------------------------------------------------------
    def _publish_regions(self) -> None:
        for u in self.units:
            try:
                self._publish_region(u)
            except Exception as exc:         # nothing raises out of a timer
                self.get_logger().warning(f'{u.ns}: region not computed: {exc}',
                                          throttle_duration_sec=5.0)

    def _publish_region(self, u: _Unit) -> None:
        if u.x is None:
            return
        step, run_id, p, q, _t = u.x
        nan = float('nan')
        x_ref, gain = (u.in_force[0], u.in_force[3]) if u.in_force else ((nan, nan), u.gain)
        reg = derive.achievable_region(u.params, u.grid, (p, q), gain, self._ts)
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
        m.plan_x0 = m.plan_reference = [nan, nan]
        plan = u.plan
        if plan is not None:
            pstep, _prun, pm, arrived = plan
            m.plan_evaluated, m.planned = pm.evaluated.tolist(), pm.planned.tolist()
            m.plan_step = pstep
            m.plan_x0 = list(pm.x0)
            m.plan_reference = list(pm.reference) if pm.reference is not None else [nan, nan]
            _, plo, phi = derive.column_outline(pm.points, pm.planned)
            m.planned_q_lo, m.planned_q_hi = plo.tolist(), phi.tolist()
            m.plan_evaluated_count = int(pm.evaluated.sum())
            m.planned_count = int(pm.planned.sum())
            m.plan_one_step_count = int((pm.one_step & pm.evaluated).sum())
            m.plan_compute_time_s = pm.compute_time_s
            m.plan_age_s = time.monotonic() - arrived
        self._publish(u, view_topics.REGION, m)

    # -- planned region (background) -----------------------------------------------------
    def _plan_loop(self) -> None:
        """Plan maps, one namespace after the other, at most ``plan_rate`` a second and
        ``plan_duty`` of one core; the thread runs at the lowest CPU priority (nice 19) so
        that the loop's processes go first."""
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except (AttributeError, OSError):    # not Linux: the duty cycle still bounds it
            pass
        period = 1.0 / float(self._v['plan_rate'])
        duty = float(self._v['plan_duty'])
        max_steps = int(self._v['plan_max_steps'])
        i = 0
        delay = 0.0
        while not self._stop.wait(delay):
            u = self.units[i % len(self.units)]
            i += 1
            x, in_force = u.x, u.in_force
            if x is None:
                delay = min(period, 0.2)
                continue
            step, run_id, p, q, arrived = x
            ref, gain = (in_force[0], in_force[3]) if in_force else (None, u.gain)
            t0 = time.monotonic()
            try:
                pm = derive.plan_map(u.params, u.grid, (p, q), gain, self._ts, reference=ref,
                                     evaluate=u.plan_eval, max_steps=max_steps,
                                     should_stop=self._stop.is_set)
            except Exception as exc:         # nothing raises out of the worker
                self.get_logger().warning(f'{u.ns}: plan map not computed: {exc}',
                                          throttle_duration_sec=10.0)
                pm = None
            if pm is not None:
                u.plan = (step, run_id, pm, arrived)
                self.plan_maps += 1
                self.plan_cpu_s += pm.compute_time_s
                cpu = pm.compute_time_s
            else:
                cpu = time.monotonic() - t0
            delay = max(period - (time.monotonic() - t0), cpu * (1.0 / duty - 1.0), 0.0)

    def destroy_node(self):
        stop = getattr(self, '_stop', None)
        if stop is not None:
            stop.set()
            if self._planner is not None:
                self._planner.join(10.0)
                self._planner = None
        if self.server is not None:
            self.server.stop()
            self.server = None
        return super().destroy_node()


def main(args=None) -> int:
    return run_node(ViewNode, args, specs=SPECS + (NAMESPACES,), name='view')


if __name__ == '__main__':
    raise SystemExit(main())
