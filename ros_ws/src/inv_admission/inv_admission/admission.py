"""Admission core (ROS-free): answer setpoint requests with certificates.

When does a new setpoint take effect? The admission node plans it for
``start_step = k + lead_steps``, where k is the step of the latest
measurement, and the controller applies it to the measurement of that step
(see :mod:`inv_controller.controller`). The certificate starts from the state
at ``start_step``, predicted exactly: with the measured d cancelled by the
law, the error to the setpoint in force obeys ``e_{j+1} = (phi - gamma B K) e_j``
whatever V_G does, so x at ``start_step`` follows from x_k and the setpoints
scheduled in between, with no uncertainty. The controller re-verifies from
its measured state at the switch, so a late delivery is caught, not trusted.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from inv_core import PlantParams, as_gain, check_gain, checks, closed_loop_matrix

from inv_certificate.certificate import (EPS, LOOP_MODES, MODES, Certificate, CertificateError,
                                        achievable_mask, certify, steady_state_voltage)
from inv_certificate.envelope import GridEnvelope, SensorNoise

from inv_admission.grid_monitor import GridMonitor, validate_monitor

#: A measurement more than this many steps after the latest one is not of the running loop.
MAX_STEP_GAP = 100_000
#: A new run (a simulator restart) is taken when first seen below this step: the node's
#: measurement reader keeps only the newest ``MEASUREMENT_DEPTH`` samples (admission_node).
NEW_RUN_STEPS = 1000

#: Suggestions remembered per node (:class:`_SuggestionCache`): the result of the
#: deterministic search for one exact key (every input of the search, floats by value).
SUGGESTION_CACHE_SIZE = 256

__all__ = ['SOUND_MODES', 'MAX_STEP_GAP', 'AdmissionConfig', 'validate_config', 'Outcome', 'Admission']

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


class _SuggestionCache:
    """Least-recently-used memo of suggestion searches (bounded, ``SUGGESTION_CACHE_SIZE``).

    The searches (:meth:`Admission.nearest_steady`, :meth:`Admission.suggest`) are pure
    functions of their inputs: the plant parameters, the margin, the gain and period, the
    target, the setpoint in force and (``suggest``) the predicted state, mode and grid
    assumptions. The key is every one of them by exact float value (``float.hex``), so a hit
    returns bit for bit what the search would compute again; anything else is a miss. At
    240 requests/s most rejected requests repeat a target from the same state.
    """

    def __init__(self, size: int = SUGGESTION_CACHE_SIZE) -> None:
        self.size = int(size)
        self._d: OrderedDict = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key, compute):
        """The value for ``key``, computed by ``compute()`` on a miss (then remembered)."""
        if key in self._d:
            self._d.move_to_end(key)
            self.hits += 1
            return self._d[key]
        self.misses += 1
        value = compute()
        self._d[key] = value
        if len(self._d) > self.size:
            self._d.popitem(last=False)
        return value


def _fkey(values) -> tuple:
    """Exact key of a sequence of numbers (``float.hex``: -0.0 and 0.0 differ, NaN is one)."""
    return tuple(float(v).hex() for v in np.ravel(np.asarray(values, dtype=float)))


def _params_key(p) -> tuple:
    return tuple((f.name, float(getattr(p, f.name)).hex()) for f in dataclasses.fields(p))


#: Rays of the polar map of the steady-admissible set (:func:`steady_polar`): the fast
#: nearest search costs O(rays) per request (~0.5 ms); the map ~0.1 s once per key.
STEADY_RAYS = 16384
_STEADY_ITERATIONS = 48
_steady_maps: OrderedDict = OrderedDict()      # (params, margin) key -> _SteadyPolar | None
_steady_lock = threading.Lock()


@dataclass(frozen=True)
class _SteadyPolar:
    """The steady-admissible set in polar form around ``centre`` (W, var): on the ray of
    unit direction ``u[i]`` it is the radii ``[r_in[i], r_out[i]]`` (empty where
    ``r_in > r_out``); both ends lie on the admissible side of their boundary."""

    centre: np.ndarray
    u: np.ndarray
    r_in: np.ndarray
    r_out: np.ndarray


def steady_polar(params: PlantParams, margin: float):
    """Polar map of the points whose steady state is admissible with ``margin`` (V) to both
    limits (:class:`_SteadyPolar`), or None where its structure does not hold.

    Why it is polar: the steady offset is ``w = -B^-1 A x_ref``, a rotation and scaling, and
    (inv_certificate._voltage) ``U(w, d) = ||w + [d, 0]|| / sqrt(d)``, so the upper limit
    holds inside two discs (centres ``(-d, 0)``, ``d`` = the ends of the V_G^2 box) and the
    lower one outside the union of the discs ``||w + [d, 0]|| < c_lo sqrt(d)`` over the box.
    When every one of these discs contains ``c = (-d_mid, 0)`` (checked here:
    ``c_lo sqrt(d_lo) > (d_hi - d_lo) / 2``), the intersection and the union are both
    star-shaped around it, so along every ray from it the admissible radii are one
    interval: its two ends are found by bisection for all rays at once with the steady
    rule of :func:`inv_certificate.certificate.certify` (``steady_state_voltage``, ``EPS``).
    Memoised per exact (params, margin).
    """
    key = (_params_key(params), float(margin).hex())
    with _steady_lock:
        if key in _steady_maps:
            return _steady_maps[key]
    out = _build_steady_polar(params, float(margin))   # outside the lock: ~0.1 s
    with _steady_lock:                                  # (the node's warm-up thread too)
        _steady_maps[key] = out
        while len(_steady_maps) > 16:
            _steady_maps.popitem(last=False)
    return out


def _build_steady_polar(p: PlantParams, margin: float):
    from inv_core.control import feedforward_offset
    lo_lim, hi_lim = p.u_min + margin, p.u_max - margin
    d_lo, d_hi = p.vg_min ** 2, p.vg_max ** 2
    if not (lo_lim > 0 and hi_lim > lo_lim and lo_lim * p.vg_min > 0.5 * (d_hi - d_lo)):
        return None
    f = feedforward_offset(p, np.eye(2))              # w = x @ f
    try:
        finv = np.linalg.inv(f)
    except np.linalg.LinAlgError:
        return None
    centre = np.array([-0.5 * (d_lo + d_hi), 0.0]) @ finv
    th = np.linspace(0.0, 2 * np.pi, STEADY_RAYS, endpoint=False)
    u = np.column_stack([np.cos(th), np.sin(th)])
    big = 4.0 * p.vg_max * hi_lim * float(np.linalg.norm(finv, 2)) + 1.0   # beyond the discs

    def ok(r):
        s_lo, s_hi = steady_state_voltage(p, centre + r[:, None] * u)
        return hi_lim - s_hi >= EPS, s_lo - lo_lim >= EPS
    z, far = np.zeros(STEADY_RAYS), np.full(STEADY_RAYS, big)
    up0, low0 = ok(z)
    up1, low1 = ok(far)
    if not (up0.all() and not low0.any() and not up1.any() and low1.all()):
        return None
    a_up, b_up = z.copy(), far.copy()        # upper limit holds at a_up, not at b_up
    a_lo, b_lo = z.copy(), far.copy()        # lower limit fails at a_lo, holds at b_lo
    for _ in range(_STEADY_ITERATIONS):
        m_up, m_lo = 0.5 * (a_up + b_up), 0.5 * (a_lo + b_lo)
        up, _ = ok(m_up)
        _, low = ok(m_lo)
        a_up, b_up = np.where(up, m_up, a_up), np.where(up, b_up, m_up)
        a_lo, b_lo = np.where(low, a_lo, m_lo), np.where(low, m_lo, b_lo)
    return _SteadyPolar(centre, u, b_lo, a_up)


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
        self.suggestions = _SuggestionCache()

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

    def assumptions(self, start: int) -> dict:
        """``envelope``, ``noise`` and ``x0_box`` for a certificate switching at ``start``,
        built from the latest measurement (the one the prediction starts from).

        Envelope: centred on the measured V_G, ``steps_since_measurement = start - step``,
        error ``grid_measurement_error + noise.vg`` (the measurement is itself noisy).
        With noise, the predicted state at the switch is a set: a box around the
        prediction bounding the measurement error propagated by the loop and every noisy
        command in between (interval arithmetic, :meth:`prediction_box`).
        """
        lt = self.latest
        out = {}
        if not math.isinf(self.cfg.grid_rate):
            out['envelope'] = GridEnvelope(lt.vg, self.cfg.grid_rate, int(start - lt.step),
                                           self.cfg.grid_measurement_error + self.noise.vg)
        if not self.noise.is_zero:
            out['noise'] = self.noise
            out['x0_box'] = self.prediction_box(int(start - lt.step))
        return out

    def prediction_box(self, j: int) -> tuple:
        """Half widths (W, var) of the true state at ``j`` steps after a noisy measurement
        around the noise-free prediction: ``|M^j| [p, q] + sum_{i<j} |M^(j-1-i) Gamma B| b_z``
        with ``b_z = |K| [p, q] + [2 vg_max n_vg + n_vg^2, 0]`` (elementwise absolute values:
        a sound box; ``e_{i+1} = M e_i + Gamma B z_i``, see inv_certificate.envelope)."""
        from inv_certificate.envelope import state_box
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
            from inv_admission.planning import request_plan
            try:
                return request_plan(self, p_ref, q_ref, mode, bool(dry_run), now_s)
            except CertificateError as exc:
                return self._refuse(f'cannot plan: {exc}')
        lt = self.latest
        start = self.next_start()
        x0 = self.predict(start)
        grid = self.assumptions(start) if mode in SOUND_MODES else {}
        try:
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
                self.monitor.track(cid, grid['envelope'], start)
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

    def _search_key(self, kind: str, target, ref, *extra) -> tuple:
        cfg = self.cfg
        return (kind, _params_key(cfg.params), float(cfg.suggestion_margin).hex(),
                float(cfg.ts).hex(), _fkey(self.gain), _fkey(target), _fkey(ref)) + extra

    def nearest_steady(self, target, start_step: int, *, spacing: float = 10.0,
                       iterations: int = 40):
        """The nearest point to ``target`` (W, var) whose steady state is admissible with
        ``suggestion_margin`` to both limits; None if none.

        The polar map (:meth:`nearest_steady_fast`, bounded work) answers when it is
        available and its point is certified (:meth:`_steady_certified`); else the ring
        bisection (:meth:`nearest_steady_search`). Remembered per exact input
        (:class:`_SuggestionCache`).
        """
        ref = self.ref_at(start_step)
        key = self._search_key('steady', target, ref, float(spacing).hex(), int(iterations))

        def compute():
            try:
                cands = self.nearest_steady_fast(target)
            except (ValueError, ArithmeticError, CertificateError):   # the map failed
                cands = []
            for c in cands or ():
                if self._steady_certified(c):
                    return c
            return self.nearest_steady_search(target, ref, spacing=spacing,
                                              iterations=iterations)
        return self.suggestions.get(key, compute)

    def _steady_certified(self, point) -> bool:
        """The suggestion's own certificate: steady-admissible with ``suggestion_margin``
        by :func:`achievable_mask` (mode steady), the rule every decision uses."""
        m = self.cfg.suggestion_margin
        p = self.cfg.params
        tight = dataclasses.replace(p, u_min=p.u_min + m, u_max=p.u_max - m)
        try:
            return bool(achievable_mask(tight, np.asarray([point], dtype=float), (0.0, 0.0),
                                        self.gain, ts=self.cfg.ts, mode='steady')[0])
        except CertificateError:
            return False

    def nearest_steady_fast(self, target):
        """Candidates, best first, for the nearest point to ``target`` of the steady-admissible
        set, from its polar map (:func:`steady_polar`); empty when the map is not available
        (then :meth:`nearest_steady_search` answers). Bounded work, O(``STEADY_RAYS``)
        whatever the target. Not certified: :meth:`nearest_steady` takes the first
        candidate that passes :meth:`_steady_certified`.

        The target itself (when admissible); the nearest point of the boundary polyline
        between neighbouring rays, moved onto the true boundary along its own ray (a short
        bisection with the steady rule); the nearest point of the rays' admissible intervals.
        """
        m = self.cfg.suggestion_margin
        p = self.cfg.params
        if p.u_max - p.u_min <= 2 * m:
            return []
        sp = steady_polar(p, m)
        if sp is None:
            return []
        t = np.asarray(target, dtype=float)
        valid = sp.r_in <= sp.r_out
        if not valid.any():
            return []
        cands = [(float(t[0]), float(t[1]))]
        tau = np.clip(sp.u @ (t - sp.centre), sp.r_in, sp.r_out)
        pts = sp.centre + tau[:, None] * sp.u
        dist = np.where(valid, np.hypot(pts[:, 0] - t[0], pts[:, 1] - t[1]), np.inf)
        i = int(np.argmin(dist))
        best = (float(dist[i]), None, (float(pts[i, 0]), float(pts[i, 1])))
        pair = valid & np.roll(valid, -1)
        for side, r in (('in', sp.r_in), ('out', sp.r_out)):
            a = sp.centre + r[:, None] * sp.u
            seg = np.roll(a, -1, axis=0) - a
            n2 = np.einsum('ij,ij->i', seg, seg)
            lam = np.clip(np.einsum('ij,ij->i', t - a, seg) / np.where(n2 > 0, n2, 1.0), 0, 1)
            q = a + lam[:, None] * seg
            dq = np.where(pair, np.hypot(q[:, 0] - t[0], q[:, 1] - t[1]), np.inf)
            j = int(np.argmin(dq))
            if dq[j] < best[0]:
                best = (float(dq[j]), side, (q[j], float(np.sqrt(n2[j]))))
        if best[1] is not None:
            snapped = self._snap(sp, best[1], *best[2])
            if snapped is not None:
                cands.append(snapped)
        cands.append((float(pts[i, 0]), float(pts[i, 1])))
        return cands

    def _snap(self, sp: _SteadyPolar, side: str, q, h: float):
        """Point ``q`` of a boundary chord (length ``h``) moved along its ray from the
        centre onto the admissible side of the ``side`` ('in': lower, 'out': upper limit)
        boundary: bisection in ``[|q - c| - h, |q - c| + h]``; None if not bracketed."""
        p, m = self.cfg.params, self.cfg.suggestion_margin
        lo_lim, hi_lim = p.u_min + m, p.u_max - m
        v = np.asarray(q, dtype=float) - sp.centre
        rho = float(np.hypot(*v))
        if not rho > 0:
            return None
        u = v / rho

        def ok(r):
            s_lo, s_hi = steady_state_voltage(p, sp.centre + r * u)
            return bool(hi_lim - s_hi >= EPS) if side == 'out' else bool(s_lo - lo_lim >= EPS)
        a, b = max(rho - 2 * h, 0.0), rho + 2 * h
        if side == 'out':                         # holds at a, fails at b
            if not ok(a) or ok(b):
                return None
            for _ in range(40):
                mid = 0.5 * (a + b)
                a, b = (mid, b) if ok(mid) else (a, mid)
            x = sp.centre + a * u
        else:                                     # fails at a, holds at b
            if ok(a) or not ok(b):
                return None
            for _ in range(40):
                mid = 0.5 * (a + b)
                a, b = (a, mid) if ok(mid) else (mid, b)
            x = sp.centre + b * u
        return (float(x[0]), float(x[1]))

    def nearest_steady_search(self, target, ref, *, spacing: float = 10.0,
                              iterations: int = 40):
        """The slow search (the reference of :meth:`nearest_steady_fast`, and its fallback).

        The nearest point to ``target`` (Euclidean in the P-Q plane, W and var) whose
        steady state is admissible with ``suggestion_margin`` to both limits; None if none.

        The set of steady-admissible points is connected here and the setpoint in force
        is in it (its certificate held), so a ring of radius r around the target meets it
        exactly for r between its nearest and furthest distance: bisection on r over
        rings of points ``spacing`` (W, var) apart (vectorised steady map).
        """
        m = self.cfg.suggestion_margin
        p = self.cfg.params
        if p.u_max - p.u_min <= 2 * m:
            return None
        tight = dataclasses.replace(p, u_min=p.u_min + m, u_max=p.u_max - m)
        t = np.asarray(target, dtype=float)
        ref = np.asarray(ref, dtype=float)

        def ring(r, n=None):
            n = n or int(np.clip(2 * np.pi * r / spacing, 90, 200000))
            a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
            pts = t + r * np.column_stack([np.cos(a), np.sin(a)])
            ok = achievable_mask(tight, pts, (0.0, 0.0), self.gain, ts=self.cfg.ts,
                                 mode='steady')
            return pts[ok]
        try:
            hi = float(np.hypot(*(t - ref)))
            if not achievable_mask(tight, ref[None, :], (0.0, 0.0), self.gain, ts=self.cfg.ts,
                                   mode='steady')[0]:
                hi = float(np.hypot(*t)) + 1e5
            if len(ring(hi)) == 0 and hi > 0:
                return None
            lo = 0.0
            for _ in range(iterations):
                mid = 0.5 * (lo + hi)
                if len(ring(mid)):
                    hi = mid
                else:
                    lo = mid
            pts = ring(hi)
        except CertificateError:
            return None
        best = pts[int(np.argmin(np.hypot(*(pts - t).T)))]
        return (float(best[0]), float(best[1]))

    def suggest(self, x0, target, start_step: int, mode: str, grid=None):
        """Furthest admitted point on the segment from the setpoint in force toward ``target``
        (:meth:`suggest_search`), remembered per exact input when no grid assumption is
        given (:class:`_SuggestionCache`; with an envelope or noise it is computed each time)."""
        r0 = self.ref_at(start_step)
        if grid:
            return self.suggest_search(x0, target, r0, mode, grid)
        key = self._search_key('segment', target, r0, _fkey(x0), str(mode),
                               int(self.cfg.suggestion_points))
        return self.suggestions.get(key, lambda: self.suggest_search(x0, target, r0, mode))

    def suggest_search(self, x0, target, r0, mode: str, grid=None):
        """Furthest admitted point on the segment from ``r0`` (the setpoint in force) toward
        ``target``, certified from ``x0``.

        "Admitted" with a margin: certified under limits tightened by
        ``suggestion_margin`` volts on both sides, so the suggestion is not a
        point on the boundary that the next grid-voltage bound change would break.
        """
        m = self.cfg.suggestion_margin
        p = self.cfg.params
        if p.u_max - p.u_min <= 2 * m:
            return None
        tight = dataclasses.replace(p, u_min=p.u_min + m, u_max=p.u_max - m)
        r0 = np.array(r0, dtype=float)
        r1 = np.array(target, dtype=float)
        n = self.cfg.suggestion_points
        t = np.linspace(0.0, 1.0, n)
        pts = r0 + t[:, None] * (r1 - r0)
        try:
            ok = achievable_mask(tight, pts, x0, self.gain, ts=self.cfg.ts, mode=mode,
                                 **(grid or {}))
        except CertificateError:
            return None
        if not ok.any():
            return None
        i = int(np.flatnonzero(ok)[-1])
        lo = t[i]
        if i + 1 < n:                      # refine between the last admitted and the next point
            hi = t[i + 1]
            for _ in range(10):
                mid = 0.5 * (lo + hi)
                if certify(tight, r0 + mid * (r1 - r0), x0, self.gain,
                           ts=self.cfg.ts, mode=mode, **(grid or {})).admitted:
                    lo = mid
                else:
                    hi = mid
        s = r0 + lo * (r1 - r0)
        return (float(s[0]), float(s[1]))
