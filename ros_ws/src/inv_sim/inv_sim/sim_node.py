"""Simulator node: publishes measurements and ground truth, applies commands (ZOH).

Topics (node namespace, default ``/inverter``): publishes ``measurement``
(inv_interfaces/Measurement) and ``truth`` (VoltageTruth), subscribes
``command`` (Command). Service ``~/restart`` (std_srvs/Trigger) restarts the
run from x0 with a new run id.

Modes: ``lockstep`` advances only when the command for the current step
arrived (deterministic, as fast as possible; ``stop_at_step`` pauses it and
a larger value resumes it); ``realtime`` steps on a wall timer of period ts and
applies the latest command (zero-order hold).

Real time: step k+1 is due at T0 + (k+1) ts on the host's monotonic clock and is taken at
a tick of the ts timer or the moment the command for step k arrives, as
:class:`inv_sim.schedule.RealtimeSchedule` decides. The read-only parameter ``timing``
says what a step whose command is missing does:

``wait`` (default)
    it waits for its own command: every step applies the law's command for that step's
    measurement, the loop the certificates prove. Real time is the pace the simulator
    keeps when the controller answers in time; otherwise it falls behind (a step taken
    when its command arrives is *waited*; a delayed simulator catches up this way, each
    step with its own command). More than ``max_lag`` behind, it gives up catching up:
    the backlog is counted as *missed periods* (real time lost, no step skipped).
``hold``
    the present-day behaviour, for studying late controllers: a step whose controller had
    a full period and did not answer is taken *late*, with the latest command held (a
    loop no certificate models); more than ``max_lag`` behind, the backlog is dropped.

No command at all: with ``timing: wait`` no step is taken (the measurement of the
current step stays the latest); in both policies, ``command_timeout`` seconds after the
last command (or the start of the run) without one, the simulator publishes an ERROR on
``/diagnostics`` at once (and logs it once), and every diagnostics message says so until
a command comes.

The plant simulated is the node's ``plant.*`` parameters: its true plant, which may differ
from the nominal plant the controller and the admission node compute with. ``control.delay``
(0 or 1, read-only) is the computation delay it applies: with 1 the command received for step
k acts over step k + 1 and the one in force before acts over step 0
(:class:`inv_sim.simulator.Simulator`); the lockstep and ``timing`` rules above are unchanged
(a step is still taken when the command for that step arrives, or, ``hold``, late with the
latest one), only what acts over the step is the command taken at the step before. The truth
of a step is the voltage of the command in force over it, with that command's certificate id.

At the start of the run (and of every restart) and once a second, in both modes, the node
publishes on ``/diagnostics`` the status ``<namespace>/sim: plant`` (OK) with values
``mode``, ``delay``, ``ts_s`` and the true plant (``r_ohm``, ``l_h``, ``omega_rad_s``), so a
recorded bag says which loop was run.

Once a second (realtime), and at the start of the run, the node publishes on
``/diagnostics`` (``<namespace>/sim: real time``, hardware_id the namespace; a recorder
that records ``/diagnostics`` keeps it in the bag) its timing policy (``timing``), the
counts, its lag behind real time now (``lag_s``) and the largest in that second
(``max_lag_s``): OK, WARN when a command was late or a period was missed since the last
one, ERROR when no command came for ``command_timeout``.
"""

from __future__ import annotations

import math
import time

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from rcl_interfaces.msg import SetParametersResult
from std_srvs.srv import Trigger
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from inv_core import PLANT_PARAM_SPECS, ParamSpec, plant_params_from
from inv_ros.cdr import COMMAND, MEASUREMENT, VOLTAGE_TRUTH
from inv_core.defaults import DEFAULT_TS
from inv_ros import topics
from inv_ros.guard import guarded
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare
from inv_interfaces.msg import Command, Measurement, VoltageTruth  # types of the topics

from inv_sim.grid import PROFILES, GridProfileConfig, MeasurementNoise, validate_profile
from inv_sim.schedule import LATE, NOT_DUE, TIMINGS, WAIT, RealtimeSchedule
from inv_sim.simulator import DELAYS, Simulator

