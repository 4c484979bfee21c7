"""The node suite in one process (like a component container), without launch.

:class:`Suite` creates the simulator, controller and admission nodes (and,
optionally, the recorder) in one rclpy Context with one shared configuration
(plant, gain, period: one source), spins them on one executor thread, and
offers the operations a scripted operator or a test needs: advance the
lockstep simulator to a step and hold it there, call the admission service,
restart the simulator.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
from rclpy.parameter import Parameter

from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_core.waiting import wait_until

from inv_ros.spin import SpinThread
from inv_ros.topics import DEFAULT_NAMESPACE, REQUEST_SETPOINT, TOPIC_TYPES

from inv_bringup.names import admission_namespace, check_namespace, recorded_topics, suite_names
from inv_admission.admission_node import AdmissionNode
from inv_auth.keys import KeyPaths, KeySet, ephemeral_keyset, load_private_key
from inv_auth.signed import RequestFields, sign_message
from inv_bag.recorder_node import Recorder
from inv_bringup.up import new_pairing_token
from inv_controller.controller_node import ControllerNode
from inv_interfaces.srv import RequestSetpoint
from inv_sim.sim_node import SimNode

__all__ = ['SuiteConfig', 'Suite', 'make_executor', 'SuiteTimeout', 'release']

#: Every topic the suite in the default namespace publishes, with its type (what the
#: recorder records); :attr:`Suite.topics` for a suite's own namespace.
TOPICS = recorded_topics(DEFAULT_NAMESPACE)


class SuiteTimeout(TimeoutError):
    """A bounded wait of the suite ran out."""


@dataclass(frozen=True)
class SuiteConfig:
    """One configuration shared by every node of the suite."""

    params: PlantParams = field(default_factory=PlantParams)
    gain: tuple = DEFAULT_GAIN                   # the shipped configuration (inv_core.defaults)
    ts: float = DEFAULT_TS
    mode: str = 'lockstep'
    x0: tuple = (0.0, 0.0)
    grid: dict = field(default_factory=dict)     # grid.* parameters of the simulator
    # declared grid envelope {rate V/s, measurement_error V, recovery s} (admission and
    # controller; the simulator's profile honours the rate unless its grid sets one)
    envelope: dict = field(default_factory=dict)
    # sensor noise {p W, q var, vg V, seed, adversarial}: the simulator adds it, the
    # admission node and the controller assume its bounds
    noise: dict = field(default_factory=dict)
    # the simulated (true) plant when it differs from ``params`` (the nominal plant of the
    # law and the certificates); None: ``params``
    true_params: PlantParams | None = None
    # the model the admission node and the controller prove: {'plant.uncertainty.l_lo':
    # H, ..., 'control.delay': periods} (inv_core.MODEL_PARAM_SPECS); empty: nominal
    model: dict = field(default_factory=dict)
    # further parameters of the admission node only ({'plant.alarm_window': 20000, ...})
    admission: dict = field(default_factory=dict)
    lead_steps: int = 20
    max_measurement_age: float = 0.5
    stop_at_step: int = -1
    record: str | None = None                    # .mcap path, or None
    executor: str = 'events'                     # events | single
    allow_gain_parameter: bool = False           # controller gain settable at run time
    allow_restart: bool = True                   # simulator ~/restart served (tests, demo)

    def plant_overrides(self, true: bool = False) -> list:
        """``plant.*`` parameters: the nominal plant, or (``true``) the simulated one."""
        p = self.true_params if true and self.true_params is not None else self.params
        return [Parameter(f'plant.{k}', value=float(v)) for k, v in p.as_dict().items()]

    def model_overrides(self) -> list:
        """``plant.uncertainty.*`` / ``control.delay`` of the admission node and the
        controller (float bounds, integer delay)."""
        return [Parameter(k, value=int(v) if k == 'control.delay' else float(v))
                for k, v in (self.model or {}).items()]


def make_executor(kind: str, context):
    """``events`` (rclpy's experimental EventsExecutor) or ``single`` (SingleThreadedExecutor)."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    raise ValueError(f'executor {kind!r} is unknown (events or single)')


class Suite:
    """Simulator, controller, admission (and recorder) in one context and executor.

    Use as a context manager; :meth:`close` stops and destroys everything (bounded).

    Parameters
    ----------
    cfg : SuiteConfig
        The shared configuration.
    context : rclpy.Context, optional
        Context to create the nodes in (default: a new one, shut down by :meth:`close`).
    namespace : str
        Namespace of every node and name of the suite (default ``/inverter``): suites in
        different namespaces run side by side on one domain.
    pairing_token : str, optional
        Token given to the controller and the admission node (parameter
        ``pairing_token``): the controller applies only setpoints carrying it. Default:
        a new random token per suite.
    auth : KeySet or path or None
        The key set the nodes use (paths passed as ``keys_dir`` parameters) and that
        :meth:`request` signs with (its operator key). None (default): a throw-away
        key set (:func:`inv_auth.keys.ephemeral_keyset`) in a temporary directory,
        removed by :meth:`close`. A path: an existing key directory.
    """

    def __init__(self, cfg: SuiteConfig, *, context=None, namespace: str = DEFAULT_NAMESPACE,
                 pairing_token: str | None = None, auth=None) -> None:

        self.cfg = cfg
        self.namespace = check_namespace(namespace)
        self.names = suite_names(self.namespace)
        self.topics = recorded_topics(self.namespace)
        self.pairing_token = new_pairing_token() if pairing_token is None else str(pairing_token)
        self.keys, self._keys_tmp = _keyset(auth)
        kdir = [Parameter('keys_dir', value=str(self.keys.paths.keys_dir))]
        pair = [Parameter('pairing_token', value=self.pairing_token)]
        self._own_context = context is None
        if context is None:
            context = rclpy.Context()
            rclpy.init(context=context)
        self.context = context
        plant = cfg.plant_overrides()
        gain = [float(v) for v in cfg.gain]
        self.nodes = []
        try:
            self.recorder = None
            if cfg.record:
                Path(cfg.record).parent.mkdir(parents=True, exist_ok=True)
                # rclpy jazzy's EventsExecutor cannot deliver message info: take
                # publish_time from the header stamps instead (see recorder_node).
                self.recorder = Recorder(context=context, output=str(cfg.record),
                                         topics=list(self.topics.items()),
                                         source_timestamps=cfg.executor != 'events')
                self.nodes.append(self.recorder)
            env = dict(cfg.envelope or {})
            nz = dict(cfg.noise or {})
            assumed = [Parameter(f'noise.{k}', value=float(nz[k])) for k in ('p', 'q', 'vg')
                       if k in nz]
            ctl_env = [Parameter(f'grid.{k}', value=float(env[k]))
                       for k in ('rate', 'measurement_error') if k in env]
            adm_env = ctl_env + ([Parameter('grid.recovery', value=float(env['recovery']))]
                                 if 'recovery' in env else [])
            self.controller = ControllerNode(
                context=context, namespace=self.namespace, parameter_overrides=plant + [
                    Parameter('ts', value=float(cfg.ts)), Parameter('gain', value=gain),
                    Parameter('allow_gain_parameter', value=bool(cfg.allow_gain_parameter)),
                    # lockstep: a plan's start never waits for its proof ahead of time
                    Parameter('plan.max_start_delay_steps',
                              value=0 if cfg.mode == 'lockstep' else 1000)]
                + kdir + pair
                + ctl_env + assumed + cfg.model_overrides())
            self.nodes.append(self.controller)
            adm = [Parameter('ts', value=float(cfg.ts)), Parameter('gain', value=gain),
                   Parameter('lead_steps', value=int(cfg.lead_steps)),
                   Parameter('max_measurement_age', value=float(cfg.max_measurement_age)),
                   *pair, *kdir, Parameter('controller_node', value=self.names['controller'])]
            self.admission = AdmissionNode(context=context,
                                           namespace=admission_namespace(self.namespace),
                                           parameter_overrides=plant + adm + adm_env + assumed
                                           + cfg.model_overrides()
                                           + [Parameter(k, value=v) for k, v in
                                              (cfg.admission or {}).items()])
            self.nodes.append(self.admission)
            self.operator = rclpy.create_node('operator', namespace=self.namespace,
                                              context=context)
            self.nodes.append(self.operator)
            self.client = self.operator.create_client(RequestSetpoint,
                                                      self.names[REQUEST_SETPOINT])
            grid_cfg = dict(cfg.grid)
            if 'rate' in env and 'rate' not in grid_cfg:
                grid_cfg['rate'] = float(env['rate'])     # the grid honours the declared rate
            grid = [Parameter(f'grid.{k}', value=v) for k, v in grid_cfg.items()]
            grid += [Parameter(f'noise.{k}', value=(bool(v) if k == 'adversarial' else
                                                    int(v) if k == 'seed' else float(v)))
                     for k, v in nz.items()]
            self.sim = SimNode(context=context, namespace=self.namespace,
                               parameter_overrides=cfg.plant_overrides(true=True) + grid + [
                Parameter('ts', value=float(cfg.ts)), Parameter('mode', value=cfg.mode),
                Parameter('x0', value=[float(v) for v in cfg.x0]),
                Parameter('stop_at_step', value=int(cfg.stop_at_step)),
                Parameter('allow_restart', value=bool(cfg.allow_restart)),
                # the simulated inverter runs the delay the certificates prove (one model)
                Parameter('control.delay', value=int((cfg.model or {}).get('control.delay', 0)))])
            self.nodes.append(self.sim)
            self.executor = make_executor(cfg.executor, context)
            for n in self.nodes:
                self.executor.add_node(n)
            self.spin = SpinThread(self.executor).start()
        except BaseException:
            self._destroy()
            raise

    # -- operations -----------------------------------------------------------
    def run_to(self, step: int, timeout: float = 60.0) -> None:
        """Lockstep: let the simulator publish measurements up to ``step`` and hold there.

        Returns when the admission node has seen measurement ``step`` and the
        simulator has applied its command (bounded by ``timeout``).
        """
        res = self.sim.set_parameters([Parameter('stop_at_step', value=int(step))])[0]
        if not res.successful:
            raise ValueError(res.reason)
        def held() -> bool:
            lt = self.admission.core.latest
            if self.sim.paused and self.sim.sim.step == step + 1 and lt is not None \
                    and lt.step == step and lt.run_id == self.sim.sim.run_id:
                return True
            if self.spin.error is not None:
                raise RuntimeError(f'executor thread failed: {self.spin.error!r}')
            return False
        if wait_until(held, timeout=timeout, period=0.001):
            return
        raise SuiteTimeout(f'simulator did not reach step {step} within {timeout} s '
                           f'(at step {self.sim.sim.step})')

    def signed_request(self, p_ref: float, q_ref: float, mode: str = '', dry_run: bool = False,
                       *, plan: bool = False, key=None, namespace: str | None = None):
        """A RequestSetpoint request signed with ``key`` (default: the operator key) for
        this suite (or ``namespace``)."""
        return sign_message(RequestSetpoint.Request(
            p_ref=float(p_ref), q_ref=float(q_ref), mode=mode, dry_run=bool(dry_run),
            plan=bool(plan)), self.keys.operator if key is None else key, RequestFields,
            self.namespace if namespace is None else namespace)

    def request(self, p_ref: float, q_ref: float, mode: str = '', dry_run: bool = False,
                timeout: float = 10.0, plan: bool = False, *, sign: bool = True, req=None):
        """Call the admission service (from outside the executor thread); the response.

        The request is signed with the suite's operator key unless ``sign`` is false;
        ``req``: send this RequestSetpoint request as it is instead.
        """
        if not self.client.wait_for_service(timeout_sec=timeout):
            raise SuiteTimeout('admission service not available')
        if req is None and sign:
            try:
                req = self.signed_request(p_ref, q_ref, mode, dry_run, plan=plan)
            except ValueError:          # EncodingError: a NaN target cannot be signed
                req = None
        if req is None:
            req = RequestSetpoint.Request(p_ref=float(p_ref), q_ref=float(q_ref), mode=mode,
                                          dry_run=bool(dry_run), plan=bool(plan))
        fut = self.client.call_async(req)
        done = threading.Event()
        fut.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout):
            self.client.remove_pending_request(fut)
            raise SuiteTimeout(f'no answer to request [{p_ref}, {q_ref}] within {timeout} s')
        return fut.result()

    def published(self) -> dict:
        """Messages published per (fully qualified) topic by the suite's nodes (summed over
        the nodes on a shared topic: the simulator and the admission node both publish on
        ``/diagnostics``)."""
        out = {}
        for n in (self.sim, self.controller, self.admission):
            for topic, count in n.published.items():
                # a node counts under its topic's name; the key is the name in this suite
                rel = topic.rstrip('/').rsplit('/', 1)[-1]
                key = self.names[rel] if rel in TOPIC_TYPES else topic
                out[key] = out.get(key, 0) + count
        return out

    def restart_sim(self, *, hold_at: int | None = 0, timeout: float = 10.0) -> int:
        """Restart the simulator through its ``~/restart`` service; the new run id.

        ``hold_at``: the lockstep step the new run stops at (so the caller decides
        when it goes on); None keeps ``stop_at_step`` as it is.
        """
        from std_srvs.srv import Trigger
        if hold_at is not None:
            res = self.sim.set_parameters([Parameter('stop_at_step', value=int(hold_at))])[0]
            if not res.successful:
                raise ValueError(res.reason)
        cli = self.operator.create_client(Trigger, self.names['sim'] + '/restart')
        try:
            if not cli.wait_for_service(timeout_sec=timeout):
                raise SuiteTimeout('simulator restart service not available')
            done = threading.Event()
            fut = cli.call_async(Trigger.Request())
            fut.add_done_callback(lambda _f: done.set())
            if not done.wait(timeout) or not fut.result().success:
                raise SuiteTimeout(f'simulator did not restart within {timeout} s')
        finally:
            self.operator.destroy_client(cli)
        return self.sim.sim.run_id

    # -- teardown ---------------------------------------------------------------
    def _destroy(self) -> None:
        release(reversed(self.nodes), getattr(self, 'recorder', None),
                self.context if self._own_context else None, getattr(self, '_keys_tmp', None))
        self.nodes, self._keys_tmp = [], None

    def close(self) -> None:
        if hasattr(self, 'spin'):
            self.spin.stop()
        self._destroy()

    def __enter__(self) -> 'Suite':
        return self

    def __exit__(self, *exc) -> None:
        self.close()



