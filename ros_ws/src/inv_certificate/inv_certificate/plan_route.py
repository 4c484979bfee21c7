"""The route of a plan through the steady-admissible set (ROS-free).

:func:`route` (``_route``) gives a polyline from the reference in force to the target: the
straight line when it keeps the steady margin :data:`~inv_certificate.plan_proof.ADMIT_MARGIN`
at its sample points, else the shortest path on a cached 8-connected graph of
steady-admissible grid points with margin (:class:`_Graph`, built once per
``PlantParams``: :func:`warm_up`), shortened by line of sight. Only a guide for the
reference governor of :mod:`inv_certificate.plan`: nothing here is a proof.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from inv_core import PlantParams, feedforward_offset

from inv_certificate.inputs import _check_params
from inv_certificate.plan_proof import ADMIT_MARGIN, steady_margin

__all__ = ['warm_up']


class _Graph:
    """Steady-admissible grid points with margin, 8-connected, all-pairs shortest paths."""

    def __init__(self, params: PlantParams):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import shortest_path
        self.params = params
        # bounding box of the steady set: w = F v lies in the disk |w + [d_min, 0]| <=
        # u_max vg_min; map the disk's box corners to v and scan
        f = feedforward_offset(params, np.eye(2)).T
        finv = np.linalg.inv(f)
        rad = params.u_max * params.vg_min
        c = np.array([-params.d_min, 0.0])
        corners = np.array([[c[0] - rad, -rad], [c[0] - rad, rad], [c[0] + rad, -rad],
                            [c[0] + rad, rad]]) @ finv.T
        lo, hi = corners.min(0), corners.max(0)
        pts, m, _ = self._scan_box(lo, hi, 400)
        ok = m > 0
        if not np.any(ok):
            self.nodes = np.zeros((0, 2))
            self.margin = np.zeros(0)
            self.pred = np.zeros((0, 0), dtype=np.int32)
            self.dist = np.zeros((0, 0))
            self.max_margin = 0.0
            return
        span = pts[ok].max(0) - pts[ok].min(0)
        pad = 0.02 * span + 1e-9
        lo, hi = pts[ok].min(0) - pad, pts[ok].max(0) + pad
        pts, m, shape = self._scan_box(lo, hi, 200)
        self.max_margin = float(m.max())
        self.node_margin = min(0.3, 0.25 * self.max_margin)
        okg = (m >= self.node_margin).reshape(shape)
        idx = -np.ones(shape, dtype=np.int64)
        idx[okg] = np.arange(int(okg.sum()))
        self.nodes = pts.reshape(shape + (2,))[okg]
        self.margin = m.reshape(shape)[okg]
        rows, cols, wts = [], [], []
        n0, n1 = shape
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = idx[0:n0 - di, max(0, -dj):n1 - max(0, dj)]
            b = idx[di:n0, max(0, dj):n1 - max(0, -dj)]
            sel = (a >= 0) & (b >= 0)
            aa, bb = a[sel], b[sel]
            mid = 0.5 * (self.nodes[aa] + self.nodes[bb])
            good = steady_margin(params, mid) >= 0.5 * self.node_margin
            aa, bb = aa[good], bb[good]
            rows.append(aa)
            cols.append(bb)
            wts.append(np.hypot(*(self.nodes[aa] - self.nodes[bb]).T))
        nn = len(self.nodes)
        g = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nn, nn)).tocsr()
        self.dist, pred = shortest_path(g, directed=False, return_predecessors=True)
        self.pred = pred.astype(np.int32)

    def _scan_box(self, lo, hi, n):
        p = np.linspace(lo[0], hi[0], n)
        q = np.linspace(lo[1], hi[1], n)
        pp, qq = np.meshgrid(p, q, indexing='ij')
        pts = np.column_stack([pp.ravel(), qq.ravel()])
        return pts, steady_margin(self.params, pts), pp.shape

    def path(self, i, j):
        out = [j]
        while out[-1] != i:
            nxt = int(self.pred[i, out[-1]])
            if nxt < 0:
                return None
            out.append(nxt)
        return self.nodes[out[::-1]]


_GRAPHS: OrderedDict = OrderedDict()


def _graph(params) -> _Graph:
    g = _GRAPHS.get(params)
    if g is None:
        g = _Graph(params)
        _GRAPHS[params] = g
        if len(_GRAPHS) > 4:
            _GRAPHS.popitem(last=False)
    else:
        _GRAPHS.move_to_end(params)
    return g


def warm_up(params: PlantParams) -> None:
    """Build the cached route graph of ``params`` now (about 0.1-0.3 s once)."""
    _check_params(params)
    _graph(params)


_LOS_SAMPLES = 48


def _visible(params, a, bs, need):
    """Bool (N,): segment a -> b_i keeps steady margin >= need at sample points."""
    t = np.linspace(0.0, 1.0, _LOS_SAMPLES)[None, :, None]
    pts = a[None, None, :] + t * (bs[:, None, :] - a[None, None, :])
    return np.all(steady_margin(params, pts.reshape(-1, 2)).reshape(len(bs), -1) >= need, axis=1)


def _route(params, a, b):
    """Polyline (m, 2) from reference a to target b through the steady set, or None."""
    need = ADMIT_MARGIN
    if _visible(params, a, b[None, :], need)[0]:
        return np.array([a, b])
    g = _graph(params)
    if len(g.nodes) == 0:
        return None
    kk = min(24, len(g.nodes))
    da = np.hypot(*(g.nodes - a).T)
    db = np.hypot(*(g.nodes - b).T)
    ia = np.argpartition(da, kk - 1)[:kk]
    ib = np.argpartition(db, kk - 1)[:kk]
    ia = ia[_visible(params, a, g.nodes[ia], need)]
    ib = ib[_visible(params, b, g.nodes[ib], need)]
    if len(ia) == 0 or len(ib) == 0:
        return None
    cost = da[ia][:, None] + g.dist[np.ix_(ia, ib)] + db[ib][None, :]
    flat = int(np.argmin(cost))
    if not np.isfinite(cost.flat[flat]):
        return None
    i, j = ia[flat // len(ib)], ib[flat % len(ib)]
    mid = g.path(int(i), int(j))
    if mid is None:
        return None
    pts = np.vstack([a[None, :], mid, b[None, :]])
    # shorten by line of sight (greedy: farthest visible vertex), margin kept as on the graph
    out = [pts[0]]
    cur = 0
    while cur < len(pts) - 1:
        rest = pts[cur + 1:]
        need_i = np.full(len(rest), 0.5 * g.node_margin)
        if cur == 0:
            need_i[:] = need
        need_i[-1] = need
        vis = np.array([_visible(params, pts[cur], rest[j:j + 1], need_i[j])[0]
                        for j in range(len(rest))]) if len(rest) <= 3 else \
            _visible_many(params, pts[cur], rest, need_i)
        far = int(np.flatnonzero(vis)[-1]) if np.any(vis) else 0
        cur = cur + 1 + far
        out.append(pts[cur])
    return np.array(out)


def _visible_many(params, a, bs, needs):
    t = np.linspace(0.0, 1.0, _LOS_SAMPLES)[None, :, None]
    pts = a[None, None, :] + t * (bs[:, None, :] - a[None, None, :])
    m = steady_margin(params, pts.reshape(-1, 2)).reshape(len(bs), -1)
    return np.all(m >= np.asarray(needs)[:, None], axis=1)