MODES = ('lockstep', 'realtime')
_FRAME = b'inverter'
#: |u_P|, |u_Q| above this (V^2) are no inverter command (U would exceed 1e6 V).
_MAX_ABS_U2 = 1e12

SPECS = PLANT_PARAM_SPECS + (
    ParamSpec('ts', DEFAULT_TS, 'control period = simulation step', 's', 1e-6, 1.0, read_only=True),
    ParamSpec('mode', 'lockstep', 'stepping mode', choices=MODES, read_only=True),
    ParamSpec('x0', [0.0, 0.0], 'initial state [P, Q]', 'W, var', read_only=True),
    ParamSpec('run_id', 0, 'run id of the first run (0: from the clock)', min=0, max=2**31 - 1,
              read_only=True),
    ParamSpec('stop_at_step', -1, 'lockstep: publish no measurement after this step '
              '(-1: never stop); raise it to resume', 'steps', -1, 2**62),
    ParamSpec('resend_period', 0.05, 'lockstep: republish the measurement when its command '
              'has not arrived after this long', 's', 1e-3, 10.0),
    ParamSpec('wait_for', '', 'realtime: hold the plant at x0 (measurement repeated, commands '
              'ignored) until the ROS graph shows these subscriber counts, '
              '"topic:count, topic:count" (e.g. a recorder on every topic); "" = do not wait',
              read_only=True),
    ParamSpec('start_grace', 1.0, 'realtime: after those subscribers appeared, hold this much '
              'longer (DDS matching is asymmetric: a writer counts a reader before the reader '
              'takes its samples)', 's', 0.0, 60.0, read_only=True),
    ParamSpec('max_lag', 0.1, 'realtime: further behind its schedule than this, the simulator '
              'drops the backlog (counted as missed periods) instead of catching up', 's',
              1e-3, 10.0, read_only=True),
    ParamSpec('timing', 'wait', 'realtime: a step whose command is missing waits for it '
              '("wait": every step applies its own command, the loop the certificates prove; '
              'the lag behind real time is on /diagnostics) or, a period late, holds the latest '
              'command ("hold": for studying late controllers; outside the proof, labelled so '
              'in the bag and the audit)', choices=TIMINGS, read_only=True),
    ParamSpec('command_timeout', 2.0, 'realtime: this long without a command (since the last '
              'one or the start of the run), ERROR on /diagnostics; with timing "wait" no step '
              'is taken meanwhile', 's', 1e-3, 3600.0, read_only=True),
    ParamSpec('control.delay', 0, 'periods of computation delay of the simulated inverter: '
              '1 = the command received for step k acts over step k+1 (a DSP updating its PWM '
              'one period after sampling), over step 0 the one holding x0 at rest', 'periods',
              0, 1, read_only=True),
    ParamSpec('allow_restart', False, 'serve ~/restart (a plant disturbance: anyone on the DDS '
              'domain can call a service, so it is off unless a test or demo turns it on; '
              'docs/security.md §7)', read_only=True),
    ParamSpec('grid.kind', 'constant', 'grid voltage profile', choices=PROFILES),
    ParamSpec('grid.vg', 110.0, 'constant / initial / mean grid voltage', 'V'),
    ParamSpec('grid.vg2', 110.0, 'grid voltage after the step / at the ramp end', 'V'),
    ParamSpec('grid.at_step', 0, 'step of the step change / ramp start', 'steps', 0, 2**62),
    ParamSpec('grid.end_step', 1000, 'ramp end', 'steps', 0, 2**62),
    ParamSpec('grid.amplitude', 3.0, 'sine amplitude', 'V'),
    ParamSpec('grid.frequency', 5.0, 'sine frequency', 'Hz'),
    ParamSpec('grid.sigma', 0.05, 'random-walk standard deviation per step', 'V'),
    ParamSpec('grid.seed', 0, 'random-walk seed', min=0, max=2**31 - 1),
    ParamSpec('grid.period', 50, 'bang-bang half period', 'steps', 1, 2**31 - 1),
    ParamSpec('grid.hold', '', 'V_G overrides "step:V_G, step:V_G, ..." (replays a witness)',
              'steps:V'),
    ParamSpec('grid.rate', math.inf, 'slew bound of every profile but fault (.inf: none)', 'V/s'),
    ParamSpec('noise.p', 0.0, 'bound of the error added to the published P (0: off)', 'W',
              0.0, 1e6, read_only=True),
    ParamSpec('noise.q', 0.0, 'bound of the error added to the published Q (0: off)', 'var',
              0.0, 1e6, read_only=True),
    ParamSpec('noise.vg', 0.0, 'bound of the error added to the published V_G (0: off)', 'V',
              0.0, 1e3, read_only=True),
    ParamSpec('noise.seed', 0, 'measurement-noise seed', min=0, max=2**31 - 1, read_only=True),
    ParamSpec('noise.adversarial', False, 'noise at its bounds (V_G +, P/Q corners alternating) '
              'instead of uniform', read_only=True),
)

