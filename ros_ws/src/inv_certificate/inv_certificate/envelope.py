"""The grid the inverter really sees: a grid envelope and bounded sensor noise (ROS-free).

Grid envelope (:class:`GridEnvelope`)
-------------------------------------
If ``|V_G(t) - V_G(t')| <= rate |t - t'|`` and V_G was measured with an error
``<= e`` (V) ``j = steps_since_measurement`` steps before the first command,
then at command step ``k`` (``k = 0`` is the first command, from ``x0``) V_G
lies in the band

    ``[vg_measured - e - rate (j + k) ts, vg_measured + e + rate (j + k) ts]``

intersected with ``[vg_min, vg_max]``. V_G is sampled at the start of a step
and held over it (as the simulator does). U at step ``k`` depends on V_G at
step ``k`` only (the error dynamics do not depend on V_G: the measured d
cancels exactly), so the one closed form of
:mod:`inv_certificate._voltage` applies per step on the band instead of the
box. ``rate = inf`` (the default) is the box, exactly today's certificate.
The band is handed to the one walk (:func:`inv_certificate._walk.walk`) as
``vg_lo``/``vg_hi`` for the steps ``k < M``, ``M`` the first step at which the
band covers the whole box (capped at :data:`BAND_MAX`: using the box earlier
is conservative, hence sound).

Sensor noise (:class:`SensorNoise`)
-----------------------------------
The controller measures ``x_k + n_k`` and ``V_G,k + m_k`` with
``|n_k,P| <= p`` (W), ``|n_k,Q| <= q`` (var), ``|m_k| <= vg`` (V), any sequence
within the bounds (possibly adversarial). The plant's state is not affected
by measurement noise; the command is. With inv_core's law, reference ``v`` in
force, ``e = x - v`` (true state), ``d = V_G^2`` (true):

    ``u_k = w_inf(v) - K (e_k + n_k) + [(V_G,k + m_k)^2, 0]``
    ``    = (w_k + z_k) + [d_k, 0]``,  ``w_k = w_inf(v) - K e_k``,
    ``z_k = -K n_k + [delta_k, 0]``,  ``delta_k = (V_G,k + m_k)^2 - V_G,k^2``.

So the offset really applied is the noise-free law's offset plus ``z_k``,
and since ``B u + E d = B (u - [d, 0])`` (``B^-1 E = [-1, 0]``) the plant sees
``z_k`` too: ``e_{k+1} = M e_k + Gamma B z_k`` with ``M = phi - Gamma B K``.
Writing ``e_k = e_k^0 + sum_{j<k} M^{k-1-j} Gamma B z_j`` (``e^0`` the
noise-free error), the applied offset is

    ``w_k^0 + z_k - sum_{j<k} K M^{k-1-j} Gamma B z_j``.

Bounds used (all Euclidean balls in the offset plane, V^2; the walk's
``radius``):

* the applied offset's deviation is ``D_k = sum_{i=0..k} h_i z_{k-i}`` with
  ``h_0 = I``, ``h_i = -K M^(i-1) Gamma B``. Each term is bounded exactly in
  norm: ``||h_i z|| <= max_{corners c of [-p,p]x[-q,q]} ||h_i K c|| +
  |delta| ||h_i e1||`` (``||h_i K n||`` is convex in ``n``: its maximum over
  the box is at a corner), with ``|delta_j| <= 2 vg_hi_j vg + vg^2``
  (``V_G <= vg_hi_j``, the top of step j's band). So
  ``r_k = sum_{i<=k} (gx_i + gv_i delta_max_{k-i})``, summed exactly for the
  first :data:`NOISE_STEPS` steps; every later step uses the supremum (the
  sums to ``L = 4096`` plus a tail ``||K M^L R^-1|| ||R Gamma B y|| / (1 - gamma)``,
  ``P = R^T R`` the loop's Lyapunov matrix, ``gamma = ||R M R^-1||_2 < 1``).
  The direct V_G term moves U by about ``2 vg V_G / V_G = 2 vg``: 0.1 V of V_G
  error costs 0.2 V of margin; the loop's response to the wrong feedforward
  adds to it (0.41 V in all at the shipped gain: the ball and triangle inequality).
* optionally an initial-state box (the state the certificate starts from is
  a measurement): the true ``x_0`` lies in ``x0 +- (p0, q0)``; its effect on
  the offset at step ``k`` is ``-K M^k c``, bounded by the exact corner maximum
  for ``k < NOISE_STEPS`` and by ``||K R^-1|| max_c ||R M^k c||`` after.

How tight: the offset deviation is bounded by a ball (outer bound); the loop
term is the triangle inequality over steps (each term exact in norm; the only
slack is that the terms' worst directions need not align, and that the ball
ignores the direction of ``u``: U moves by the deviation's component along
``u``, so the ball can overstate U's change when the deviation is mostly
across ``u``, e.g. Q noise through ``K``). The upper U bound
with a ball is exact for the ball (:func:`inv_certificate._voltage.extremes`),
the lower sound. The noise terms do not feed back into the decision of the
noise-free walk: the walk follows ``e^0`` and adds the radius per step and
``r_inf / vg_min`` in its tail. Zero noise gives no radius at all: the walk
takes exactly the noise-free path (bit-identical decisions).

Where V_G noise also widens the envelope: the band is centred on one
measurement whose error is ``measurement_error``; if that measurement is
itself noisy, the caller includes the noise in ``measurement_error`` (the
admission node uses ``measurement_error + noise.vg``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


from inv_certificate._walk import EPS, block_end
from inv_certificate.errors import CertificateError
from inv_core import checks, closed_loop_matrix, discretise

__all__ = ['GridEnvelope', 'SensorNoise', 'BAND_MAX', 'NOISE_STEPS', 'band_arrays',
           'noise_radius', 'check_envelope', 'check_noise', 'assumptions_of', 'state_box',
           'shifted', 'Prepared', 'prepared']

#: Longest band handed to the walk (steps); later steps use the box (sound).
BAND_MAX = 1 << 16
#: Steps of the noise radius summed exactly; every later step uses the supremum.
NOISE_STEPS = 1024
#: Largest vg_measured and measurement_error accepted (V).
ENVELOPE_MAX = 1e6
#: Relative inflation of computed matrix norms (rounding of the SVD), sound side.
_NORM_SLACK = 1e-12


@dataclass(frozen=True)
class GridEnvelope:
    """What V_G can do during a certificate's trajectory (see the module docstring).

    Parameters
    ----------
    vg_measured : float
        The V_G measurement the band is centred on (V), finite, > 0.
    rate : float
        Bound on ``|dV_G/dt|`` (V/s), ``>= 0``; ``inf`` (default) is the box.
    steps_since_measurement : int
        The switch step (the first command) minus the measurement's step,
        ``>= 0``.
    measurement_error : float
        Bound on the error of that one measurement (V), finite, ``>= 0``.

    Raises
    ------
    CertificateError
        On a bad value, with the reason (:mod:`inv_core.checks`: ``10**400``, complex,
        ``'nan'``, None, Decimal, bool refused; ``steps_since_measurement`` an integer,
        integral floats accepted); never any other exception. A subnormal ``rate``
        (``5e-324``) is a tiny rate: the band covers the box only after
        :data:`BAND_MAX` steps, as for ``rate = 0``.
    """

    vg_measured: float
    rate: float = math.inf
    steps_since_measurement: int = 0
    measurement_error: float = 0.0

    def __post_init__(self):
        err = CertificateError
        v = checks.real('envelope: vg_measured', self.vg_measured, error=err, unit='V',
                        lo=0.0, lo_open=True, hi=ENVELOPE_MAX)
        r = checks.real('envelope: rate', self.rate, error=err, unit='V/s; inf: the box',
                        allow_inf=True, lo=0.0)
        j = checks.integer('envelope: steps_since_measurement', self.steps_since_measurement,
                           error=err, lo=0, hi=1 << 40)
        e = checks.real('envelope: measurement_error', self.measurement_error, error=err,
                        unit='V', lo=0.0, hi=ENVELOPE_MAX)
        object.__setattr__(self, 'vg_measured', float(v))
        object.__setattr__(self, 'rate', float(r))
        object.__setattr__(self, 'steps_since_measurement', int(j))
        object.__setattr__(self, 'measurement_error', float(e))

    @property
    def is_box(self) -> bool:
        """True iff the envelope is the whole box at every step (``rate = inf``)."""
        return math.isinf(self.rate)

    def half_width(self, k, ts: float):
        """Half width ``e + rate (j + k) ts`` (V) of the band at command step(s) ``k``."""
        k = np.asarray(k, dtype=float)
        return self.measurement_error + self.rate * ((self.steps_since_measurement + k) * ts)

    def band(self, params, ts: float, steps: int):
        """``(vg_lo, vg_hi)`` (V) at command steps ``0..steps-1``, intersected with the bounds."""
        hw = self.half_width(np.arange(int(steps)), ts)
        lo = np.maximum(self.vg_measured - hw, params.vg_min)
        hi = np.minimum(self.vg_measured + hw, params.vg_max)
        return lo, hi

    def box_step(self, params, ts: float) -> int:
        """First command step at which the band covers the whole box (capped at BAND_MAX)."""
        if self.is_box:
            return 0
        need = max(self.vg_measured - params.vg_min, params.vg_max - self.vg_measured)
        per_step = self.rate * ts           # V per step; 0.0 when a subnormal rate underflows
        gap = need - self.measurement_error
        if gap <= 0.0:
            k = 0
        elif per_step == 0.0 or gap / per_step - self.steps_since_measurement >= BAND_MAX:
            k = BAND_MAX                    # (gap / per_step may be inf: no ceil of it)
        else:
            kf = gap / per_step - self.steps_since_measurement
            k = 0 if kf <= 0 else int(min(math.ceil(kf), BAND_MAX))
        # the same formula as band(): move k to the exact first covering step
        while k > 0 and self._covers(params, ts, k - 1):
            k -= 1
        while k < BAND_MAX and not self._covers(params, ts, k):
            k += 1
        return k

    def _covers(self, params, ts, k):
        lo, hi = self.band(params, ts, k + 1)
        return lo[k] <= params.vg_min and hi[k] >= params.vg_max

    def describe(self, params=None, ts: float | None = None) -> str:
        """One phrase for reasons: what the certificate assumed about V_G."""
        if self.is_box:
            return 'V_G anywhere in its bounds at every step (no rate bound)'
        s = (f'V_G within {self.vg_measured:.2f} V +- ({self.measurement_error:g} V + '
             f'{self.rate:g} V/s x time since the measurement {self.steps_since_measurement} '
             f'steps before the switch)')
        if params is not None and ts is not None:
            lo = _cached(self, params, ts)[0]
            s += f', the whole box from step {0 if lo is None else len(lo)}'
        return s

    def as_tuple(self) -> tuple:
        """``(vg_measured, rate, steps_since_measurement, measurement_error)``."""
        return (self.vg_measured, self.rate, self.steps_since_measurement,
                self.measurement_error)


@dataclass(frozen=True)
class SensorNoise:
    """Per-step bounds on the controller's measurement errors (see the module docstring).

    Parameters
    ----------
    p : float
        ``|n_P| <= p`` (W), finite, ``>= 0``.
    q : float
        ``|n_Q| <= q`` (var), finite, ``>= 0``.
    vg : float
        ``|n_VG| <= vg`` (V), finite, ``>= 0``.

    Raises
    ------
    CertificateError
        A bound that is not a real number in ``[0, 1e6]``; never any other exception.
    """

    p: float = 0.0
    q: float = 0.0
    vg: float = 0.0

    def __post_init__(self):
        for name, unit in (('p', 'W'), ('q', 'var'), ('vg', 'V')):
            v = checks.real(f'noise: {name}', getattr(self, name), error=CertificateError,
                            unit=unit, lo=0.0, hi=1e6)
            object.__setattr__(self, name, v)

    @property
    def is_zero(self) -> bool:
        return self.p == 0.0 and self.q == 0.0 and self.vg == 0.0

    def describe(self) -> str:
        return (f'sensor noise |n_P| <= {self.p:g} W, |n_Q| <= {self.q:g} var, '
                f'|n_VG| <= {self.vg:g} V per step')

    def as_tuple(self) -> tuple:
        return (self.p, self.q, self.vg)


def assumptions_of(cert) -> dict:
    """``envelope``/``noise``/``x0_box``/``margin`` keyword arguments that re-certify
    ``cert`` under the assumptions it states and with the decision margin it was decided
    with (``margin`` only when it is not today's :data:`inv_certificate.EPS`, e.g. the
    1e-9 V of a recorded older certificate; empty for a box certificate with today's
    margin)."""
    out = {}
    m = getattr(cert, 'margin', None)
    if m is not None and float(m) != EPS:
        out['margin'] = float(m)
    env = getattr(cert, 'envelope', None)
    if env:
        out['envelope'] = GridEnvelope(float(env[0]), float(env[1]), int(env[2]), float(env[3]))
    nz = getattr(cert, 'noise', None)
    if nz:
        out['noise'] = SensorNoise(*(float(v) for v in nz))
    box = getattr(cert, 'x0_box', None)
    if box:
        out['x0_box'] = (float(box[0]), float(box[1]))
    return out


def check_envelope(envelope):
    """None or a GridEnvelope, else CertificateError."""
    if envelope is not None and not isinstance(envelope, GridEnvelope):
        raise CertificateError(f'envelope must be an inv_certificate.GridEnvelope or None, got '
                               f'{type(envelope).__name__}')
    return envelope


def check_noise(noise):
    """None or a SensorNoise, else CertificateError."""
    if noise is not None and not isinstance(noise, SensorNoise):
        raise CertificateError(f'noise must be an inv_certificate.SensorNoise or None, got '
                               f'{type(noise).__name__}')
    return noise


_BANDS: dict = {}


def band_arrays(envelope, params, ts):
    """``(vg_lo, vg_hi)`` for the walk, or ``(None, None)`` for the box (cached, read-only)."""
    if envelope is None or envelope.is_box:
        return None, None
    return _cached(envelope, params, ts)[:2]


def band_sq(envelope, params, ts):
    """``(d_lo, d_hi)``: the band as squared bounds (V^2) intersected with the box, as the
    walk uses it, padded with the box (``d_min``, ``d_max``) to the end of the walk's block
    that holds the band's last step (:func:`inv_certificate._walk.block_end`), so the walk
    takes views of it (cached, read-only); ``(None, None)`` for the box."""
    if envelope is None or envelope.is_box:
        return None, None
    return _cached(envelope, params, ts)[2:]


class Prepared:
    """What ``certify`` needs of one (envelope, params, ts), computed once (cached).

    ``envelope`` is None for the box (then every other field is None too);
    ``fields`` the certificate fields (``envelope`` tuple, ``noise``,
    ``x0_box`` None); ``vg_lo``/``vg_hi`` (V, :func:`band_arrays`),
    ``d_lo``/``d_hi`` (V^2, :func:`band_sq`), ``words`` the reason phrase.
    """

    __slots__ = ('envelope', 'fields', 'vg_lo', 'vg_hi', 'd_lo', 'd_hi', 'words')


_LAST: tuple = (None, None, None, None)     # (envelope, params, ts, Prepared): identity hit
_PREPARED: dict = {}


def prepared(envelope, params, ts) -> Prepared:
    """:class:`Prepared` for a checked GridEnvelope (cached by value; the last one by
    identity: both are frozen, and the cache holds them, so an identity hit is the
    same value)."""
    global _LAST
    last = _LAST                              # one read: threads may replace it meanwhile
    if last[0] is envelope and last[1] is params and last[2] == ts:
        return last[3]
    key = (envelope, params, float(ts))
    got = _PREPARED.get(key)
    if got is None:
        got = Prepared()
        if envelope.is_box:
            got.envelope = got.vg_lo = got.vg_hi = got.d_lo = got.d_hi = None
            got.fields = dict(envelope=None, noise=None, x0_box=None)
            got.words = f'in [{params.vg_min:.2f}, {params.vg_max:.2f}] V'
        else:
            lo, hi, dl, dh = _cached(envelope, params, ts)
            got.envelope = envelope
            got.vg_lo, got.vg_hi, got.d_lo, got.d_hi = lo, hi, dl, dh
            got.fields = dict(envelope=envelope.as_tuple(), noise=None, x0_box=None)
            got.words = f'within the envelope ({envelope.describe(params, ts)})'
        if len(_PREPARED) >= 256:
            _PREPARED.clear()
        _PREPARED[key] = got
    _LAST = (envelope, params, ts, got)
    return got


def _cached(envelope, params, ts):
    key = (envelope, params, float(ts))
    got = _BANDS.get(key)
    if got is None:
        lo, hi = _band_arrays(envelope, params, ts)
        if lo is None:
            got = (None, None, None, None)
        else:
            dl = np.clip(lo, params.vg_min, params.vg_max)
            dh = np.clip(hi, params.vg_min, params.vg_max)
            n = block_end(lo.shape[0])
            d_lo = np.full(n, params.d_min)
            d_hi = np.full(n, params.d_max)
            d_lo[:lo.shape[0]] = dl * dl
            d_hi[:lo.shape[0]] = dh * dh
            got = (lo, hi, d_lo, d_hi)
            for a in got:
                a.setflags(write=False)
        if len(_BANDS) >= 256:
            _BANDS.clear()
        _BANDS[key] = got
    return got


def _band_arrays(envelope, params, ts):
    lo0, hi0 = envelope.band(params, ts, 1)
    if lo0[0] > hi0[0]:
        raise CertificateError(
            f'envelope: the measured V_G {envelope.vg_measured:.3f} V +- '
            f'{float(envelope.half_width(0, ts)):.3g} V at the first command lies outside the '
            f'grid bounds [{params.vg_min:.2f}, {params.vg_max:.2f}] V: the grid breaks the '
            f'model; refused')
    m = envelope.box_step(params, ts)
    if m == 0:
        return None, None
    return envelope.band(params, ts, m)


def _corner_max(mats, p, q):
    """``max_{c in {(p, q), (p, -q)}} ||mats @ c||`` for stacked (L, 2, 2) matrices."""
    a = np.hypot(mats[:, 0, 0] * p + mats[:, 0, 1] * q, mats[:, 1, 0] * p + mats[:, 1, 1] * q)
    b = np.hypot(mats[:, 0, 0] * p - mats[:, 0, 1] * q, mats[:, 1, 0] * p - mats[:, 1, 1] * q)
    return np.maximum(a, b)


class _NoiseGains:
    """Per-loop constants of the noise bound (cached on the LoopData).

    ``h[i]`` is the response of the applied offset to an offset disturbance ``i`` steps
    earlier: ``h[0] = I``, ``h[i] = -K M^(i-1) Gamma B`` (i = 1..L).
    """

    def __init__(self, ld):
        disc = discretise(ld.params, ld.ts)
        gb = disc.gamma_b
        kp = np.stack([np.stack([ld.kp[0], ld.kp[1]], -1), np.stack([ld.kp[2], ld.kp[3]], -1)],
                      -2)                                   # (L+1, 2, 2): K M^i
        pw = np.stack([np.stack([ld.pw[0], ld.pw[1]], -1), np.stack([ld.pw[2], ld.pw[3]], -1)],
                      -2)                                   # M^i
        self.kp = kp
        self.pw = pw
        lmax = kp.shape[0] - 1                              # L = 4096
        self.h = np.concatenate([np.eye(2)[None], -(kp[:lmax] @ gb)])   # (L+1, 2, 2)
        r = ld.r
        rinv = np.linalg.inv(r)
        gamma = float(np.linalg.norm(r @ ld.step @ rinv, 2)) * (1.0 + _NORM_SLACK)
        if not gamma < 1.0:
            raise CertificateError(f'the noise bound needs a contraction of the loop in its '
                                   f'Lyapunov norm; got {gamma!r} >= 1; refused')
        # for i > L: ||h[i] y|| <= ||K M^L R^-1|| gamma^(i-1-L) ||R Gamma B y||
        self.tail_gain = (float(np.linalg.norm(kp[lmax] @ rinv, 2)) / (1.0 - gamma)
                          * (1.0 + _NORM_SLACK))
        self.r_gb = r @ gb
        self.gb = gb
        self.k = ld.k
        self.k_rinv = float(np.linalg.norm(ld.k @ rinv, 2)) * (1.0 + _NORM_SLACK)
        self.r = r
        self.gv = np.hypot(self.h[:, 0, 0], self.h[:, 1, 0])   # ||h[i] e1||
        self.gv_tail = self.tail_gain * float(np.hypot(*self.r_gb[:, 0]))


def _gains(ld) -> _NoiseGains:
    ng = getattr(ld, '_noise_gains', None)
    if ng is None:
        ng = _NoiseGains(ld)
        ld._noise_gains = ng
    return ng


def noise_radius(ld, noise, vg_hi=None, x0_box=None):
    """Per-step offset radius (V^2) of the walk for ``noise`` (module docstring).

    Parameters
    ----------
    ld : LoopData
        Sampled kind.
    noise : SensorNoise or None
    vg_hi : ndarray, shape (M,), optional
        Top of the band at steps ``0..M-1`` (V); ``vg_max`` after (and
        without a band).
    x0_box : (float, float), optional
        Half widths (W, var) of the box around ``x0`` the true initial state
        lies in.

    Returns
    -------
    ndarray, shape (NOISE_STEPS + 1,), or None
        ``radius[k]`` for ``k < NOISE_STEPS``; the last entry bounds every
        later step. None when there is nothing to bound (no noise, no box).
    """
    has_noise = noise is not None and not noise.is_zero
    p0, q0 = (0.0, 0.0) if x0_box is None else (float(x0_box[0]), float(x0_box[1]))
    if not has_noise and p0 == 0.0 and q0 == 0.0:
        return None
    ng = _gains(ld)
    n = NOISE_STEPS
    rad = np.zeros(n + 1)
    if has_noise:
        # z_j = -K n_j + delta_j e1, ||h[i] z_j|| <= max_c ||h[i] K c|| + |delta_j| ||h[i] e1||
        # (corner maximum exact: convex in n), |delta_j| <= 2 vg_hi_j vg + vg^2
        vh = np.full(n, ld.vg_max)
        if vg_hi is not None:
            m = min(n, len(vg_hi))
            vh[:m] = np.minimum(np.asarray(vg_hi, dtype=float)[:m], ld.vg_max)
        dmax = (2.0 * noise.vg) * vh + noise.vg * noise.vg
        dmax_inf = (2.0 * noise.vg) * ld.vg_max + noise.vg * noise.vg
        gx = _corner_max(ng.h @ ng.k, noise.p, noise.q)              # (L+1,)
        gx_tail = ng.tail_gain * float(_corner_max((ng.r_gb @ ng.k)[None], noise.p,
                                                   noise.q)[0])
        # r_k = sum_{i<=k} (gx_i + gv_i dmax_{k-i})
        rad[:n] = np.cumsum(gx[:n]) + np.convolve(ng.gv[:n], dmax)[:n]
        rad[n] = (float(np.sum(gx)) + gx_tail
                  + dmax_inf * (float(np.sum(ng.gv)) + ng.gv_tail))
        rad[:n] = np.minimum(rad[:n], rad[n])   # both are bounds; keep the smaller
        rad *= (1.0 + 1e-9)                     # rounding of the sums, sound side
    if p0 or q0:
        r0 = _corner_max(ng.kp[:n], p0, q0) * (1.0 + _NORM_SLACK)
        rm = _corner_max(ng.r[None] @ ng.pw[n:n + 1], p0, q0)[0]
        r0_inf = ng.k_rinv * float(rm) * (1.0 + _NORM_SLACK)
        rad[:n] += r0
        rad[n] += r0_inf
    return rad


def shifted(envelope, steps: int):
    """The same envelope seen from ``steps`` commands later (its step 0 at that switch)."""
    if envelope is None or envelope.is_box:
        return envelope
    return GridEnvelope(envelope.vg_measured, envelope.rate,
                        envelope.steps_since_measurement + int(steps),
                        envelope.measurement_error)


def state_box(params, ts, gain, noise, j: int, x0_box=None):
    """Half widths (W, var) of a box holding the true state ``j`` steps after a state known
    within ``x0_box`` (default: the noise bounds ``(p, q)``, a measurement), with noisy
    commands in between: ``|M^j| b_0 + sum_{i<j} |M^(j-1-i) Gamma B| b_z``, ``b_z = |K| [p, q]
    + [2 vg_max n_vg + n_vg^2, 0]`` (elementwise absolute values: sound interval
    arithmetic on ``e_{i+1} = M e_i + Gamma B z_i``)."""
    k = np.asarray(gain, dtype=float).reshape(2, 2)
    gb = discretise(params, ts).gamma_b
    m = closed_loop_matrix(params, k, ts)
    nz = noise if noise is not None else SensorNoise()
    n = np.array([nz.p, nz.q])
    b0 = n if x0_box is None else np.asarray(x0_box, dtype=float)
    bz = np.abs(k) @ n + np.array([2.0 * params.vg_max * nz.vg + nz.vg * nz.vg, 0.0])
    box = np.zeros(2)
    mp = np.eye(2)
    for _ in range(int(j)):
        box += np.abs(mp @ gb) @ bz
        mp = m @ mp
    box += np.abs(mp) @ b0
    box *= 1.0 + 1e-9
    return (float(box[0]), float(box[1]))
