"""Predicted worst-case U of a trajectory for the view and the operator CLI (ROS-free).

The computation is the certificate package's (:func:`inv_certificate.trajectory.voltage_envelope`:
the one model and the one closed form); this module keeps the view's argument order and its
``ValueError`` for bad input.
"""

from __future__ import annotations

from inv_certificate.certificate import CertificateError
from inv_certificate.trajectory import Envelope, voltage_envelope

__all__ = ['Envelope', 'predicted_envelope', 'envelope_from_certificate']


def predicted_envelope(params, x0, segments, gain, ts: float, *, steps: int | None = None,
                       settle_v: float = 1e-4, max_steps: int = 20000) -> Envelope:
    """Worst-case U at every command step of the trajectory from ``x0``.

    See :func:`inv_certificate.trajectory.voltage_envelope`; raises ValueError (bad segments,
    a non-finite x0, or a gain that does not stabilise the loop).
    """
    try:
        segs = [(s, tuple(ref)) for s, ref in segments]
    except (TypeError, ValueError, IndexError):
        raise ValueError(f'a segment is (start_step, [P_ref, Q_ref]), got {segments!r}') from None
    try:
        return voltage_envelope(params, segs, x0, gain, ts=ts, steps=steps, settle_v=settle_v,
                                max_steps=max_steps)
    except CertificateError as exc:
        raise ValueError(str(exc)) from None


def envelope_from_certificate(cert, *, steps: int | None = None) -> Envelope:
    """The envelope of the trajectory a certificate admits (one segment from its x0).

    ``cert`` is an ``inv_certificate.Certificate`` (attributes ``params``, ``x0``,
    ``x_ref``, ``gain``, ``ts``).
    """
    return predicted_envelope(cert.params, cert.x0, [(0, cert.x_ref)], cert.gain, cert.ts,
                              steps=steps)