_GRID_KEYS = ('kind', 'vg', 'vg2', 'at_step', 'end_step', 'amplitude', 'frequency', 'sigma',
              'seed', 'period', 'rate')


def _entries(text) -> list:
    """The non-empty comma-separated entries of a list parameter, stripped."""
    return [t for t in (t.strip() for t in str(text).split(',')) if t]


def parse_hold(text: str) -> tuple:
    """``"120:114.4, 130:105.6"`` -> ((120, 114.4), (130, 105.6)); ValueError if malformed."""
    out = []
    for item in _entries(text):
        k, sep, v = item.partition(':')
        if not sep:
            raise ValueError(f'grid.hold entry {item!r} is not "step:V_G"')
        try:
            out.append((int(k), float(v)))
        except ValueError:
            raise ValueError(f'grid.hold entry {item!r} is not "step:V_G"') from None
    return tuple(out)


def parse_wait_for(text: str) -> tuple:
    """``"/a:2, /b:1"`` -> (('/a', 2), ('/b', 1)); ValueError if malformed."""
    out = []
    for item in _entries(text):
        topic, sep, n = item.rpartition(':')
        try:
            count = int(n)
        except ValueError:
            count = -1
        if not sep or not topic.startswith('/') or count < 0:
            raise ValueError(f'wait_for entry {item!r} is not "/topic:count"')
        out.append((topic, count))
    return tuple(out)


def grid_config(values: dict) -> GridProfileConfig:
    cfg = {k: values[f'grid.{k}'] for k in _GRID_KEYS}
    for k in ('vg', 'vg2', 'amplitude', 'frequency', 'sigma', 'rate'):
        cfg[k] = float(cfg[k])
    return GridProfileConfig(hold=parse_hold(values['grid.hold']), **cfg)


def validate(values: dict) -> list[str]:
    """Pure validator used at start-up and for every parameter change."""
    errs = []
    try:
        params = plant_params_from(values)
    except ValueError as exc:
        return [str(exc)]
    x0 = list(values['x0'])
    if len(x0) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in x0):
        errs.append(f'x0 must be two finite numbers [P, Q], got {x0!r}')
    ts = values['ts']
    if not (isinstance(ts, float) and math.isfinite(ts) and ts > 0):
        errs.append(f'ts must be a positive number of seconds, got {ts!r}')
    if values['mode'] not in MODES:
        errs.append(f'mode {values["mode"]!r} is unknown (one of: {", ".join(MODES)})')
    if values['control.delay'] not in DELAYS:
        errs.append(f'control.delay must be 0 or 1 (periods), got {values["control.delay"]!r}')
    if values['timing'] not in TIMINGS:
        errs.append(f'timing {values["timing"]!r} is unknown (one of: {", ".join(TIMINGS)})')
    try:
        parse_wait_for(values['wait_for'])
    except ValueError as exc:
        errs.append(str(exc))
    try:
        errs += validate_profile(grid_config(values), params.vg_min, params.vg_max)
    except (TypeError, ValueError) as exc:
        errs.append(str(exc))
    return errs


