"""Load: several concurrent clients for 10 s at >= 200 requests/s against an in-process,
free-running lockstep suite: no request lost, every response well-formed, every decision
consistent with the state it was certified from (re-certified after the run)."""

from __future__ import annotations

import math

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')

from inv_bringup.load import DEFAULT_REQUESTS, run_load  # noqa: E402
from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402

CLIENTS, RATE_HZ, DURATION_S = 4, 250.0, 10.0


def test_concurrent_clients_lose_nothing_and_decide_consistently(ros_context):
    # lockstep, free-running; the measurement age is wall time, which an overloaded machine
    # stretches: out of the test (its refusal is a unit test of the admission core)
    cfg = SuiteConfig(stop_at_step=-1, max_measurement_age=3600.0,
                      grid={'kind': 'random_walk', 'sigma': 0.3, 'seed': 4})
    with Suite(cfg, context=ros_context) as s:
        # the load starts once the admission node has a measurement (else: 'no measurement
        # received yet', a start-up race on a loaded machine, not the load's subject)
        assert wait_until(lambda: s.admission.core.latest is not None, timeout=30.0)
        step0 = s.sim.sim.step
        st = run_load(clients=CLIENTS, rate_hz=RATE_HZ, duration_s=DURATION_S,
                      service=s.names["request_setpoint"])
        stepped = s.sim.sim.step - step0
        assert s.spin.error is None
    print(st.summary())
    assert st.sent == CLIENTS * round(DURATION_S * RATE_HZ / CLIENTS) >= 200 * DURATION_S
    assert st.lost == 0 and st.answered == st.sent, st.summary()
    assert st.malformed == 0 and st.inconsistent == 0, st.summary()
    # the mix really exercised admissions, rejections and refusals
    n_invalid = sum(1 for r in DEFAULT_REQUESTS if not math.isfinite(r.p))
    nan = 'P_ref must be a finite number, got nan'
    assert st.refusals[nan] == st.sent * n_invalid // len(DEFAULT_REQUESTS)
    assert st.admitted > 0 and st.rejected > 0
    assert set(st.refusals) == {nan}, st.summary()   # no valid request refused
    assert stepped > 0                              # the plant kept stepping under the load
    assert st.latencies_ms.size == st.sent and math.isfinite(st.p99_ms)
