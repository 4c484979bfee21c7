"""inv_certificate: the achievability certificate of a power setpoint (ROS-free).

Owns the closed-form worst case of the inverter voltage over the grid voltage
(``_voltage``, one formula), the one trajectory walk of the sampled and continuous loops
(``_walk``: schedules, grid envelopes, additive offset terms), the grid envelope and
sensor-noise models (``envelope``), the uncertain plant (``uncertainty``: the box of R, L
and omega; ``robust_walk``: its proof, ``robust_noise`` its sensor noise and box around x0;
``robust``: its certificate; ``robust_delay``: the box with one period of delay), the certificate modes and their decision rule (``certificate``),
the paper's S-lemma SDPs P1/P2 (``paper_sdp``, mode ``paper``) and the paper's
setpoint domain (``domain``). It may import ``inv_core``, numpy, scipy and
cvxpy only: never rclpy, message types or another package of the suite. The
controller and the admission node both use it.
"""

from inv_certificate.certificate import (EPS, LEGACY_EPS, LOOP_MODES, MODES, Binding, Certificate,
                                         CertificateError, Witness, achievable_mask, certify,
                                         proves_running_loop, steady_state_voltage,
                                         worst_case_voltage)
from inv_certificate.envelope import GridEnvelope, SensorNoise
from inv_certificate.uncertainty import PlantUncertainty
from inv_certificate.plan import Plan, PlanCertificate, fallback_plan, plan_certificate, plan_transition

__all__ = ['EPS', 'LEGACY_EPS', 'LOOP_MODES', 'MODES', 'Binding', 'Certificate', 'CertificateError', 'Witness',
           'GridEnvelope', 'SensorNoise', 'PlantUncertainty',
           'achievable_mask', 'certify', 'proves_running_loop', 'steady_state_voltage',
           'worst_case_voltage',
           'Plan', 'PlanCertificate', 'fallback_plan', 'plan_certificate', 'plan_transition']
