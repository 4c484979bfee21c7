"""A dispatch that respects the feeder (ROS-free): the certified split, cut by the network.

:func:`network_cut` takes the fleet's :class:`inv_fleet.dispatch.Dispatch` of a request and
the feeder's network (:class:`inv_feeder.network.FeederNetwork`): if the network check of
its shares passes (:func:`inv_feeder.check.check_dispatch`: every bus, line and transformer
within its limit for every load factor of the profile's range), the dispatch is returned
with the check in its reason; otherwise :func:`inv_feeder.check.feeder_dispatch` bisects on
the segment from the fleet's current total for the largest total whose split is certified
and passes, and the answer is that total's dispatch, not achievable, naming the binding bus,
line or transformer.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from inv_feeder.check import check_dispatch, feeder_dispatch
from inv_fleet.dispatch import Dispatch, dispatch

__all__ = ['network_cut']


def network_cut(fn, model, x0s, d: Dispatch, **dispatch_kw) -> Dispatch:
    """``d`` if its shares keep every limit of the feeder ``fn``, else the largest total
    toward the request that is certified and keeps them (``dispatch_kw``: passed to
    :func:`inv_fleet.dispatch.dispatch` for the bisection's trials).

    Raises ``inv_feeder.FeederError`` for shares the network cannot check (wrong count).
    """
    if d.shares is None:
        return d
    chk = check_dispatch(fn, d.shares)
    if chk.ok:
        return replace(d, reason=f'{d.reason}; {chk.reason}')
    x0s = np.asarray(x0s, dtype=float)
    seen = {}

    def certified(total):
        key = (float(total[0]), float(total[1]))
        if key not in seen:
            seen[key] = dispatch(model, x0s, total, bound=False, **dispatch_kw)
        dd = seen[key]
        return dd.shares, dd.total, dd.reason

    current = x0s.sum(axis=0)
    fd = feeder_dispatch(fn, certified, d.requested, current)
    reason = f'network refuses the certified split ({chk.reason}); {fd.reason}'
    if fd.shares is None:
        return replace(d, achievable=False, alpha=0.0, shares=None, certificates=(),
                       total=d.current, reason=reason, min_margin=float('nan'))
    best = next(dd for dd in seen.values() if dd.shares is not None
                and np.array_equal(dd.shares, fd.shares))
    return replace(best, achievable=False, alpha=float(fd.alpha), requested=d.requested,
                   reason=reason, compute_time_s=d.compute_time_s + fd.compute_time_s)
