"""A compact text plot of a predicted U envelope against the limits (for the operator CLI)."""

from __future__ import annotations

import math

import numpy as np

from inv_certificate.trajectory import voltage_envelope
from inv_core import PlantParams
from inv_ros.conversions import params_from_msg

__all__ = ['text_plot', 'certificate_plot']


def text_plot(env, *, width: int = 64, height: int = 11, title: str = '') -> str:
    """Rows of text: U (V) against time (ms), the band ``#`` between the per-step worst-case
    extremes, the limits as ``=`` rows (``!`` where the band crosses one).

    Each column covers a span of steps and shows the extremes over it, so a one-step
    spike is never lost by the scaling. The y range covers the limits and the band.

    Parameters
    ----------
    env : inv_certificate.trajectory.Envelope
    width, height : int
        Plot columns (time bins) and rows (U bins), >= 8 and >= 5.
    """
    width = max(8, int(width))
    height = max(5, int(height))
    n = len(env.u_lo)
    if n == 0:
        return '(empty envelope)'
    y_lo = min(env.u_min, float(np.min(env.u_lo)))
    y_hi = max(env.u_max, float(np.max(env.u_hi)))
    pad = 0.04 * (y_hi - y_lo) or 0.5
    y_lo, y_hi = y_lo - pad, y_hi + pad
    cols = min(width, n)
    edges = np.linspace(0, n, cols + 1).astype(int)
    col_lo = np.array([env.u_lo[a:b].min() for a, b in zip(edges[:-1], edges[1:])])
    col_hi = np.array([env.u_hi[a:b].max() for a, b in zip(edges[:-1], edges[1:])])

    def row(u):
        return int(round((y_hi - u) / (y_hi - y_lo) * (height - 1)))

    grid = [[' '] * cols for _ in range(height)]
    r_max, r_min = row(env.u_max), row(env.u_min)
    for c in range(cols):
        top, bot = row(col_hi[c]), row(col_lo[c])
        for r in range(top, bot + 1):
            grid[r][c] = '#'
        for r_lim, crossed in ((r_max, col_hi[c] > env.u_max), (r_min, col_lo[c] < env.u_min)):
            grid[r_lim][c] = '!' if crossed else ('#' if grid[r_lim][c] == '#' else '=')
    labels = {r_max: f'{env.u_max:7.2f} V max', r_min: f'{env.u_min:7.2f} V min'}
    lines = []
    if title:
        lines.append(title)
    for r in range(height):
        u = y_hi - r * (y_hi - y_lo) / (height - 1)
        lab = labels.get(r, '')
        lines.append(f'{u:8.2f} |{"".join(grid[r])}| {lab}')
    t_end = float(env.t[-1]) * 1e3 if n > 1 else 0.0
    lines.append(f'{"":8} +{"-" * cols}+')
    lines.append(f'{"":10}{"0 ms":<{max(cols - 9, 1)}}{t_end:6.1f} ms   (t from the first command)')
    i_hi = int(np.argmax(env.u_hi))
    i_lo = int(np.argmin(env.u_lo))
    m = env.margin
    lines.append(f'  worst case over every V_G: U in [{env.u_lo[i_lo]:.3f}, {env.u_hi[i_hi]:.3f}] V '
                 f'(lowest at {env.t[i_lo] * 1e3:.1f} ms, highest at {env.t[i_hi] * 1e3:.1f} ms); '
                 f'steady state [{env.steady_lo:.3f}, {env.steady_hi:.3f}] V; '
                 f'margin {m:+.3f} V' + ('' if math.isfinite(m) and m >= 0 else '  LIMIT CROSSED'))
    return '\n'.join(lines)


def certificate_plot(cert, *, segments=None, width: int = 64, height: int = 11) -> str:
    """The text plot of the predicted worst-case U envelope of an admitted trajectory.

    ``cert``: an ``inv_certificate.Certificate`` or an ``inv_interfaces/Certificate``
    message (``params``, ``x0``, ``x_ref``, ``gain``, ``ts``). ``segments``: a plan's
    ``[(start_step, [P, Q]), ...]`` (default: the one setpoint ``x_ref`` from step 0).
    Never raises on bad certificate values: the reason replaces the plot.
    """
    params = cert.params
    if not isinstance(params, PlantParams):
        params = params_from_msg(params)
    x_ref = (float(cert.x_ref[0]), float(cert.x_ref[1]))
    segs = segments if segments is not None else [(0, x_ref)]
    try:
        env = voltage_envelope(params, segs, tuple(float(v) for v in cert.x0),
                               np.reshape(np.asarray(cert.gain, dtype=float), (2, 2)),
                               ts=float(cert.ts))
    except ValueError as exc:
        return f'(no envelope plot: {exc})'
    what = (f'setpoint [{x_ref[0]:g} W, {x_ref[1]:g} var]' if segments is None
            else f'plan of {len(segs)} segments')
    return text_plot(env, width=width, height=height,
                     title=f'predicted worst-case U (V) over every V_G, {what}, from x0 = '
                           f'[{float(cert.x0[0]):.1f}, {float(cert.x0[1]):.1f}]:')
