"""Search over the feedback gain K: the paper's Monte Carlo, a constrained optimiser, the front.

The paper (Section III-C, IV) samples the four entries of K uniformly in a
neighbourhood of zero and keeps the gain with the largest achievability rate

    S(K) = (number of admitted x_ref) / (number of sampled x_ref)

on its domain, from the origin. Here S(K) is evaluated with the certificate's
vectorised :func:`inv_certificate.certificate.achievable_mask` in any of its
modes (``sampled`` by default: exact for the ZOH loop the nodes run).

With exact transients S is maximised by K = 0 (feedforward only: the input
offset never moves, so the sampled test is the steady test) but that loop is
poorly damped (zeta ~ 0.095, settling ~ 0.13 s). The real question is S
against closed-loop performance, so :func:`optimise` maximises S(K) subject to
a damping-ratio and/or settling-time requirement of the *sampled* loop
(scipy differential evolution, seeded), and :func:`pareto_front` extracts the
non-dominated (S high, settling time low) gains of a run or a sweep.

Everything is seeded (``numpy.random.default_rng`` / scipy ``seed``) and
reproducible; long runs write a progress bar on stderr.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import differential_evolution

from inv_core import PlantParams, as_gain, closed_loop_matrix, discretise
from inv_certificate.certificate import CertificateError, achievable_mask

__all__ = [
    'LoopPerformance',
    'loop_performance',
    'settling_time',
    'sampled_damping_ratio',
    'ScoreFunction',
    'make_score',
    'SearchResult',
    'monte_carlo',
    'optimise',
    'pareto_front',
    'pareto_sweep',
    'Progress',
]

#: S(K): a gain (2, 2) -> admitted fraction in [0, 1].
ScoreFunction = Callable[[np.ndarray], float]


class Progress:
    """A plain-text progress bar on stderr (no dependency).

    ``Progress(total, label)``; call :meth:`update` with a short status string;
    :meth:`close` ends the line. Silent when ``enabled`` is False.
    """

    def __init__(self, total: int, label: str, *, enabled: bool = True, width: int = 28,
                 stream=None) -> None:
        self.total = max(int(total), 1)
        self.label = label
        self.enabled = enabled
        self.width = width
        self.stream = stream if stream is not None else sys.stderr
        self.count = 0
        self.t0 = time.perf_counter()
        self._last = -1.0

    def update(self, n: int = 1, status: str = '') -> None:
        self.count += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.2 and self.count < self.total:
            return
        self._last = now
        frac = min(self.count / self.total, 1.0)
        bar = '#' * int(round(frac * self.width))
        el = now - self.t0
        eta = el / frac - el if frac > 0 else float('nan')
        self.stream.write(f'\r{self.label} [{bar:<{self.width}}] {self.count}/{self.total} '
                          f'{el:6.1f}s eta {eta:6.1f}s {status}   ')
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._last = -1.0
            self.count = max(self.count - 1, 0)
            self.update(1)
            self.stream.write('\n')
            self.stream.flush()


@dataclass(frozen=True)
class LoopPerformance:
    """Closed-loop performance of the sampled loop ``e_{k+1} = (phi - gamma B K) e_k``.

    Attributes
    ----------
    stable : bool
        Spectral radius below 1.
    spectral_radius : float
    damping_ratio : float
        Smallest ``-Re(s)/|s|`` over ``s = ln(z) / ts`` of the discrete poles z
        (1 for real positive poles; 0 or negative if unstable).
    settling_time_s : float
        2 % settling time (s) for the worst initial error direction: the
        smallest ``k ts`` with ``||M^j||_2 <= tol`` for every ``j >= k``
        (``inf`` if unstable or not settled within the horizon).
    """

    stable: bool
    spectral_radius: float
    damping_ratio: float
    settling_time_s: float


def sampled_damping_ratio(params: PlantParams, gain, *, ts: float = 1e-3) -> float:
    """Damping ratio of the sampled loop's poles mapped to ``s = ln(z)/ts``."""
    z = np.linalg.eigvals(closed_loop_matrix(params, gain, ts))
    s = np.log(z.astype(complex)) / ts
    mag = np.abs(s)
    zeta = np.where(mag > 0, -s.real / np.where(mag > 0, mag, 1.0), 1.0)
    return float(np.min(zeta))


