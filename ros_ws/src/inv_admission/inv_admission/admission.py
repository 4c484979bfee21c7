"""Admission core (ROS-free): answer setpoint requests with certificates.

(Over 600 lines on purpose: one request's path, single setpoint, plan, fleet reservation or
write window, reads and writes the same schedule of setpoints in force; split, each part
would hold a copy of it.)

When does a new setpoint take effect? The admission node plans it for
``start_step = k + lead_steps``, where k is the step of the latest
measurement, and the controller applies it to the measurement of that step
(see :mod:`inv_controller.controller`). The certificate starts from the state
at ``start_step``, predicted exactly: with the measured d cancelled by the
law, the error to the setpoint in force obeys ``e_{j+1} = (phi - gamma B K) e_j``
whatever V_G does, so x at ``start_step`` follows from x_k and the setpoints
scheduled in between, with no uncertainty. The controller re-verifies from
its measured state at the switch, so a late delivery is caught, not trusted.

Under a plant box or a computation delay (``AdmissionConfig.uncertainty`` / ``delay``,
the ``plant.uncertainty.*`` and ``control.delay`` parameters) every sound certificate is
the robust one (``inv_certificate``: for every plant of the box, the delayed loop). The
nominal prediction of the state at the switch is then one point of the set the true state
can be in: a single setpoint or a plan under a plant box (without a delay or noise) is
certified from the box of the states every plant of it can be in at the switch
(:meth:`Admission.start_state`, :meth:`Admission.model_at`; a plan is searched and proved
under the model, :func:`inv_admission.planning.plan_in_time`); fleet shares and the delayed
loop start from the nominal point, and what applies there is the controller's re-proof from
its measured state at the switch, under the same model, which refuses a setpoint the true
state does not support.

Against a SunSpec device (``AdmissionConfig.write_window``) a single setpoint is certified
over the driver's measured write window (:meth:`Admission.on_write_window`;
:func:`inv_certificate.window.certify_window`); plans are not made (docs/device.md).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from inv_core import DELAYS, PlantParams, as_gain, check_gain, checks, closed_loop_matrix

from inv_certificate.certificate import LOOP_MODES, MODES, Certificate, CertificateError, certify
from inv_certificate.envelope import GridEnvelope, SensorNoise, state_box
from inv_certificate.robust_plan import state_set
from inv_certificate.uncertainty import PlantUncertainty
from inv_certificate.window import certify_window

from inv_admission import planning
from inv_admission.device_window import DeviceWindow
from inv_admission.grid_monitor import GridMonitor, validate_monitor
from inv_admission.suggestions import SuggestionCache, SuggestionSearch

#: A measurement more than this many steps after the latest one is not of the running loop.
MAX_STEP_GAP = 100_000
#: A new run (a simulator restart) is taken when first seen below this step: the node's
#: measurement reader keeps only the newest ``MEASUREMENT_DEPTH`` samples (admission_node).
NEW_RUN_STEPS = 1000

__all__ = ['SOUND_MODES', 'MAX_STEP_GAP', 'AdmissionConfig', 'DeviceWindow', 'validate_config',
           'Outcome', 'Admission']

#: Modes whose admission is a proof for the loop the nodes run (the sampled ZOH loop);
#: only these schedule setpoints. ``continuous`` proves the continuous-time loop,
#: ``steady`` a necessary condition, ``paper`` the paper's SDPs: never scheduled.
SOUND_MODES = tuple(LOOP_MODES)


@dataclass(frozen=True)
class AdmissionConfig:
    """Configuration of the admission core.

    params, gain, ts : the plant, K and the control period (s) the controller runs.
    lead_steps : steps between the latest measurement and the switch.
    max_age_s : a measurement whose stamp is older than this (s, node clock) is stale.
    default_mode : mode of a request that names none.
    max_abs_power : |P_ref|, |Q_ref| above this (W, var) are refused as out of range.
    hold_ref : setpoint in force at the start of a simulator run.
    suggestion_points : points of the vectorised map along the suggestion segment.
    suggestion_margin : a suggestion is admitted with at least this margin to both limits, V.
    grid_rate : declared bound on |dV_G/dt| (V/s); inf: the box (certificates as before).
    grid_measurement_error : error bound of one V_G measurement (V).
    grid_recovery_s : time (s) within the envelope before admissions resume after a break.
    noise : per-step sensor-noise bounds (P W, Q var, V_G V); zeros: exact measurements.
    uncertainty : box of the true plant ``((r_lo, r_hi), (l_lo, l_hi), omega band or None)``
        (ohm, H, rad/s; :meth:`PlantUncertainty.as_tuple`); None: the nominal ``params``.
    delay : periods of computation delay of the loop (0 or 1; 1 needs a finite grid_rate).
    write_window : certify over a device's write window (:meth:`Admission.on_write_window`)
        instead of from the state at an exact switch step.
    """

    params: PlantParams
    gain: tuple
    ts: float = 1e-3
    lead_steps: int = 20
    max_age_s: float = 0.5
    default_mode: str = 'sampled'
    max_abs_power: float = 1e6
    hold_ref: tuple = (0.0, 0.0)
    suggestion_points: int = 33
    suggestion_margin: float = 0.05          # V: a suggestion keeps this much from both limits
    grid_rate: float = math.inf
    grid_measurement_error: float = 0.0
    grid_recovery_s: float = 0.5
    noise: tuple = (0.0, 0.0, 0.0)
    uncertainty: tuple | None = None
    delay: int = 0
    write_window: bool = False


def _finite(v) -> bool:
    return checks.is_finite_real(v)


def validate_config(cfg: AdmissionConfig) -> list[str]:
    """Every problem with ``cfg``, as sentences (empty: valid); used at start-up."""
    errs = []
    if not isinstance(cfg.params, PlantParams):
        errs.append(f'params must be a PlantParams, got {type(cfg.params).__name__}')
    if not (_finite(cfg.ts) and cfg.ts > 0):
        errs.append(f'ts must be a positive number of seconds, got {cfg.ts!r}')
    try:
        as_gain(cfg.gain)
    except ValueError as exc:
        errs.append(str(exc))
    else:
        reason = None if errs else check_gain(cfg.params, cfg.gain, cfg.ts)
        if reason:
            errs.append(reason + '; no certificate can be given for it')
    if isinstance(cfg.lead_steps, bool) or not isinstance(cfg.lead_steps, int) or cfg.lead_steps < 1:
        errs.append(f'lead_steps must be an integer >= 1, got {cfg.lead_steps!r}')
    if not (_finite(cfg.max_age_s) and cfg.max_age_s > 0):
        errs.append(f'max_measurement_age must be a positive number of seconds, got {cfg.max_age_s!r}')
    if cfg.default_mode not in MODES:
        errs.append(f'default_mode {cfg.default_mode!r} is unknown (one of: {", ".join(MODES)})')
    if not (_finite(cfg.max_abs_power) and cfg.max_abs_power > 0):
        errs.append(f'max_abs_power must be a positive number (W, var), got {cfg.max_abs_power!r}')
    hold = tuple(cfg.hold_ref)
    if len(hold) != 2 or not all(_finite(v) for v in hold):
        errs.append(f'hold_ref must be two finite numbers [P, Q], got {list(hold)!r}')
    if isinstance(cfg.suggestion_points, bool) or not isinstance(cfg.suggestion_points, int) \
            or cfg.suggestion_points < 2:
        errs.append(f'suggestion_points must be an integer >= 2, got {cfg.suggestion_points!r}')
    if not (_finite(cfg.suggestion_margin) and cfg.suggestion_margin >= 0):
        errs.append(f'suggestion_margin must be a number of volts >= 0, got {cfg.suggestion_margin!r}')
    errs += validate_monitor(cfg.grid_rate, cfg.grid_measurement_error, cfg.grid_recovery_s)
    try:
        SensorNoise(*tuple(cfg.noise))
    except (CertificateError, TypeError) as exc:
        errs.append(f'noise bounds [P W, Q var, V_G V]: {exc}')
    if cfg.uncertainty is not None:
        try:
            PlantUncertainty(*tuple(cfg.uncertainty))
        except (TypeError, ValueError) as exc:
            errs.append(f'plant.uncertainty: {exc}')
    if isinstance(cfg.delay, bool) or cfg.delay not in DELAYS:
        errs.append(f'control.delay must be one of {list(DELAYS)} periods, got {cfg.delay!r:.40}')
    elif cfg.delay and not (_finite(cfg.grid_rate) and cfg.grid_rate < math.inf):
        errs.append('control.delay = 1 needs a finite grid.rate: with the whole command '
                    'delayed the plant sees the V_G change between two samples, unbounded in '
                    'the box model (nothing is certifiable)')
    return errs


@dataclass(frozen=True)
class Outcome:
    """What the node answers and publishes for one request."""

    refused: bool
    error: str = ''
    admitted: bool = False
    scheduled: bool = False           # published to the controller for start_step
    certificate: Certificate | None = None
    certificate_id: str = ''
    start_step: int = 0
    run_id: int = 0
    suggestion: tuple | None = None
    plan: object | None = None        # inv_certificate.plan.Plan when a plan was asked for
    plan_status: str = ''             # '' (none asked) | direct | planned | unreachable | not_found


@dataclass
class _Latest:
    step: int
    run_id: int
    x: tuple
    vg: float
    stamp_s: float


@dataclass
class _Schedule:
    """Setpoints handed to the controller: [(start_step, (p, q), cert_id)], sorted."""

    entries: list = field(default_factory=list)


class Admission:
    """Decide setpoint requests from the latest measurement.

    Parameters
    ----------
    cfg : AdmissionConfig
    id_prefix : str
        Prefix of the certificate ids (unique per node instance).
    """

    def __init__(self, cfg: AdmissionConfig, id_prefix: str = 'cert') -> None:
        errs = validate_config(cfg)
        if errs:
            raise ValueError('inv_admission: invalid configuration: ' + '; '.join(errs))
        self.cfg = cfg
        self.gain = as_gain(cfg.gain)
        self.m = closed_loop_matrix(cfg.params, self.gain, cfg.ts)
        self.latest: _Latest | None = None
        self.schedule = _Schedule()
        self.id_prefix = id_prefix
        self.seq = 0
        self.plans: dict = {}                     # plan certificate id -> its start step
        self.gain_pending: tuple | None = None    # controller gain requested, not yet acked
        self.gain_from_step = 0                   # the gain in force applies from this step
        self.noise = SensorNoise(*tuple(cfg.noise))
        self.monitor = GridMonitor(cfg.params, cfg.ts, cfg.grid_rate,
                                   cfg.grid_measurement_error + self.noise.vg,
                                   cfg.grid_recovery_s)
        self.suggestions = SuggestionCache()      # the searches' memo (inv_admission.suggestions)
        self.model_kw = {}                        # the robust model (certify's keywords)
        if cfg.uncertainty is not None:
            self.model_kw['uncertainty'] = PlantUncertainty(*tuple(cfg.uncertainty))
        if cfg.delay:
            self.model_kw['delay'] = int(cfg.delay)
        self.device_window: DeviceWindow | None = None
        # wall time (s) of one plan under the model: where a plan request's first start is
        self.model_plan_s = planning.MODEL_PLAN_PRIOR_S if 'uncertainty' in self.model_kw \
            else 0.0

    def on_write_window(self, run_id: int, steps: int, reference, quantisation,
                        command=None, step=None) -> str | None:
        """The driver's measured write window (:class:`DeviceWindow`; under a delay the
        command in force of session step ``step``); None if taken, else why it is ignored
        (never raises)."""
        try:
            self.device_window = DeviceWindow.of(run_id, steps, reference, quantisation,
                                                 command, step)
        except ValueError as exc:
            return f'write window ignored: {exc}'
        return None

    def set_gain(self, gain, from_step: int = 0) -> None:
        """Use ``gain`` for the commands from step ``from_step`` on. Requests are refused
        until a measurement of ``from_step`` or later came (the prediction would cross the
        switch).

        Raises
        ------
        ValueError
            If ``gain`` is not a finite real 2x2 (or 4 numbers) or does not stabilise the
            loop, or ``from_step`` is not an integer ``>= 0`` (:mod:`inv_core.checks`);
            never any other exception. Nothing changes then.
        """
        reason = check_gain(self.cfg.params, gain, self.cfg.ts)
        if reason:
            raise ValueError(reason)
        from_step = checks.integer('from_step', from_step, lo=0, hi=1 << 62)
        self.gain = as_gain(gain)
        self.cfg = type(self.cfg)(**{**self.cfg.__dict__,
                                     'gain': tuple(float(v) for v in self.gain.ravel())})
        self.m = closed_loop_matrix(self.cfg.params, self.gain, self.cfg.ts)
        self.gain_from_step = int(from_step)

    def on_gain_requested(self, gain) -> None:
        """The controller's gain parameter changed to ``gain``: a change is pending
        until its acknowledgement (:meth:`on_gain_ack`); requests are refused meanwhile
        (docs/nodes.md, gain changes). Back to the gain in force: nothing pending."""
        g = tuple(float(v) for v in gain)
        if len(g) == 4 and np.allclose(np.reshape(g, (2, 2)), self.gain, rtol=0, atol=0):
            self.gain_pending = None
        else:
            self.gain_pending = g

    def on_gain_ack(self, accepted: bool, step: int, gain) -> str | None:
        """The controller's final word on a gain change: in force from ``step``, or refused.

        Never raises: an accepted gain that :meth:`set_gain` refuses (not finite, not
        stabilising, a bad step) is not followed; the reason is returned (None: taken).
        """
        self.gain_pending = None
        if accepted:
            try:
                self.set_gain(gain, from_step=step)
            except ValueError as exc:
                return f'the acknowledged gain is not followed: {exc}'
        return None

    # -- inputs ---------------------------------------------------------------
    def on_measurement(self, step: int, run_id: int, p: float, q: float, vg: float,
                       now_s: float) -> bool:
        """Take a measurement; False (ignored) if it is not one of the running loop.

        Ignored: a step or run id that is not an integer, values that are not finite
        real numbers (:mod:`inv_core.checks`); a new run first seen at a step of
        ``NEW_RUN_STEPS`` or more (a restart starts at step 0; the node keeps only the
        newest measurements, so a loaded node may see a new run a few steps in); a step
        before the latest one or more than ``MAX_STEP_GAP`` after it.
        """
        if not all(checks.is_finite_real(v) for v in (p, q, vg, now_s)):
            return False
        try:
            step = checks.integer('step', step, lo=0, hi=1 << 62)
            run_id = checks.integer('run_id', run_id, lo=-(1 << 63), hi=(1 << 64) - 1)
        except ValueError:
            return False
        now_s = float(now_s)
        lt = self.latest
        if lt is not None:
            if run_id != lt.run_id and not 0 <= step < NEW_RUN_STEPS:
                return False
            if run_id == lt.run_id and not (lt.step <= step <= lt.step + MAX_STEP_GAP):
                return False
        if self.latest is not None and run_id != self.latest.run_id:
            self.schedule.entries.clear()           # new run: the plant restarted
            self.plans.clear()
            self.monitor.reset()
        if self.latest is None or step > self.latest.step or run_id != self.latest.run_id:
            self.monitor.observe(int(step), float(vg))
        self.latest = _Latest(int(step), int(run_id), (float(p), float(q)), float(vg), now_s)
        # Forget entries superseded before the latest step (keep the one in force).
        e = self.schedule.entries
        while len(e) > 1 and e[1][0] <= step:
            e.pop(0)
        return True

    def on_refused(self, certificate_id: str, step: int | None = None) -> None:
        """The controller refused this setpoint: it is not in force (a plan: its
        segments from ``step`` on, where the controller stopped it, are not)."""
        if step is None or certificate_id not in self.plans:
            self.schedule.entries = [e for e in self.schedule.entries if e[2] != certificate_id]
        else:
            self.schedule.entries = [e for e in self.schedule.entries
                                     if e[2] != certificate_id or e[0] < step]

    def next_start(self) -> int:
        """Start step of a new request: the lead after the latest measurement, after any
        pending single setpoint or pending plan start (a plan's later switches do not
        delay it: a new request cancels them, see :mod:`inv_admission.planning`)."""
        start = self.latest.step + self.cfg.lead_steps
        firsts = [s for s, _, cid in self.schedule.entries
                  if cid not in self.plans or s == self.plans[cid]]
        last = max(firsts) if firsts else -1
        return max(start, last + 1)

    def cancel_plans_from(self, step: int) -> None:
        """Drop the switches of plans in progress at ``step`` or later (a new setpoint
        starts there; the plan's reference in force until then is held)."""
        self.schedule.entries = [e for e in self.schedule.entries
                                 if e[2] not in self.plans or e[0] < step]
        live = {e[2] for e in self.schedule.entries}
        self.plans = {cid: s for cid, s in self.plans.items() if cid in live}

    # -- prediction -------------------------------------------------------------
    def ref_at(self, step: int) -> tuple:
        """Setpoint in force at ``step`` according to the schedule."""
        ref = tuple(self.cfg.hold_ref)
        for s, r, _ in self.schedule.entries:
            if s <= step:
                ref = r
        return ref

    def predict(self, target_step: int) -> np.ndarray:
        """State at ``target_step`` from the latest measurement (exact, V_G-independent)."""
        lt = self.latest
        x = np.array(lt.x, dtype=float)
        k = lt.step
        bounds = [s for s, _, _ in self.schedule.entries if k < s < target_step] + [target_step]
        for nxt in bounds:
            r = np.array(self.ref_at(k), dtype=float)
            x = r + np.linalg.matrix_power(self.m, nxt - k) @ (x - r)
            k = nxt
        return x

    def start_state(self, start: int) -> tuple:
        """``(x0, x0_box)`` a certificate switching at ``start`` starts from: the nominal
        prediction (:meth:`predict`) and None; under a plant box (without a delay or noise)
        the box of the states every plant of it can be in at ``start`` from the latest
        measurement under the schedule (:func:`inv_certificate.robust_plan.state_set`: its
        centre and half widths), so the admission's proof holds for the true state too.
        Raises CertificateError when the set cannot be built (a lead beyond the robust
        walk's cap, a box whose contraction is not proved)."""
        x = self.predict(start)
        unc = self.model_kw.get('uncertainty')
        if unc is None or self.model_kw.get('delay') or not self.noise.is_zero:
            return x, None
        lt = self.latest
        k = lt.step
        # by start only, stable: of two entries at one step the later one is in force
        segs = sorted([(0, self.ref_at(k))] + [(s - k, r) for s, r, _ in self.schedule.entries
                                               if k < s < start], key=lambda e: e[0])
        try:
            centre, half = state_set(self.cfg.params, self.gain, self.cfg.ts, unc, lt.x, segs,
                                     int(start - k))
        except ValueError as exc:
            raise CertificateError(f'the states at the switch under the plant box: {exc}') \
                from None
        return centre, (float(half[0]), float(half[1]))

    # -- requests -----------------------------------------------------------------
    def _refuse(self, why: str) -> Outcome:
        return Outcome(refused=True, error=why)

    def check_request(self, p_ref, q_ref, mode: str, now_s: float) -> str | None:
        """None if the request can be certified now, else why not (never raises)."""
        for name, v in (('P_ref', p_ref), ('Q_ref', q_ref), ('now_s', now_s)):
            if not checks.is_finite_real(v):
                return f'{name} must be a finite number, got {checks.show(v)}'
        for name, v in (('P_ref', p_ref), ('Q_ref', q_ref)):
            v = float(v)
            if abs(v) > self.cfg.max_abs_power:
                return (f'{name}={v:g} is outside the range this node certifies '
                        f'(|value| <= {self.cfg.max_abs_power:g})')
        if not isinstance(mode, str) or mode not in MODES:
            return f'mode {checks.show(mode)} is unknown (one of: {", ".join(MODES)})'
        lt = self.latest
        if lt is None:
            return 'no measurement received yet: is the simulator running?'
        if self.gain_pending is not None:
            return (f'a controller gain change to K={list(self.gain_pending)} is pending: the '
                    'gain at the switch is not known yet; retry after its setpoint_ack')
        if lt.step < self.gain_from_step:
            return (f'the controller gain changed at step {self.gain_from_step}; waiting for '
                    f'its measurement (latest is step {lt.step}); retry')
        age = now_s - lt.stamp_s
        if age > self.cfg.max_age_s:
            return (f'the latest measurement (step {lt.step}) is {age:.3f} s old, more than '
                    f'max_measurement_age={self.cfg.max_age_s:g} s: the simulator seems stalled')
        pr = self.cfg.params
        if not (pr.vg_min <= lt.vg <= pr.vg_max):
            return (f'measured V_G={lt.vg:.3f} V is outside the certified bounds '
                    f'[{pr.vg_min:g}, {pr.vg_max:g}] V: no certificate can hold')
        blocked = self.monitor.blocked()
        if blocked:
            return 'refused: ' + blocked
        return None

    def model_at(self, start: int) -> tuple:
        """``(x0, keywords)`` of a sound certificate switching at ``start``: the state (the
        centre of the set under a plant box, :meth:`start_state`) and ``envelope``, ``noise``,
        ``x0_box``, ``uncertainty``, ``delay`` (:meth:`assumptions`, the set's box); what a
        single setpoint is certified with, and a plan under the model searched and proved
        with (:func:`inv_admission.planning.plan_in_time`)."""
        x0, box = self.start_state(start)
        grid = self.assumptions(start)
        if box is not None:
            grid['x0_box'] = box
        return x0, grid

    def assumptions(self, start: int) -> dict:
        """``envelope``, ``noise`` and ``x0_box`` for a certificate switching at ``start``,
        built from the latest measurement (the one the prediction starts from).

        Envelope: centred on the measured V_G, ``steps_since_measurement = start - step``,
        error ``grid_measurement_error + noise.vg`` (the measurement is itself noisy).
        With noise, the predicted state at the switch is a set: a box around the
        prediction bounding the measurement error propagated by the loop and every noisy
        command in between (interval arithmetic, :meth:`prediction_box`). Under a plant box
        or a delay, ``uncertainty``/``delay`` too (:attr:`model_kw`): every sound
        certificate of this node proves the model declared.
        """
        lt = self.latest
        out = {}
        if not math.isinf(self.cfg.grid_rate):
            out['envelope'] = GridEnvelope(lt.vg, self.cfg.grid_rate, int(start - lt.step),
                                           self.cfg.grid_measurement_error + self.noise.vg)
        if not self.noise.is_zero:
            out['noise'] = self.noise
            out['x0_box'] = self.prediction_box(int(start - lt.step))
        out.update(self.model_kw)
        return out

    def window_assumptions(self) -> dict:
        """:meth:`assumptions` of a write window: the envelope from the latest measurement and
        the model; no per-step noise (the quantisation is the window box's)."""
        out = {k: v for k, v in self.assumptions(self.latest.step).items()
               if k not in ('noise', 'x0_box')}
        return out

    def prediction_box(self, j: int) -> tuple:
        """Half widths (W, var) of the true state at ``j`` steps after a noisy measurement
        around the noise-free prediction: ``|M^j| [p, q] + sum_{i<j} |M^(j-1-i) Gamma B| b_z``
        with ``b_z = |K| [p, q] + [2 vg_max n_vg + n_vg^2, 0]`` (elementwise absolute values:
        a sound box; ``e_{i+1} = M e_i + Gamma B z_i``, see inv_certificate.envelope)."""
        return state_box(self.cfg.params, self.cfg.ts, self.gain, self.noise, j)

    def request(self, p_ref, q_ref, mode: str = '', dry_run: bool = False,
                now_s: float = 0.0, plan: bool = False) -> Outcome:
        """Certify ``[p_ref, q_ref]`` from the state at the planned switch; never raises.

        ``plan``: when the one step is not admitted, answer with a certified
        transition plan (:mod:`inv_admission.planning`, docs/nodes.md "Plans").
        A bad argument (a ``p_ref``/``q_ref``/``now_s`` that is not a finite real
        number, e.g. ``10**400``, complex, ``'nan'``, None, Decimal; a ``mode`` not in
        MODES; ``dry_run``/``plan`` not bool) is a refusal (``Outcome.refused``) naming it.
        """
        if mode is None or (isinstance(mode, str) and mode == ''):
            mode = self.cfg.default_mode
        for name, v in (('dry_run', dry_run), ('plan', plan)):
            if not isinstance(v, (bool, np.bool_)):
                return self._refuse(f'{name} must be True or False, got {checks.show(v, 40)}')
        why = self.check_request(p_ref, q_ref, mode, now_s)
        if why:
            return self._refuse(why)
        p_ref, q_ref, now_s = float(p_ref), float(q_ref), float(now_s)
        if plan:
            try:
                return self._request_plan(p_ref, q_ref, mode, bool(dry_run), now_s)
            except CertificateError as exc:
                return self._refuse(f'cannot plan: {exc}')
        lt = self.latest
        start = self.next_start()
        windowed = self.cfg.write_window and mode in SOUND_MODES
        if windowed:
            dw = self.device_window
            if dw is None or dw.run_id != lt.run_id:
                return self._refuse('no write window of the device\'s driver for this session '
                                    'yet (topic write_window): retry')
            if dw.command is not None and dw.step != lt.step:
                return self._refuse('the write window\'s command in force is of another poll '
                                    'than the latest measurement: retry')
            x0 = np.array(lt.x, dtype=float)
            grid = self.window_assumptions()
        else:
            x0 = self.predict(start)
            grid = self.assumptions(start) if mode in SOUND_MODES else {}
        try:
            if not windowed and mode in SOUND_MODES:
                x0, box = self.start_state(start)
                if box is not None:
                    grid = {**grid, 'x0_box': box}
            if windowed:
                ref = dw.reference if dw.reference is not None else \
                    (None if dw.command is not None else lt.x)
                cert = certify_window(self.cfg.params, (p_ref, q_ref), x0, ref, self.gain,
                                      ts=self.cfg.ts, steps=dw.steps,
                                      quantisation=dw.quantisation, mode=mode,
                                      command=dw.command, **grid)
                # suggestions from the same box of states (certify's x0 +- x0_box)
                x0 = np.array(cert.x0, dtype=float)
                grid = {**grid, 'x0_box': cert.x0_box} if cert.x0_box else grid
            else:
                cert = certify(self.cfg.params, (p_ref, q_ref), x0, self.gain, ts=self.cfg.ts,
                               mode=mode, **grid)
        except CertificateError as exc:
            return self._refuse(f'cannot certify: {exc}')
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001  a solver failure (a Rust panic is a
            # BaseException) is no certificate: refuse, with what failed
            return self._refuse(f'cannot certify: mode {mode!r} failed '
                                f'({type(exc).__name__}: {exc})')
        self.seq += 1
        cid = f'{self.id_prefix}-{self.seq:06d}'
        sound = mode in SOUND_MODES
        scheduled = bool(cert.admitted and sound and not dry_run)
        if scheduled:
            self.cancel_plans_from(start)
            self.schedule.entries.append((start, (float(p_ref), float(q_ref)), cid))
            if 'envelope' in grid:
                # the envelope as proved: over a write window it is measured at the latest
                # poll (steps_since_measurement from there), not at the start step
                self.monitor.track(cid, grid['envelope'], lt.step if windowed else start)
        suggestion = None
        note = '' if sound or not cert.admitted else \
            (f'mode {mode!r} is not a proof for the loop that runs (the sampled '
             f'loop): certified only, not scheduled (use {" or ".join(SOUND_MODES)})')
        pr = self.cfg.params
        if not cert.admitted and sound:
            if cert.steady_u_min < pr.u_min or cert.steady_u_max > pr.u_max:
                suggestion = self.nearest_steady((p_ref, q_ref), start)
                note = (f'the steady state of [{p_ref:g}, {q_ref:g}] itself is inadmissible '
                        f'(steady U over V_G in [{cert.steady_u_min:.3f}, '
                        f'{cert.steady_u_max:.3f}] V, limits [{pr.u_min:g}, {pr.u_max:g}] V): '
                        'no plan reaches it; '
                        + ('the suggestion is the nearest steady-admissible point'
                           if suggestion is not None else 'no steady-admissible point found'))
            else:
                suggestion = self.suggest(x0, (p_ref, q_ref), start, mode, grid)
        return Outcome(refused=False, admitted=bool(cert.admitted), scheduled=scheduled,
                       certificate=cert, certificate_id=cid, start_step=start,
                       run_id=lt.run_id, suggestion=suggestion, error=note)

    def _request_plan(self, p_ref: float, q_ref: float, mode: str, dry_run: bool,
                      now_s: float) -> Outcome:
        """The answer to a plan request (``check_request`` passed): the ordinary one-step
        setpoint when one step is admitted, else the plan found in time and its decision
        (:func:`inv_admission.planning.plan_in_time`, :func:`~inv_admission.planning.decide`),
        applied here: the certificate id, the schedule, the plan's start."""
        if mode not in SOUND_MODES:
            return self._refuse(f'plans are proved for the loop that runs (mode '
                                f'{" or ".join(SOUND_MODES)}), not in mode {mode!r}')
        cfg, lt = self.cfg, self.latest
        target = (float(p_ref), float(q_ref))
        start = self.next_start()
        if cfg.write_window:               # a device: a write lands within a window
            out = self.request(p_ref, q_ref, mode, dry_run, now_s, plan=False)
            if out.admitted or out.refused:
                return dataclasses.replace(out, plan_status='direct' if out.admitted else '')
            return dataclasses.replace(out, plan_status='not_found', error=(
                'no plan: a plan needs exact switch steps, a device applies a write within a '
                f'window (the one step is not admitted: {out.certificate.reason})'))
        # under a plant box or a delay: the one step and the plan from the set the state at
        # the start can be in, under the model (self.model_at), as a single setpoint's
        # under sensor noise too: a plan is proved under every assumption a setpoint is
        modelled = bool(self.model_kw) or not self.noise.is_zero
        x_one, one_kw = self.model_at(start) if modelled else (self.predict(start), {})
        try:
            one = certify(cfg.params, target, x_one, self.gain, ts=cfg.ts, mode=mode, **one_kw)
        except CertificateError as exc:
            return self._refuse(f'cannot certify: {exc}')
        if one.admitted:                   # one step: the ordinary setpoint
            out = self.request(p_ref, q_ref, mode, dry_run, now_s, plan=False)
            return dataclasses.replace(out, plan_status='direct' if out.admitted else '')
        t0 = time.perf_counter()
        found = planning.plan_in_time(cfg.params, self.gain, cfg.ts, target, start,
                                      latest_step=lt.step, lead_steps=cfg.lead_steps,
                                      predict=self.predict, ref_at=self.ref_at,
                                      model_at=self.model_at if modelled else None,
                                      expected_s=self.model_plan_s if self.model_kw else 0.0)
        if self.model_kw and not isinstance(found, str):   # one attempt's time, measured
            self.model_plan_s = (time.perf_counter() - t0) / max(1, found.attempts)
        if isinstance(found, str):
            return self._refuse(found)
        self.seq += 1
        cid = f'{self.id_prefix}-{self.seq:06d}'
        d = planning.decide(found, one, cfg.params, self.gain, cfg.ts, target, mode)
        if d.refusal:
            return self._refuse(d.refusal)
        scheduled = d.admitted and not dry_run
        if scheduled:
            self.cancel_plans_from(found.start)
            self.schedule.entries.extend((found.start + s, v, cid) for s, v in d.segments)
            if d.is_plan:
                self.plans[cid] = found.start
            if 'envelope' in found.model:
                self.monitor.track(cid, found.model['envelope'], found.start)
        return Outcome(refused=False, admitted=d.admitted, scheduled=scheduled,
                       certificate=d.certificate, certificate_id=cid, start_step=found.start,
                       run_id=lt.run_id, suggestion=d.suggestion, plan=found.plan,
                       plan_status=found.plan.status, error=d.error)

    # -- suggestions (inv_admission.suggestions) ----------------------------------
    @property
    def search(self) -> SuggestionSearch:
        """The suggestion searches for the plant, gain, period and margin in force now
        (remembered in :attr:`suggestions`)."""
        cfg = self.cfg
        return SuggestionSearch(cfg.params, self.gain, cfg.ts, cfg.suggestion_margin,
                                cfg.suggestion_points, self.suggestions)

    def nearest_steady(self, target, start_step: int, *, spacing: float = 10.0,
                       iterations: int = 40):
        """The nearest steady-admissible point to ``target`` (W, var), or None
        (:meth:`~inv_admission.suggestions.SuggestionSearch.nearest_steady`)."""
        return self.search.nearest_steady(target, self.ref_at(start_step), spacing=spacing,
                                          iterations=iterations)

    def suggest(self, x0, target, start_step: int, mode: str, grid=None):
        """Furthest admitted point on the segment from the setpoint in force at
        ``start_step`` toward ``target``, or None
        (:meth:`~inv_admission.suggestions.SuggestionSearch.suggest`)."""
        return self.search.suggest(x0, target, self.ref_at(start_step), mode, grid)
