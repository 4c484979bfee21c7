"""The paper's setpoint domain (Section IV): the grid other tools share."""

from __future__ import annotations

import numpy as np

__all__ = ['paper_domain']


def paper_domain(*, p_range=(0.0, 8000.0, 161), q_range=(-2500.0, 200.0, 109),
                 power_factor_min: float = 0.95) -> np.ndarray:
    """Setpoints of the paper's achievable-set study.

    P on ``linspace(*p_range)`` (W), Q on ``linspace(*q_range)`` (var), kept
    where the power factor ``P / sqrt(P^2 + Q^2)`` is at least
    ``power_factor_min`` (the origin, whose power factor is undefined, is
    dropped). With the defaults: 9755 points.

    Returns
    -------
    ndarray, shape (N, 2)
        Rows [P, Q], P-major order.
    """
    p = np.linspace(*p_range[:2], int(p_range[2]))
    q = np.linspace(*q_range[:2], int(q_range[2]))
    pp, qq = np.meshgrid(p, q, indexing='ij')
    s = np.hypot(pp, qq)
    keep = (s > 0.0) & (pp >= power_factor_min * s)
    return np.column_stack([pp[keep], qq[keep]])
