"""Re-certification of the recorded admission decisions (ROS-free, over decoded data).

:func:`recertify`: every recorded admission decision (``/inverter/decisions``) run
through :func:`inv_certificate.certificate.certify` again (a plan's through
``plan_certificate``), with the certificate's own x0, x_ref, gain, period, plant
parameters and mode, under the assumptions and the model it states
(:func:`proved_under`: grid envelope, noise, x0 box, decision margin, and the plant box
and computation delay it proved, recorded in the Certificate message); the decision and
the worst-case U range must agree (1e-6 V), and the certificate must be for the setpoint
that was requested. The audit of the whole run is :mod:`inv_bag.audit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from inv_certificate.certificate import CertificateError, certify
from inv_certificate.envelope import assumptions_of
from inv_certificate.plan import plan_certificate
from inv_certificate.uncertainty import PlantUncertainty

__all__ = ['RecertifyItem', 'RecertifyReport', 'recertify', 'proved_under']

#: Modes whose admission is applied by the suite (see inv_admission.admission.SOUND_MODES).
_SOUND = ('sampled',)


def proved_under(cert) -> dict:
    """The keyword arguments that re-prove ``cert`` as it was decided: its assumptions
    (:func:`inv_certificate.envelope.assumptions_of`) and the model it proved, ``uncertainty``
    (a :class:`PlantUncertainty` of its recorded box) and ``delay``, when not the nominal
    plant without delay (a certificate recorded before these fields is nominal)."""
    out = assumptions_of(cert)
    box = getattr(cert, 'uncertainty', None)
    if box:
        out['uncertainty'] = PlantUncertainty(*box)
    delay = int(getattr(cert, 'delay', 0) or 0)
    if delay:
        out['delay'] = delay
    return out


def _same(a, b, tol: float) -> bool:
    a, b = float(a), float(b)
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= tol


@dataclass(frozen=True)
class RecertifyItem:
    """One recorded decision and its re-certification."""

    seq: int
    request: tuple            # (P_ref, Q_ref) requested
    mode: str
    cert_id: str
    recorded_admitted: bool
    recorded_range: tuple     # (u_min_worst, u_max_worst), V
    admitted: bool | None     # re-certification (None: it raised)
    u_range: tuple | None
    problems: tuple           # sentences; empty = match

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class RecertifyReport:
    items: list = field(default_factory=list)
    refused: list = field(default_factory=list)     # (seq, request, error): no certificate
    tol: float = 1e-6

    @property
    def mismatches(self) -> list:
        return [i for i in self.items if not i.ok]

    @property
    def ok(self) -> bool:
        return not self.mismatches

    def lines(self) -> list[str]:
        out = [f'recertify: {len(self.items)} certified decisions re-run, '
               f'{len(self.mismatches)} mismatches (tolerance {self.tol:g} V); '
               f'{len(self.refused)} refused requests carry no certificate']
        for i in self.items:
            rec = f'[{i.recorded_range[0]:.6f}, {i.recorded_range[1]:.6f}]'
            new = '-' if i.u_range is None else f'[{i.u_range[0]:.6f}, {i.u_range[1]:.6f}]'
            word = {True: 'admitted', False: 'rejected', None: 'error'}
            out.append(f'  #{i.seq:<4d} [{i.request[0]:9.2f}, {i.request[1]:9.2f}] {i.mode:10s} '
                       f'recorded {word[i.recorded_admitted]:8s} {rec}  re-run '
                       f'{word[i.admitted]:8s} {new}  {"OK" if i.ok else "MISMATCH"}')
            for p in i.problems:
                out.append(f'          {p}')
        for seq, req, err in self.refused:
            out.append(f'  #{seq:<4d} [{req[0]:9.2f}, {req[1]:9.2f}] refused: {err}')
        out.append(f'recertify: {"PASSED" if self.ok else "FAILED"}')
        return out

    def __str__(self) -> str:
        return '\n'.join(self.lines())


def recertify(decisions, *, tol: float = 1e-6) -> RecertifyReport:
    """Re-run every recorded decision's certificate (see the module docstring).

    Parameters
    ----------
    decisions : list of dict
        ``RunData.decisions`` (each with ``certificate``, an inv_certificate.Certificate).
    tol : float
        Tolerance on the worst-case U bounds, V.
    """

    rep = RecertifyReport(tol=tol)
    for d in decisions:
        req = (float(d['p']), float(d['q']))
        c = d.get('certificate')
        if d.get('refused') or not c:
            rep.refused.append((int(d['seq']), req, d.get('error', '')))
            continue
        problems = []
        rec_adm = bool(c.admitted)
        rec_rng = (float(c.u_min_worst), float(c.u_max_worst))
        if bool(d.get('admitted')) != rec_adm:
            problems.append(f'the decision says admitted={bool(d.get("admitted"))} but its '
                            f'certificate says {rec_adm}')
        x_ref = list(c.x_ref) if len(c.x_ref) == 2 else [math.nan, math.nan]
        if not all(_same(a, b, 1e-9 * max(1.0, abs(b))) for a, b in zip(x_ref, req)):
            problems.append(f'the certificate is for setpoint {list(x_ref)}, the request was '
                            f'{list(req)}')
        if d.get('scheduled') and not (rec_adm and c.mode in _SOUND and not d.get('dry_run')):
            problems.append('scheduled although its certificate is no admission proof '
                            f'(admitted={rec_adm}, mode={c.mode!r}, '
                            f'dry_run={d.get("dry_run")})')
        adm, rng = None, None
        segs = tuple(d.get('segments') or ())
        try:
            if d.get('plan_status') == 'planned' and segs:
                # a plan's certificate is re-checked as a plan: trajectory, tail and holds
                cert = plan_certificate(c.params, segs, c.x0, c.gain, float(c.ts),
                                        **proved_under(c))
                if tuple(segs[-1][1]) != tuple(x_ref):
                    problems.append(f'the plan ends at {list(segs[-1][1])}, its certificate is '
                                    f'for {list(x_ref)}')
                adm = bool(cert.verified)
            else:
                cert = certify(c.params, x_ref, c.x0, c.gain, ts=float(c.ts), mode=c.mode,
                               **proved_under(c))   # its assumptions and its plant model
                adm = bool(cert.admitted)
            rng = (float(cert.u_min_worst), float(cert.u_max_worst))
        except (CertificateError, ValueError, KeyError, TypeError) as exc:
            problems.append(f're-certification failed: {exc}')
        if adm is not None:
            if adm != rec_adm:
                problems.append(f'decision differs: recorded {"admitted" if rec_adm else "rejected"}, '
                                f're-certified {"admitted" if adm else "rejected"}')
            for name, a, b in (('u_min_worst', rec_rng[0], rng[0]),
                               ('u_max_worst', rec_rng[1], rng[1])):
                if not _same(a, b, tol):
                    problems.append(f'{name} differs: recorded {a:.9f} V, re-certified {b:.9f} V '
                                    f'(|diff| {abs(a - b):.3g} V > {tol:g} V)')
        rep.items.append(RecertifyItem(int(d['seq']), req, str(c.mode),
                                       str(d.get('cert_id', '')), rec_adm, rec_rng, adm, rng,
                                       tuple(problems)))
    return rep