class SimNode(Node):
    """Thin ROS wrapper around :class:`inv_sim.simulator.Simulator`."""

    def __init__(self, *, context=None, namespace: str = topics.DEFAULT_NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('sim', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        self._values = declare(self, SPECS)
        errs = validate(self._values)
        if errs:
            raise ValueError('inv_sim: invalid parameters: ' + '; '.join(errs))
        params = plant_params_from(self._values)
        run_id = self._values['run_id'] or (int(time.time()) & 0x7FFFFFFF)
        noise = MeasurementNoise(self._values['noise.p'], self._values['noise.q'],
                                 self._values['noise.vg'], self._values['noise.seed'],
                                 self._values['noise.adversarial'])
        self.sim = Simulator(params, self._values['ts'], self._values['x0'],
                             grid_config(self._values), run_id=run_id, noise=noise,
                             delay=int(self._values['control.delay']))
        self._lockstep = self._values['mode'] == 'lockstep'
        self._stop_at = int(self._values['stop_at_step'])
        self._resend = float(self._values['resend_period'])
        self._awaiting = False        # measurement of sim.step published, command pending
        self._sent_ns = 0
        self._latest_u = None         # realtime: latest command (u_p, u_q, cert id, step)
        self._measured_ns = 0         # realtime: when the current measurement went out
        self._wait_for = parse_wait_for(self._values['wait_for'])
        self._started = not self._wait_for
        self._matched_at = None
        self.stale_commands = 0
        self.invalid_commands = 0
        self.resends = 0
        # realtime: see the module docstring
        self.timing_policy = self._values['timing']
        self.schedule = RealtimeSchedule(int(round(self.sim.ts * 1e9)),
                                         int(self._values['max_lag'] * 1e9),
                                         self.timing_policy)
        self._command_timeout_ns = int(self._values['command_timeout'] * 1e9)
        self._last_command_ns = 0     # realtime: when the last command of this run arrived
        self._silent = False          # realtime: command_timeout passed without a command
        self._run_k0 = 0
        self._diag_last = None        # (late, missed) at the last diagnostics

        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._pub_meas = self.create_publisher(Measurement, topics.MEASUREMENT, qos)
        self._pub_truth = self.create_publisher(VoltageTruth, topics.TRUTH, qos)
        self._k_meas, self._k_truth = self._pub_meas.topic_name, self._pub_truth.topic_name
        self.published = {self._k_meas: 0, self._k_truth: 0}
        self._clock = self.get_clock()
        self.create_subscription(Command, topics.COMMAND,
                                 guarded(self, 'command', self._on_command), qos, raw=True)
        # grid.kind feeder: V_G of step k+1 is the grid node's grid_vg of step k; in lockstep
        # the step waits for it as for its command (docs/feeder.md)
        self._feeder = self.sim.grid.cfg.kind == 'feeder'
        self._pending = None          # feeder, lockstep: (u_p, u_q, certificate id, step)
        if self._feeder:
            self.create_subscription(Measurement, topics.GRID_VG,
                                     guarded(self, 'grid_vg', self._on_grid_vg), qos)
        self.create_service(Trigger, '~/restart', guarded(self, 'restart', self._on_restart,
                                                          self._refuse_restart))
        self.add_on_set_parameters_callback(guarded(
            self, 'parameter change', self._on_set_parameters,
            lambda reason, _changes: SetParametersResult(successful=False, reason=reason)))
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics',
                                               QoSProfile(depth=100))
        self.published[self._pub_diag.topic_name] = 0
        #: the 1 Hz plant status (a runner that counts what was published stops it first)
        self.plant_timer = self.create_timer(1.0, guarded(self, 'plant diagnostics',
                                                          self._publish_plant))
        self._publish_plant()
        if self._lockstep:
            self._timer = self.create_timer(self._resend / 2.0,
                                            guarded(self, 'timer', self._watchdog))
            self._advance()
        else:
            self._timer = self.create_timer(self.sim.ts, guarded(self, 'timer', self._tick))
            self.create_timer(1.0, guarded(self, 'diagnostics', self._publish_diagnostics))
            self._publish_measurement()
        timing = '' if self._lockstep else f' timing={self.timing_policy}'
        self.get_logger().info(
            f'simulating {self._values["mode"]}{timing} ts={self.sim.ts * 1e3:g} ms '
            f'delay={self.sim.delay} run_id={self.sim.run_id} grid={self.sim.grid.cfg.kind}')

    # -- parameters ---------------------------------------------------------
    def _on_set_parameters(self, changes):
        values = dict(self._values)
        for p in changes:
            values[p.name] = p.value
        errs = validate(values)
        if errs:
            return SetParametersResult(successful=False, reason='; '.join(errs))
        old = self._values
        self._values = values
        self._stop_at = int(values['stop_at_step'])
        self._resend = float(values['resend_period'])
        if any(values[k] != old[k] for k in values if k.startswith('grid.')):
            cfg = grid_config(values)
            grid = self.sim.grid
            grid.cfg = cfg
            grid.set_hold(cfg.hold)
        return SetParametersResult(successful=True)

    # -- stepping -----------------------------------------------------------
    # Per-step messages go out as CDR bytes (inv_ros.cdr): rclpy's own
    # serialisation would cost more than the whole step.
    def _publish_measurement(self) -> None:
        m = self.sim.measurement()
        self._pub_meas.publish(MEASUREMENT.encode(
            self._clock.now().nanoseconds, _FRAME,
            (m.step, m.run_id, self.sim.ts, m.p, m.q, m.vg, m.v_alpha, m.v_beta, m.theta)))
        self.published[self._k_meas] += 1

    def _publish_truth(self, truth) -> None:
        pr = self.sim.params
        certificate_id = truth.tag or ''
        self._pub_truth.publish(VOLTAGE_TRUTH.encode(
            self._clock.now().nanoseconds, _FRAME,
            (truth.step, truth.run_id, truth.vg, truth.u_mag, pr.u_min, pr.u_max,
             truth.violation, truth.violation_count), certificate_id))
        self.published[self._k_truth] += 1

    def _advance(self) -> None:
        if self._stop_at >= 0 and self.sim.step > self._stop_at:
            self._awaiting = False
            return
        self._publish_measurement()
        self._awaiting = True
        self._sent_ns = time.monotonic_ns()

    @property
    def paused(self) -> bool:
        """Lockstep run held by ``stop_at_step`` (next measurement not published)."""
        return self._lockstep and not self._awaiting

    def _watchdog(self) -> None:
        if not self._awaiting:
            self._advance()          # resumes once stop_at_step allows it
        elif time.monotonic_ns() - self._sent_ns > self._resend * 1e9:
            self.resends += 1
            self._publish_measurement()
            self._sent_ns = time.monotonic_ns()

    def _on_command(self, data: bytes) -> None:
        try:
            _stamp, _frame, v, certificate_id = COMMAND.decode(data)
        except ValueError as exc:
            self.invalid_commands += 1
            self.get_logger().warning(f'ignored a command: {exc}', throttle_duration_sec=1.0)
            return
        step, run_id, u_p, u_q = v[0], v[1], v[2], v[3]
        if not (math.isfinite(u_p) and math.isfinite(u_q)
                and abs(u_p) <= _MAX_ABS_U2 and abs(u_q) <= _MAX_ABS_U2):
            self.invalid_commands += 1
            self.get_logger().warning(
                f'ignored a non-finite or out-of-range command for step {step}: '
                f'u=({u_p}, {u_q})',
                throttle_duration_sec=1.0)
            return
        if run_id != self.sim.run_id:
            self.stale_commands += 1
            return
        if self._lockstep:
            if not self._awaiting or step != self.sim.step:
                self.stale_commands += 1
                return
            if self._feeder and not self.sim.grid.fed(step + 1):
                self._pending = (u_p, u_q, certificate_id, step)
                return
            self._awaiting = False
            self._publish_truth(self.sim.apply(u_p, u_q, certificate_id))
            self._advance()
        else:
            self._latest_u = (u_p, u_q, certificate_id, step)
            self._last_command_ns = time.monotonic_ns()
            self._silent = False
            if self.schedule.running and step == self.sim.step:
                self._service(from_command=True)

    def _on_grid_vg(self, msg) -> None:
        if not math.isfinite(msg.vg) or msg.vg <= 0.0:
            self.get_logger().warning(f'ignored grid_vg {msg.vg!r} for step {msg.step}',
                                      throttle_duration_sec=1.0)
            return
        self.sim.grid.feed(int(msg.step) + 1, float(msg.vg))
        pend = self._pending
        if pend is not None and self._awaiting and pend[3] == self.sim.step \
                and self.sim.grid.fed(pend[3] + 1):
            self._pending = None
            self._awaiting = False
            self._publish_truth(self.sim.apply(pend[0], pend[1], pend[2]))
            self._advance()

    @property
    def timing(self) -> dict:
        """Realtime counts: on_time, waited, late, missed_periods (module docstring)."""
        return dict(self.schedule.counts)

    def silent_ns(self, now_ns: int) -> int:
        """Realtime: ns since the last command of this run (or the start of the run)."""
        return max(0, now_ns - self._last_command_ns) if self.schedule.running else 0

    def _publish_diagnostics(self) -> None:
        """Real-time counts, policy and lag on /diagnostics (see the module docstring)."""
        if not self.schedule.running:
            return
        now_ns = time.monotonic_ns()
        tm = self.schedule.counts
        now = (tm['late'], tm['missed_periods'])
        worse = self._diag_last is not None and now != self._diag_last
        self._diag_last = now
        lag = self.schedule.reset_max_lag()
        silent = self.silent_ns(now_ns)
        ds = DiagnosticStatus()
        ds.name = f'{self.get_namespace().rstrip("/")}/sim: real time'
        ds.hardware_id = self.get_namespace()
        if silent > self._command_timeout_ns:
            ds.level = DiagnosticStatus.ERROR
            ds.message = (f'no command for {silent * 1e-9:.3f} s (command_timeout '
                          f'{self._command_timeout_ns * 1e-9:g} s): '
                          + ('no step taken, waiting at step ' if self.timing_policy == 'wait'
                             else 'the latest command held since step ') + str(self.sim.step))
        elif worse:
            ds.level = DiagnosticStatus.WARN
            ds.message = ('a command was late or a period missed in the last second'
                          if self.timing_policy == 'hold' else
                          f'more than max_lag behind real time: {tm["missed_periods"]} '
                          'periods not caught up so far (every step with its own command)')
        else:
            ds.level = DiagnosticStatus.OK
            ds.message = 'every step with its own command' if tm['late'] == 0 else \
                'no late command in the last second'
        values = (('timing', self.timing_policy), ('delay', self.sim.delay),
                  ('run_id', self.sim.run_id),
                  ('step', self.sim.step),
                  ('steps', self.sim.step - self._run_k0), ('on_time', tm['on_time']),
                  ('waited', tm['waited']), ('late', tm['late']),
                  ('missed_periods', tm['missed_periods']),
                  ('lag_s', f'{self.schedule.lag_ns(now_ns) * 1e-9:.6f}'),
                  ('max_lag_s', f'{lag * 1e-9:.6f}'), ('period_s', f'{self.sim.ts:g}'),
                  ('command_timeout_s', f'{self._command_timeout_ns * 1e-9:g}'),
                  ('silent_s', f'{silent * 1e-9:.3f}'))
        self._publish_status(ds, values)

    def _publish_status(self, ds, values) -> None:
        """One DiagnosticStatus with its key/values on /diagnostics, counted."""
        ds.values = [KeyValue(key=k, value=str(v)) for k, v in values]
        arr = DiagnosticArray()
        arr.header.stamp = self._clock.now().to_msg()
        arr.status = [ds]
        self._pub_diag.publish(arr)
        self.published[self._pub_diag.topic_name] += 1

    def _publish_plant(self) -> None:
        """The simulated loop (mode, delay, true plant) on /diagnostics (module docstring)."""
        pr = self.sim.params
        ds = DiagnosticStatus()
        ds.name = f'{self.get_namespace().rstrip("/")}/sim: plant'
        ds.hardware_id = self.get_namespace()
        ds.level = DiagnosticStatus.OK
        ds.message = (f'simulated plant R={pr.r:g} ohm L={pr.l:g} H omega={pr.omega:g} rad/s, '
                      f'computation delay {self.sim.delay} period(s)')
        values = (('mode', self._values['mode']), ('delay', self.sim.delay),
                  ('ts_s', f'{self.sim.ts:g}'), ('run_id', self.sim.run_id),
                  ('r_ohm', repr(pr.r)), ('l_h', repr(pr.l)), ('omega_rad_s', repr(pr.omega)))
        self._publish_status(ds, values)

    def _check_silence(self, now_ns: int) -> None:
        """ERROR on /diagnostics at once when command_timeout passed without a command."""
        if self._silent or self.silent_ns(now_ns) <= self._command_timeout_ns:
            return
        self._silent = True
        self.get_logger().error(
            f'no command for {self._command_timeout_ns * 1e-9:g} s (command_timeout): '
            + ('no step is taken until one comes (timing wait)' if self.timing_policy == 'wait'
               else 'the latest command is held (timing hold)'))
        self._publish_diagnostics()

    def _tick(self) -> None:
        # Until the expected subscribers are matched and the first command arrived, the
        # plant is held (not stepped) and its measurement repeated, so nodes that start
        # later (and a recorder) join before the run begins.
        if not self._started:
            if any(self.count_subscribers(t) < n for t, n in self._wait_for):
                self._latest_u = None
                self._publish_measurement()
                return
            now = time.monotonic()
            if self._matched_at is None:
                self._matched_at = now
            if now - self._matched_at < self._values['start_grace']:
                self._latest_u = None
                self._publish_measurement()
                return
            self._started = True
            self.get_logger().info(f'subscribers present ({self._values["wait_for"]}): running')
        if not self.schedule.running:
            self.schedule.start(time.monotonic_ns())
            self._last_command_ns = self.schedule.next_ns
            self._run_k0 = self.sim.step
            self._publish_diagnostics()        # the policy is in the bag from the start
        self._service(from_command=False)
        self._check_silence(time.monotonic_ns())

    def _service(self, *, from_command: bool) -> None:
        """Take the next step if the schedule says so (realtime; module docstring)."""
        now = time.monotonic_ns()
        if self._latest_u is None:
            # no command yet in this run (the controller has not answered its first
            # measurement): repeat the measurement at the tick, nothing to apply
            if not from_command and self.schedule.due(now):
                self._publish_measurement()
                self._measured_ns = now
                self.schedule.hold(now)
            return
        u_p, u_q, cid, step = self._latest_u
        kind = self.schedule.decide(now, own_command=step == self.sim.step,
                                    measured_ns=self._measured_ns, from_command=from_command)
        if kind in (NOT_DUE, WAIT):
            return
        if kind == LATE:
            self.get_logger().warning(
                f'step {self.sim.step}: no command within a period of its measurement; the '
                f'command of step {step} is held (timing hold)', throttle_duration_sec=5.0)
        self._publish_truth(self.sim.apply(u_p, u_q, cid))
        self._publish_measurement()
        self._measured_ns = time.monotonic_ns()
        self.schedule.stepped(now)

    @staticmethod
    def _refuse_restart(reason: str, _request, response):
        response.success = False
        response.message = reason
        return response

    def _on_restart(self, request, response):
        if not self.get_parameter('allow_restart').value:
            response.success = False
            response.message = ('restart refused: allow_restart is false on this simulator '
                                '(docs/security.md §7)')
            self.get_logger().warning(response.message, throttle_duration_sec=1.0)
            return response
        new_id = (self.sim.run_id + 1) & 0x7FFFFFFF or 1
        self.sim.restart(new_id)
        self._latest_u = None
        if self.schedule.running:
            self.schedule.start(time.monotonic_ns())
            self._last_command_ns = self.schedule.next_ns
            self._silent = False
            self._run_k0 = 0
        self.get_logger().warning(f'simulator restarted: run_id={new_id}, state x0={self.sim.x0}')
        self._publish_plant()
        if self._lockstep:
            self._advance()
        else:
            self._publish_measurement()
        response.success = True
        response.message = f'restarted, run_id={new_id}'
        return response


def main(args=None) -> int:
    return run_node(SimNode, args, specs=SPECS, name='sim')


if __name__ == '__main__':
    raise SystemExit(main())
