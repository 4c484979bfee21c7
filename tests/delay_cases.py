"""The cases the delay tests share (``tests/unit/test_certificate_delay.py``,
``tests/unit/test_robust_delay.py``): Table I, the shipped gain and period, the envelope of
issue 22 (110 V, 100 V/s, measured 20 steps before the switch), the paper domain, and random
gains near the shipped one that a given check accepts.
"""

from __future__ import annotations

import numpy as np

from inv_certificate import CertificateError, GridEnvelope
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

P = PlantParams()
NOM = P.as_dict()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
TS = DEFAULT_TS
ENV = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20)
DOMAIN = paper_domain()


def random_gain(seed, accepts, sigma):
    """The shipped gain (``seed`` None), else ``K0 + N(0, sigma)`` drawn again until
    ``accepts(k)`` raises no CertificateError (a gain the check can prove anything for)."""
    if seed is None:
        return K0
    rng = np.random.default_rng(seed)
    while True:
        k = K0 + rng.normal(0.0, sigma, (2, 2))
        try:
            accepts(k)
        except CertificateError:
            continue
        return k