def release(nodes, recorder, context, keys_tmp) -> None:
    """The end of an in-process suite (one inverter's or a fleet's): destroy ``nodes`` in the
    order given (``recorder`` closed first, so its bag ends valid), shut ``context`` down
    (None: not the suite's own) and remove the throw-away key set ``keys_tmp`` (None: the
    caller's). Never raises: it runs after failures too."""
    import shutil
    for n in nodes:
        try:
            if n is recorder:
                n.close()
            n.destroy_node()
        except Exception:  # noqa: BLE001  teardown after a failure: release the rest anyway
            pass
    if context is not None:
        rclpy.try_shutdown(context=context)
    if keys_tmp is not None:
        shutil.rmtree(keys_tmp, ignore_errors=True)


def _keyset(auth):
    """``(KeySet, temporary directory or None)`` for :class:`Suite`'s ``auth`` option."""
    if isinstance(auth, KeySet):
        return auth, None
    if auth is None:
        import tempfile
        tmp = tempfile.mkdtemp(prefix='inv-keys-')
        return ephemeral_keyset(tmp), tmp
    paths = KeyPaths.resolve(auth, env={})
    d = paths.keys_dir
    return KeySet(paths=paths, operator=load_private_key(paths.operator_key, what='operator key'),
                  dispatcher=load_private_key(d / 'dispatcher.key', what='dispatcher key'),
                  admission=load_private_key(paths.admission_key, what='admission key')), None