_DISC_CACHE: dict = {}


def _disc(params: PlantParams, ts: float):
    key = (params, float(ts))
    d = _DISC_CACHE.get(key)
    if d is None:
        if len(_DISC_CACHE) > 16:
            _DISC_CACHE.clear()
        d = _DISC_CACHE[key] = discretise(params, ts)
    return d


def _power_norms(m: np.ndarray, n: int) -> np.ndarray:
    """Spectral norms of ``M^k`` for k = 0..n, vectorised by doubling."""
    powers = np.eye(2)[None]
    step = m.copy()
    while len(powers) < n + 1:
        powers = np.concatenate([powers, powers @ step])
        step = step @ step
    powers = powers[:n + 1]
    fro2 = np.einsum('kij,kij->k', powers, powers)
    with np.errstate(divide='ignore', invalid='ignore', over='ignore', under='ignore'):
        det = np.linalg.det(powers)
    # Largest singular value of a 2x2 matrix: s^2 = (F + sqrt(F^2 - 4 det^2)) / 2.
    disc = np.sqrt(np.maximum(fro2 ** 2 - 4.0 * det ** 2, 0.0))
    return np.sqrt(0.5 * (fro2 + disc))


def settling_time(params: PlantParams, gain, *, ts: float = 1e-3, tol: float = 0.02,
                  max_time_s: float = 2.0) -> float:
    """Worst-direction ``tol`` settling time (s) of the sampled error loop.

    Computed from the spectral norms of the powers ``M^k``, k = 0..max_time_s/ts
    (exact for the discrete loop, non-normal transients included).
    """
    m = closed_loop_matrix(params, gain, disc=_disc(params, ts))
    if float(np.max(np.abs(np.linalg.eigvals(m)))) >= 1.0:
        return math.inf
    return _settled(_power_norms(m, int(math.ceil(max_time_s / ts))), tol, ts)


def _settled(norms: np.ndarray, tol: float, ts: float) -> float:
    above = np.flatnonzero(norms > tol)
    if len(above) == 0:
        return 0.0
    last = int(above[-1])
    if last >= len(norms) - 1:
        return math.inf
    return (last + 1) * ts


def loop_performance(params: PlantParams, gain, *, ts: float = 1e-3, tol: float = 0.02,
                     max_time_s: float = 2.0) -> LoopPerformance:
    """Stability, damping ratio and settling time of the sampled loop for ``gain``."""
    m = closed_loop_matrix(params, gain, disc=_disc(params, ts))
    z = np.linalg.eigvals(m)
    rho = float(np.max(np.abs(z)))
    stable = rho < 1.0
    s = np.log(z.astype(complex)) / ts
    mag = np.abs(s)
    zeta = float(np.min(np.where(mag > 0, -s.real / np.where(mag > 0, mag, 1.0), 1.0)))
    ts_settle = math.inf
    if stable:
        norms = _power_norms(m, int(math.ceil(max_time_s / ts)))
        ts_settle = _settled(norms, tol, ts)
    return LoopPerformance(stable=stable, spectral_radius=rho, damping_ratio=zeta,
                           settling_time_s=ts_settle)


def make_score(params: PlantParams, x_refs, x0=(0.0, 0.0), *, ts: float = 1e-3,
               mode: str = 'sampled') -> ScoreFunction:
    """S(K) on the setpoints ``x_refs`` (N, 2) from ``x0`` with the certificate's mode.

    Calls :func:`inv_certificate.certificate.achievable_mask` once per gain
    (vectorised over the setpoints). A gain that does not stabilise the loop
    scores 0 (the certificate refuses it: no setpoint is achievable).
    """

    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    x0 = np.asarray(x0, dtype=float)

    def score(gain) -> float:
        k = as_gain(gain)
        try:
            mask = achievable_mask(params, x_refs, x0, k, ts=ts, mode=mode)
        except CertificateError:
            return 0.0
        return float(np.count_nonzero(mask)) / len(x_refs)

    score.mode = mode
    score.n_points = len(x_refs)
    return score


