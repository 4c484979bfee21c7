"""Proofs of a plan computed ahead of time, and the O(1) check that one covers a switch.

The exact re-verification of a long plan costs several control periods, so it is done
*ahead of time* (docs/plans.md "Execution in real time"): the remaining plan is proved
from the state predicted at a future switch (exact: the error dynamics do not depend on
V_G) within a box (``x0_box``): an :class:`Anchor`. At that switch, and at every later one
of the same schedule, the measured state (with the noise box around it) need only map
back, through the inverse closed loop, into that box (:func:`anchor_accepts`); then the
anchor's proof covers the remaining plan. Everything here is a pure function of a
:class:`~inv_control.loop_model.LoopModel` and the job; the store of jobs and anchors is
:class:`inv_control.plan_runner.PlanRunner`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_core import closed_loop_matrix
from inv_certificate import CertificateError, GridEnvelope, plan_certificate

from inv_control.loop_model import LoopModel

__all__ = ['AnchorJob', 'Anchor', 'MIN_SWITCH_TOLERANCE', 'BOX_SHRINK', 'rebase',
           'anchor_boxes', 'compute_anchor', 'anchor_accepts', 'fast_words']

#: The smallest switch tolerance tried (W, var) when the configured one does not verify (a
#: plan with almost no margin): still far above the rounding between the plant and the
#: prediction (~1e-10 W for the demo's plans).
MIN_SWITCH_TOLERANCE = 1e-6
#: Relative safety factor on the box membership test (the inverse powers carry rounding).
BOX_SHRINK = 1.0 - 1e-6


@dataclass(frozen=True)
class AnchorJob:
    """A proof to compute ahead of time: the plan of ``order`` from its segment ``index`` on,
    starting at absolute step ``step`` from the predicted state ``x_pred`` (W, var).

    ``vg``/``vg_step``: the V_G measurement (V) and its step the envelope is centred on
    (the envelope of the anchor widens from there); ``key``: the model's
    :meth:`~inv_control.loop_model.LoopModel.key` when the job was made.
    """

    order: object
    index: int
    step: int
    x_pred: tuple
    vg: float
    vg_step: int
    key: tuple


@dataclass(frozen=True)
class Anchor:
    """A verified proof of a plan's remaining segments from a box, for the fast switch check.

    order, index, step : as the :class:`AnchorJob`
    starts : plan steps of the anchored segments, relative to the anchor (first 0)
    switch_pred : (n, 2) predicted state at each anchored switch (W, var)
    inv_pow : (n, 2, 2) ``M^-(starts[i])`` (the inverse closed loop over each offset)
    box : (dP, dQ) half widths (W, var) of the proof's ``x0_box`` around ``switch_pred[0]``
    key : as the job (must equal the model's at the switch)
    cert : the anchor's PlanCertificate (verified)
    """

    order: object
    index: int
    step: int
    starts: tuple
    switch_pred: np.ndarray
    inv_pow: np.ndarray
    box: tuple
    key: tuple
    cert: object


def rebase(segments, j: int) -> tuple:
    """``segments[j:]`` shifted to start at step 0."""
    s0 = segments[j][0]
    return tuple((int(s) - s0, (float(v[0]), float(v[1]))) for s, v in segments[j:])


def anchor_boxes(model: LoopModel, switch_tolerance) -> list:
    """``x0_box`` candidates (W, var) of an anchor: the switch tolerance plus the P/Q noise
    bound; then :data:`MIN_SWITCH_TOLERANCE` plus the noise bound if that is smaller."""
    out = []
    for tol in (switch_tolerance, (MIN_SWITCH_TOLERANCE, MIN_SWITCH_TOLERANCE)):
        box = (min(float(tol[0]), float(switch_tolerance[0])) + float(model.noise.p),
               min(float(tol[1]), float(switch_tolerance[1])) + float(model.noise.q))
        if box not in out:
            out.append(box)
    return out


def compute_anchor(model: LoopModel, switch_tolerance, job: AnchorJob):
    """The :class:`Anchor` of ``job`` (``plan_certificate`` over the box), or ``(None, why)``.

    Returns ``(anchor, '')`` when the proof verifies. This is the expensive part
    (milliseconds): call it off the measurement path.
    """
    if job.key != model.key():
        return None, 'the controller\'s gain, period, plant or assumptions changed'
    segs = rebase(job.order.segments, job.index)
    kw = {}
    if not model.noise.is_zero:
        kw['noise'] = model.noise
    if not math.isinf(model.grid_rate):
        if not math.isfinite(job.vg) or job.step < job.vg_step:
            return None, 'no V_G measurement to centre the envelope on'
        kw['envelope'] = GridEnvelope(float(job.vg), model.grid_rate,
                                      int(job.step - job.vg_step),
                                      model.grid_error + model.noise.vg)
    cert = None
    for box in anchor_boxes(model, switch_tolerance):   # the configured box; a tight plan:
        try:                                            # a minimal one
            cert = plan_certificate(model.params, segs, job.x_pred, model.gain, model.ts,
                                    x0_box=box, **kw, **model.model_kw())
        except CertificateError as exc:
            return None, f'the plan cannot be verified over the box: {exc}'
        if cert.verified:
            break
    if cert is None or not cert.verified:
        return None, cert.reason if cert is not None else 'no box to prove the plan from'
    m = closed_loop_matrix(model.params, model.gain, model.ts)
    if abs(np.linalg.det(m)) < 1e-12:
        return None, 'the closed loop M is singular: no inverse map'
    minv = np.linalg.inv(m)
    starts = tuple(int(s) for s, _ in segs)
    inv_pow = np.empty((len(starts), 2, 2))
    p = np.eye(2)
    at = 0
    for i, s in enumerate(starts):
        while at < s:
            p = minv @ p
            at += 1
        inv_pow[i] = p
    sw = np.array(cert.switch_states, dtype=float).reshape(-1, 2)
    return Anchor(job.order, int(job.index), int(job.step), starts, sw, inv_pow, box, job.key,
                  cert), ''


def anchor_accepts(anchor: Anchor, i: int, x, noise_pq=(0.0, 0.0)) -> tuple:
    """``(ok, used)``: does the measured state ``x`` at the anchor's switch ``i`` lie in its proof?

    Every true state within ``noise_pq`` (W, var) of ``x`` must map back through
    ``M^-(starts[i])`` into the anchor's box around its predicted start: then the
    true state at this switch is the state the anchored schedule reaches from a
    start inside the box (x_{k+1} - x'_{k+1} = M (x_k - x'_k) under the same
    references), and the anchor's proof covers every step, the tail and every hold
    from here. Checked on the four corners (the map is linear, the box convex).
    ``used``: the largest fraction of the box used (for re-anchoring).
    """
    d0 = float(x[0]) - float(anchor.switch_pred[i, 0])
    d1 = float(x[1]) - float(anchor.switch_pred[i, 1])
    if not (math.isfinite(d0) and math.isfinite(d1)):
        return False, math.inf
    a, b, c, d = (float(v) for v in anchor.inv_pow[i].ravel())
    bp, bq = anchor.box[0] * BOX_SHRINK, anchor.box[1] * BOX_SHRINK
    np_, nq = float(noise_pq[0]), float(noise_pq[1])
    used = 0.0
    ok = True
    for sp in (-1.0, 1.0):
        for sq in (-1.0, 1.0):
            e0 = a * (d0 + sp * np_) + b * (d1 + sq * nq)
            e1 = c * (d0 + sp * np_) + d * (d1 + sq * nq)
            if not (abs(e0) <= bp and abs(e1) <= bq):
                ok = False
            used = max(used, abs(e0) / bp if bp > 0 else (0.0 if e0 == 0 else math.inf),
                       abs(e1) / bq if bq > 0 else (0.0 if e1 == 0 else math.inf))
    return ok, used


def fast_words(anchor: Anchor) -> str:
    """How a fast-path switch was proved (for the ack's reason)."""
    return (f'pre-verified ahead of time from the state predicted at step {anchor.step} '
            f'within +-({anchor.box[0]:g} W, {anchor.box[1]:g} var); measured state inside')
