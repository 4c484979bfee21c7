"""The loop check of ``certify`` (ROS-free): the cached loop data of a gain, refused with the
reason when the loop is unstable, its tail bound cannot be built or the walk's numerical
error bound exceeds the decision margin."""

from __future__ import annotations

from inv_certificate import _walk, _walk_error
from inv_certificate._walk import EPS
from inv_certificate.errors import CertificateError

__all__ = ['checked_loop', 'BIND_TOL']

#: An extreme within this of the steady state's (V) is bound at its step, not at the steady state.
BIND_TOL = 1e-12


def checked_loop(params, k, mode, ts, key):
    """Cached loop data; raises CertificateError if the loop is unstable."""
    kind = 'continuous' if mode in ('continuous', 'paper') else 'sampled'
    ld = _walk.loop_data(params, key, kind, ts)
    if ld.unstable:
        if kind == 'sampled':
            raise CertificateError(
                f'gain K={k.tolist()} does not stabilise the sampled loop (ts = {ts:g} s): '
                f'spectral radius of phi - gamma B K is {ld.spectral_radius:.6g} (must be < 1)')
        raise CertificateError(
            f'gain K={k.tolist()} does not stabilise the loop: the largest real part of the '
            f'eigenvalues of A - B K is {ld.max_real:+.6g} 1/s (must be < 0)')
    if not ld.stable:
        loop = 'sampled' if kind == 'sampled' else 'continuous'
        raise CertificateError(
            f'gain K={k.tolist()} stabilises the {loop} loop (spectral radius '
            f'{ld.spectral_radius:.6g}, largest real part {ld.max_real:+.6g} 1/s), but the '
            f'Lyapunov tail bound cannot be built numerically: {ld.lyapunov_problem}; refused '
            f'(the loop is too close to the stability limit or badly conditioned)')
    if kind == 'sampled':
        eb = _walk_error.error_bound(ld)
        if not eb.bound <= EPS:
            raise CertificateError(
                f'gain K={k.tolist()}: the numerical error bound of the walk for this loop is '
                f'{eb.bound:.3g} V, more than the decision margin {EPS:g} V '
                f'(docs/certificate.md, "Numerical error of the walk"); refused')
    return ld
