"""R and L of the running plant from its measured currents and commands (ROS-free).

Method (``docs/identify.md``)
-----------------------------
1. **Instrumental-variable least squares of the discretised dynamics.** Over samples
   ``z_{k+1} = phi z_k + g w_k + e_k`` (:mod:`inv_identify.samples`; complex ``phi``, ``g``:
   four real unknowns ``beta``). Plain least squares is biased here: the measured ``z_k`` carries
   the sensor error that is also in ``e_k``, and the controller's offset ``w_k = c - K z_k``
   is computed from that same measurement (closed loop). The instruments are the state and
   offset one step earlier (``z_{k-1}``, ``w_{k-1}``): correlated with the regressors,
   independent of ``e_k = n_{k+1} - phi n_k + g delta_d_k`` when the sensor errors are
   independent from step to step. ``beta = (Z'X)^-1 Z'y``; its covariance is the sandwich
   ``(Z'X)^-1 S (X'Z)^-1`` with ``S`` the Newey-West estimate (Bartlett weights, two lags) of
   the covariance of ``sum Z_k e_k`` (``e_k`` is a moving average of order one).
2. **Minimum distance to the physical model.** ``beta(R, L, omega)`` in closed form
   (:func:`inv_core.discretise` of ``PlantParams(r=R, l=L, omega=omega)``): minimise
   ``(beta_hat - beta)' V^-1 (beta_hat - beta)`` over ``(ln R, ln L, omega)`` (omega held at
   the given value with ``fit_omega=False``) by Gauss-Newton. The covariance is
   ``(J' V^-1 J)^-1``; the minimum is a chi-square with ``4 - parameters`` degrees of freedom
   when the structure (plant, delay) is right: it is reported as the structure check.
3. **Intervals.** ``exp(ln R_hat +- z se)`` (and ``omega_hat +- z se``) with
   ``z = Phi^-1(1 - (1 - C) / (2 n))`` for ``n`` fitted parameters: each interval at
   ``1 - (1 - C)/n``, so their box holds the true plant with probability at least C
   (Bonferroni), asymptotically (many samples; normal estimate).

The residual is the one-step prediction error of the fitted plant (RMS, W and var): about
``sqrt(1 + |phi|^2)`` times the sensor error's standard deviation when the model is right.

Excitation: the data must move the state other than by the controller's answer to noise:
steps of the setpoint (a transient), or with a delay also V_G changes. A run that holds one
setpoint excites the plant only through the controller's answer to sensor noise: the
instruments are weak and the normal approximation fails, so a standard error of ln R or ln L
above :data:`MAX_SE_LOG` is refused (:class:`IdentificationError`) rather than reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from inv_core import PlantParams, discretise
from inv_core.checks import real

from inv_identify.samples import Samples, regression_samples

__all__ = ['IdentificationError', 'Identification', 'identify', 'identify_recording',
           'interval_z', 'DEFAULT_CONFIDENCE', 'MIN_SAMPLES', 'MAX_SE_LOG']

#: Confidence of the box when none is given.
DEFAULT_CONFIDENCE = 0.95
#: Fewest samples an identification is attempted on.
MIN_SAMPLES = 20
#: Largest condition number of ``Z'X`` (scaled) accepted: beyond, the data does not excite.
MAX_CONDITION = 1e10
#: Largest standard error of ln R or ln L reported: beyond, the normal approximation the
#: confidence rests on is not to be trusted (weak instruments) and the data is refused.
MAX_SE_LOG = 0.25
#: Smallest standard error of ln R and ln L used for the intervals: the float accuracy of the
#: fit (convergence and rounding of the model's matrices); noise-free data (a simulator
#: without sensor noise) would otherwise give a box that rounding alone can miss.
MIN_SE_LOG = 1e-9
#: Newey-West lags (the equation error is a moving average of order one).
HAC_LAGS = 2


class IdentificationError(ValueError):
    """The data cannot identify the plant (too few samples, no excitation, bad input)."""


@dataclass(frozen=True)
class Identification:
    """An identified plant.

    ``r``, ``l``: estimates (ohm, H); ``r_interval``, ``l_interval``: ``(lo, hi)`` whose box
    holds the true plant with probability ``confidence`` (asymptotic, module docstring);
    ``se_log``: standard errors of ``ln R``, ``ln L``; ``residual_rms``: one-step prediction
    error (W, var); ``chi2``/``chi2_p``: the structure check (2 degrees of freedom);
    ``n``: samples; ``delay``: periods of computation delay assumed; ``ts`` (s); ``omega``
    (rad/s): the fitted grid frequency with its interval ``omega_interval`` (the three
    intervals a joint box at ``confidence``), or the given one (``omega_interval`` None).
    """

    r: float
    l: float
    r_interval: tuple
    l_interval: tuple
    confidence: float
    se_log: tuple
    residual_rms: tuple
    chi2: float
    chi2_p: float
    n: int
    delay: int
    ts: float
    omega: float
    omega_interval: tuple | None = None

    def contains(self, r: float, l: float) -> bool:
        """True if ``(r, l)`` lies in the identified box."""
        return (self.r_interval[0] <= r <= self.r_interval[1]
                and self.l_interval[0] <= l <= self.l_interval[1])

    def summary(self) -> list:
        """Lines for an operator (units, confidence, residual, structure check)."""
        c = self.confidence * 100
        return [
            f'R = {self.r:.5g} ohm, {c:g} % interval [{self.r_interval[0]:.5g}, '
            f'{self.r_interval[1]:.5g}] ohm (se of ln R {self.se_log[0]:.3g})',
            f'L = {self.l * 1e3:.5g} mH, {c:g} % interval [{self.l_interval[0] * 1e3:.5g}, '
            f'{self.l_interval[1] * 1e3:.5g}] mH (se of ln L {self.se_log[1]:.3g})',
            f'the box {"R x L x omega" if self.omega_interval is not None else "R x L"} holds '
            f'the true plant with {c:g} % confidence (Bonferroni, asymptotic; '
            f'docs/identify.md)',
            f'residual (one-step prediction error, RMS): {self.residual_rms[0]:.4g} W, '
            f'{self.residual_rms[1]:.4g} var over {self.n} samples',
            f'structure check (chi-square, {4 - self.n_params} dof): {self.chi2:.3g}, '
            f'p = {self.chi2_p:.3g} (delay {self.delay}, ts {self.ts * 1e3:g} ms)',
            (f'omega = {self.omega:.6g} rad/s, interval [{self.omega_interval[0]:.6g}, '
             f'{self.omega_interval[1]:.6g}] (fitted)' if self.omega_interval is not None
             else f'omega = {self.omega:g} rad/s (given, not fitted)'),
        ]

    @property
    def n_params(self) -> int:
        """Parameters fitted: R and L, and omega when it was."""
        return 2 if self.omega_interval is None else 3


def interval_z(confidence: float, n_params: int = 2) -> float:
    """The normal quantile of each of ``n_params`` intervals for a joint box at ``confidence``
    (Bonferroni: each two-sided interval at ``1 - (1 - confidence) / n_params``)."""
    return float(stats.norm.ppf(1.0 - (1.0 - confidence) / (2.0 * n_params)))


def _real_rows(z, w):
    """Real design rows of ``phi z + g w`` for ``beta = [Re phi, Im phi, Re g, Im g]``:
    shape (N, 2, 4) (rows: the real and imaginary parts)."""
    zr, zi, wr, wi = z.real, z.imag, w.real, w.imag
    re = np.stack([zr, -zi, wr, -wi], axis=-1)
    im = np.stack([zi, zr, wi, wr], axis=-1)
    return np.stack([re, im], axis=1)


def _beta_of(r, l, omega, ts):
    disc = discretise(PlantParams(r=r, l=l, omega=omega), ts)
    return np.array([disc.phi[0, 0], disc.phi[1, 0], disc.gamma_b[0, 0], disc.gamma_b[1, 0]])


def _iv(samples: Samples):
    """``(beta, V, residuals (N, 2))`` of the instrumental-variable regression."""
    x = _real_rows(samples.z0, samples.w)                     # (N, 2, 4)
    zz = _real_rows(samples.zi, samples.wi)
    y = np.stack([samples.z1.real, samples.z1.imag], axis=1)  # (N, 2)
    # scale the columns (states ~1e3 W, offsets ~1e4 V^2) for a meaningful condition number
    sx = np.sqrt(np.mean(x ** 2, axis=(0, 1))) + 1e-300
    sz = np.sqrt(np.mean(zz ** 2, axis=(0, 1))) + 1e-300
    xs, zs = x / sx, zz / sz
    a = np.einsum('nri,nrj->ij', zs, xs)
    cond = np.linalg.cond(a)
    if not np.isfinite(cond) or cond > MAX_CONDITION:
        raise IdentificationError(
            f'the data does not excite the plant (condition number {cond:.3g} of the '
            f'instrumented regression): record a step of the setpoint (docs/identify.md)')
    b = np.linalg.solve(a, np.einsum('nri,nr->i', zs, y))
    beta = b / sx
    e = y - np.einsum('nri,i->nr', x, beta)
    g = np.einsum('nri,nr->ni', zs, e)                        # per-step scores (N, 4)
    s = g.T @ g
    for lag in range(1, HAC_LAGS + 1):
        wgt = 1.0 - lag / (HAC_LAGS + 1.0)
        gam = g[lag:].T @ g[:-lag]
        s += wgt * (gam + gam.T)
    ai = np.linalg.inv(a)
    v = ai @ s @ ai.T
    v = v / np.outer(sx, sx)
    return beta, 0.5 * (v + v.T), e


def _start(beta, omega, ts, nominal):
    """A starting plant from ``beta`` (direct inversion), else the nominal one."""
    phi = complex(beta[0], beta[1])
    g = complex(beta[2], beta[3])
    mod = abs(phi)
    if 0.0 < mod < 1.0 and g != 0:
        a = -math.log(mod) / ts
        l_c = 1.5 * (1.0 - phi) / (g * complex(a, -omega))
        if l_c.real > 0 and math.isfinite(l_c.real) and a > 0:
            return a * l_c.real, l_c.real
    return nominal.r, nominal.l


def identify(samples: Samples, ts: float, omega: float, *,
             confidence: float = DEFAULT_CONFIDENCE,
             nominal: PlantParams | None = None, fit_omega: bool = True) -> Identification:
    """Identify ``(R, L)`` with a box at ``confidence`` (module docstring).

    Parameters
    ----------
    samples : Samples
        From :func:`inv_identify.samples.regression_samples` (its delay is the model's).
    ts : float
        Sample period (s).
    omega : float
        Grid angular frequency (rad/s): where its fit starts, or with ``fit_omega=False``
        the model's, taken as known.
    confidence : float
        In (0, 1): the box's joint confidence.
    nominal : PlantParams, optional
        Where the search starts if the direct inversion fails (default Table I).
    fit_omega : bool
        Fit omega with R and L (default): a grid 0.2 Hz off the nominal 50 Hz biases L by
        0.4 % when omega is held at the nominal value.

    Raises
    ------
    IdentificationError
        Too few samples, no excitation, a search that does not converge, a bad argument.
    """
    try:
        ts = real('ts', ts, unit='s', lo=0.0, lo_open=True)
        omega = real('omega', omega, unit='rad/s', lo=0.0, lo_open=True)
        confidence = real('confidence', confidence, lo=0.0, lo_open=True, hi=1.0)
        if confidence >= 1.0:
            raise ValueError(f'confidence must be below 1, got {confidence!r}')
    except ValueError as exc:
        raise IdentificationError(str(exc)) from None
    if not isinstance(samples, Samples):
        raise IdentificationError(f'samples must be inv_identify.samples.Samples, got '
                                  f'{type(samples).__name__}')
    if len(samples) < MIN_SAMPLES:
        raise IdentificationError(f'{len(samples)} samples: at least {MIN_SAMPLES} consecutive '
                                  f'measured steps with their commands are needed')
    if not isinstance(fit_omega, bool):
        raise IdentificationError(f'fit_omega must be True or False, got {fit_omega!r}')
    if nominal is not None and not isinstance(nominal, PlantParams):
        raise IdentificationError(f'nominal must be a PlantParams, got {type(nominal).__name__}')
    nominal = nominal if nominal is not None else PlantParams()
    try:
        return _fit(samples, ts, omega, confidence, nominal, bool(fit_omega))
    except (np.linalg.LinAlgError, OverflowError, FloatingPointError, ZeroDivisionError) as exc:
        raise IdentificationError(f'the fit failed numerically ({type(exc).__name__}: {exc}): '
                                  f'the data does not identify the plant') from None


def _fit(samples, ts, omega, confidence, nominal, fit_omega):
    beta, v, _ = _iv(samples)
    try:
        w_inv = np.linalg.inv(v)
    except np.linalg.LinAlgError:
        raise IdentificationError('the estimate has a singular covariance (no noise, or no '
                                  'excitation): nothing to state a confidence from') from None
    r, l = _start(beta, omega, ts, nominal)
    # parameters: ln R, ln L (and omega itself, rad/s, when it is fitted)
    p = np.array([math.log(r), math.log(l)] + ([omega] if fit_omega else []))
    steps_fd = np.array([1e-6, 1e-6] + ([1e-6 * omega] if fit_omega else []))

    def model(q):
        return _beta_of(math.exp(q[0]), math.exp(q[1]), q[2] if fit_omega else omega, ts)

    for _ in range(60):
        try:
            f0 = model(p)
            jac = np.column_stack([(model(p + np.eye(p.size)[i] * steps_fd[i]) - f0) / steps_fd[i]
                                   for i in range(p.size)])
        except ValueError:
            raise IdentificationError(f'the search left the physical range (R = '
                                      f'{math.exp(p[0]):.3g} ohm, L = {math.exp(p[1]):.3g} H): '
                                      f'the data does not fit the plant model') from None
        info = jac.T @ w_inv @ jac
        step = np.linalg.solve(info, jac.T @ w_inv @ (beta - f0))
        limit = np.array([1.0, 1.0] + ([0.1 * omega] if fit_omega else []))
        step = np.clip(step, -limit, limit)
        p = p + step
        if np.all(np.abs(step) < 1e-10 * np.array([1.0, 1.0] + ([omega] if fit_omega else []))):
            break
    else:
        raise IdentificationError('the fit did not converge in 60 Gauss-Newton steps')
    r, l = float(math.exp(p[0])), float(math.exp(p[1]))
    om = float(p[2]) if fit_omega else omega
    f0 = model(p)
    resid = beta - f0
    chi2 = float(resid @ w_inv @ resid)
    cov = np.linalg.inv(info)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    if not np.all(se[:2] <= MAX_SE_LOG):
        raise IdentificationError(
            f'the data does not excite the plant enough (standard error of ln R {se[0]:.3g}, '
            f'of ln L {se[1]:.3g}; at most {MAX_SE_LOG:g} is reported): record steps of the '
            f'setpoint (docs/identify.md)')
    se[:2] = np.maximum(se[:2], MIN_SE_LOG)
    zq = interval_z(confidence, p.size)
    if fit_omega:
        se_w = max(float(se[2]), MIN_SE_LOG * om)
        omega_interval = (om - zq * se_w, om + zq * se_w)
    else:
        omega_interval = None
    pred = complex(f0[0], f0[1]) * samples.z0 + complex(f0[2], f0[3]) * samples.w
    err = samples.z1 - pred
    rms = (float(np.sqrt(np.mean(err.real ** 2))), float(np.sqrt(np.mean(err.imag ** 2))))
    dof = 4 - p.size
    return Identification(
        r=r, l=l, r_interval=(r * math.exp(-zq * se[0]), r * math.exp(zq * se[0])),
        l_interval=(l * math.exp(-zq * se[1]), l * math.exp(zq * se[1])),
        confidence=confidence, se_log=(float(se[0]), float(se[1])), residual_rms=rms,
        chi2=chi2, chi2_p=float(stats.chi2.sf(chi2, dof)), n=len(samples),
        delay=samples.delay, ts=ts, omega=om, omega_interval=omega_interval)


def identify_recording(meas: dict, cmd: dict, ts: float, omega: float, *,
                       delay: int | None = None, confidence: float = DEFAULT_CONFIDENCE,
                       nominal: PlantParams | None = None, fit_omega: bool = True):
    """:func:`identify` on recorded columns, with the delay given or chosen by the data.

    ``delay=None``: both 0 and 1 are fitted and the one with the smaller residual is
    returned (a wrong delay leaves the command's step in the residual: several times the
    sensor error, and a structure check far in the tail).

    Returns
    -------
    best : Identification
    tried : dict
        ``{delay: Identification or the IdentificationError's message}``.

    Raises
    ------
    IdentificationError
        No delay identifies the plant (the message says why), or bad columns.
    """
    delays = (0, 1) if delay is None else (delay,)
    tried = {}
    for dl in delays:
        try:
            samples = regression_samples(meas, cmd, dl)
            tried[dl] = identify(samples, ts, omega, confidence=confidence, nominal=nominal,
                                 fit_omega=fit_omega)
        except IdentificationError as exc:
            tried[dl] = str(exc)
        except ValueError as exc:
            raise IdentificationError(str(exc)) from None
    fits = {dl: r for dl, r in tried.items() if isinstance(r, Identification)}
    if not fits:
        raise IdentificationError('; '.join(f'delay {dl}: {m}' for dl, m in tried.items()))
    best = min(fits.values(), key=lambda r: math.hypot(*r.residual_rms))
    return best, tried
