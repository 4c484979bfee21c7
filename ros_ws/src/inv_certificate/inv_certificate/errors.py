"""The certificate package's error type (a leaf module: every other module may import it)."""

from __future__ import annotations

__all__ = ['CertificateError']


class CertificateError(ValueError):
    """Input the certificate cannot decide on (bad shape, non-finite, unknown
    mode or solver, bad ts, a gain that does not stabilise the loop)."""