@dataclass
class SearchResult:
    """All gains evaluated by a search, with S and the loop performance of each.

    ``gains`` (n, 2, 2); ``scores``, ``damping``, ``settling_s`` (n,);
    ``feasible`` (n,) bool: stable and meeting the run's performance
    requirement. ``best_index`` is the feasible gain with the largest S (ties:
    the faster settling), -1 if none.
    """

    method: str
    seed: int
    gains: np.ndarray
    scores: np.ndarray
    damping: np.ndarray
    settling_s: np.ndarray
    feasible: np.ndarray
    time_s: float
    requirement: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @property
    def best_index(self) -> int:
        idx = np.flatnonzero(self.feasible)
        if len(idx) == 0:
            return -1
        order = np.lexsort((self.settling_s[idx], -self.scores[idx]))
        return int(idx[order[0]])

    @property
    def best_gain(self) -> np.ndarray | None:
        i = self.best_index
        return None if i < 0 else self.gains[i].copy()

    @property
    def best_score(self) -> float:
        i = self.best_index
        return float('nan') if i < 0 else float(self.scores[i])

    def to_dict(self) -> dict:
        i = self.best_index
        return {
            'method': self.method, 'seed': self.seed, 'n_evals': int(len(self.scores)),
            'time_s': self.time_s, 'requirement': dict(self.requirement),
            'best_gain': None if i < 0 else self.gains[i].tolist(),
            'best_score': None if i < 0 else float(self.scores[i]),
            'best_damping': None if i < 0 else float(self.damping[i]),
            'best_settling_s': None if i < 0 else float(self.settling_s[i]),
            'info': dict(self.info),
        }


def _meets(perf: LoopPerformance, zeta_min, settling_max) -> bool:
    if not perf.stable:
        return False
    if zeta_min is not None and perf.damping_ratio < zeta_min:
        return False
    if settling_max is not None and not perf.settling_time_s <= settling_max:
        return False
    return True


class _Recorder:
    """Evaluates gains, caches by value, records every evaluation."""

    def __init__(self, score_fn, params, ts, zeta_min, settling_max, progress):
        self.score_fn = score_fn
        self.params = params
        self.ts = ts
        self.zeta_min = zeta_min
        self.settling_max = settling_max
        self.progress = progress
        self.rows: list = []
        self.cache: dict = {}
        self.best = -1.0

    def evaluate(self, k: np.ndarray, *, score_infeasible: bool = True):
        key = tuple(np.round(k.ravel(), 12))
        if key in self.cache:
            return self.cache[key]
        perf = loop_performance(self.params, k, ts=self.ts)
        ok = _meets(perf, self.zeta_min, self.settling_max)
        s = float(self.score_fn(k)) if perf.stable and (ok or score_infeasible) else 0.0
        self.rows.append((k.copy(), s, perf.damping_ratio, perf.settling_time_s, ok))
        self.cache[key] = (s, perf, ok)
        if ok and s > self.best:
            self.best = s
        if self.progress is not None:
            self.progress.update(1, f'best S={self.best:.4f}')
        return s, perf, ok

    def result(self, method, seed, t0, info=None) -> SearchResult:
        if self.rows:
            gains = np.array([r[0] for r in self.rows])
            cols = [np.array([r[j] for r in self.rows]) for j in (1, 2, 3, 4)]
        else:
            gains = np.zeros((0, 2, 2))
            cols = [np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, bool)]
        return SearchResult(method=method, seed=int(seed), gains=gains, scores=cols[0],
                            damping=cols[1], settling_s=cols[2], feasible=cols[3].astype(bool),
                            time_s=time.perf_counter() - t0,
                            requirement={'zeta_min': self.zeta_min,
                                         'settling_max_s': self.settling_max},
                            info=info or {})


def monte_carlo(score_fn: ScoreFunction, params: PlantParams, *, n_samples: int,
                radius: float = 0.2, center=None, seed: int = 0, ts: float = 1e-3,
                include_zero: bool = True, progress: bool = True) -> SearchResult:
    """The paper's Monte Carlo over K.

    Parameters
    ----------
    score_fn : callable
        S(K), e.g. from :func:`make_score`.
    n_samples : int
        Number of random gains (plus K = 0 first if ``include_zero``).
    radius : float
        Each entry ``k_ij`` uniform in ``center_ij + [-radius, radius]``.
    seed : int
        Seed of ``numpy.random.default_rng``.

    Returns
    -------
    SearchResult
        Every sample; non-stabilising gains have S = 0 and ``feasible`` False.
    """
    if n_samples < 0:
        raise ValueError(f'n_samples must be >= 0, got {n_samples}')
    if not radius > 0:
        raise ValueError(f'radius must be positive, got {radius}')
    t0 = time.perf_counter()
    c = np.zeros((2, 2)) if center is None else as_gain(center)
    rng = np.random.default_rng(seed)
    draws = c + rng.uniform(-radius, radius, size=(n_samples, 2, 2))
    if include_zero:
        draws = np.concatenate([c[None], draws])
    bar = Progress(len(draws), 'Monte Carlo over K', enabled=progress)
    rec = _Recorder(score_fn, params, ts, None, None, bar)
    for k in draws:
        rec.evaluate(k)
    bar.close()
    return rec.result('monte_carlo', seed, t0, {'radius': radius, 'center': c.tolist(),
                                                 'n_samples': n_samples})


def optimise(score_fn: ScoreFunction, params: PlantParams, *, zeta_min: float | None = None,
             settling_max: float | None = None, bounds: float = 1.0, x0=None, seed: int = 0,
             maxiter: int = 40, popsize: int = 10, ts: float = 1e-3,
             progress: bool = True) -> SearchResult:
    """Maximise S(K) subject to the sampled loop's performance (differential evolution).

    ``max S(K)  s.t.  zeta(K) >= zeta_min,  t_settle(K) <= settling_max,  |k_ij| <= bounds``

    The constraints enter as a penalty larger than any S difference, so the
    optimiser's best point is feasible whenever a feasible point was seen.
    S is piecewise constant (a fraction of grid points), hence DE without
    gradient polishing.

    Parameters
    ----------
    x0 : array_like (2, 2), optional
        A gain put into the initial population: the result is then at least as
        good as ``x0`` when ``x0`` meets the requirement (DE's selection is
        greedy).
    seed : int
        scipy's ``seed``: the run is reproducible.
    maxiter, popsize : int
        scipy's parameters (population = popsize * 4 gains per generation).

    Returns
    -------
    SearchResult
        Every evaluated gain (for the Pareto front), ``best_*`` the optimum.
    """
    if zeta_min is not None and not -1.0 <= zeta_min <= 1.0:
        raise ValueError(f'zeta_min must be in [-1, 1], got {zeta_min}')
    if settling_max is not None and not settling_max > 0:
        raise ValueError(f'settling_max must be positive (s), got {settling_max}')
    if not bounds > 0:
        raise ValueError(f'bounds must be positive, got {bounds}')
    t0 = time.perf_counter()
    total = (maxiter + 1) * popsize * 4
    bar = Progress(total, 'DE over K', enabled=progress)
    rec = _Recorder(score_fn, params, ts, zeta_min, settling_max, bar)

    def objective(v):
        k = np.asarray(v, dtype=float).reshape(2, 2)
        s, perf, ok = rec.evaluate(k, score_infeasible=False)
        if ok:
            return -s
        pen = 2.0
        if not perf.stable:
            return pen + 1.0 + perf.spectral_radius
        if zeta_min is not None:
            pen += max(0.0, zeta_min - perf.damping_ratio)
        if settling_max is not None and perf.settling_time_s > settling_max:
            pen += min(perf.settling_time_s / settling_max - 1.0, 10.0)
        return pen

    init = 'latinhypercube'
    if x0 is not None:
        k0 = as_gain(x0).ravel()
        if np.any(np.abs(k0) > bounds):
            raise ValueError(f'x0 {k0.tolist()} outside the bounds +/-{bounds}')
        # DE's own Latin hypercube population with x0 as its first member.
        rng = np.random.default_rng(seed)
        n = popsize * 4
        lhs = (rng.permuted(np.tile(np.arange(n), (4, 1)), axis=1).T
               + rng.uniform(size=(n, 4))) / n
        init = -bounds + 2 * bounds * lhs
        init[0] = k0
    res = differential_evolution(objective, [(-bounds, bounds)] * 4, seed=seed,
                                 maxiter=maxiter, popsize=popsize, init=init, tol=0.0,
                                 polish=False, updating='immediate', workers=1)
    bar.close()
    return rec.result('differential_evolution', seed, t0,
                      {'bounds': bounds, 'maxiter': maxiter, 'popsize': popsize,
                       'nfev': int(res.nfev), 'message': str(res.message)})


def pareto_front(scores, settling_s) -> np.ndarray:
    """Indices of the non-dominated points (maximise S, minimise settling time).

    Point i is dominated if some j has ``S_j >= S_i`` and ``t_j <= t_i`` with one
    strict. Non-finite settling times are excluded. Returned sorted by
    settling time.
    """
    s = np.asarray(scores, dtype=float)
    t = np.asarray(settling_s, dtype=float)
    ok = np.isfinite(t) & np.isfinite(s)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx
    order = idx[np.lexsort((-s[idx], t[idx]))]   # by t ascending, then S descending
    front = []
    best = -np.inf
    for i in order:
        if s[i] > best:
            front.append(i)
            best = s[i]
    return np.array(front, dtype=int)


def pareto_sweep(score_fn: ScoreFunction, params: PlantParams, settling_caps, *,
                 zeta_min: float | None = None, bounds: float = 1.0, seed: int = 0,
                 maxiter: int = 40, popsize: int = 10, ts: float = 1e-3, x0=None,
                 progress: bool = True) -> tuple[list[SearchResult], dict]:
    """Run :func:`optimise` for each settling-time cap; pool all evaluations.

    Returns
    -------
    runs : list of SearchResult
        One per cap (seed ``seed + i``).
    front : dict
        ``gains`` (m, 2, 2), ``scores``, ``settling_s``, ``damping`` (m,) of the
        pooled non-dominated stable gains, sorted by settling time.
    """
    runs = []
    for i, cap in enumerate(settling_caps):
        if progress:
            print(f'Pareto sweep {i + 1}/{len(settling_caps)}: settling <= {cap * 1e3:.1f} ms',
                  file=sys.stderr, flush=True)
        runs.append(optimise(score_fn, params, zeta_min=zeta_min, settling_max=cap,
                             bounds=bounds, x0=x0, seed=seed + i, maxiter=maxiter,
                             popsize=popsize, ts=ts, progress=progress))
    gains = np.concatenate([r.gains for r in runs])
    scores = np.concatenate([r.scores for r in runs])
    settle = np.concatenate([r.settling_s for r in runs])
    damp = np.concatenate([r.damping for r in runs])
    stable = np.isfinite(settle)
    # Only scored (stable, requirement-meeting in its own run) points enter the front.
    scored = np.concatenate([r.feasible for r in runs]) & stable
    idx = np.flatnonzero(scored)
    f = idx[pareto_front(scores[idx], settle[idx])] if len(idx) else idx
    return runs, {'gains': gains[f], 'scores': scores[f], 'settling_s': settle[f],
                  'damping': damp[f]}
