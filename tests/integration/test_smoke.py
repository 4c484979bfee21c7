"""Launch-free smoke test: two nodes in one process, one executor thread."""

from __future__ import annotations

import threading

import pytest

rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from inv_ros.spin import SpinThread  # noqa: E402
from inv_interfaces.msg import Measurement  # noqa: E402
from inv_interfaces.srv import RequestSetpoint  # noqa: E402

WAIT_S = 10.0


def test_message_and_service_between_two_nodes(ros_context):
    talker = rclpy.create_node('smoke_talker', context=ros_context)
    listener = rclpy.create_node('smoke_listener', context=ros_context)
    got = []
    received = threading.Event()

    def on_measurement(msg):
        got.append(msg)
        received.set()

    def on_request(request, response):
        response.admitted = request.p_ref < 1000.0
        response.certificate.x_ref = [request.p_ref, request.q_ref]
        response.certificate.reason = 'smoke'
        return response

    listener.create_subscription(Measurement, 'measurement', on_measurement, 10)
    listener.create_service(RequestSetpoint, 'request_setpoint', on_request)
    pub = talker.create_publisher(Measurement, 'measurement', 10)
    client = talker.create_client(RequestSetpoint, 'request_setpoint')

    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(talker)
    executor.add_node(listener)
    spin = SpinThread(executor).start()
    try:
        assert client.wait_for_service(timeout_sec=WAIT_S), 'service never appeared'
        msg = Measurement(step=7, p=500.0, q=-20.0, vg=110.0)
        # Publish until matched and received (discovery is asynchronous), bounded.
        for _ in range(int(WAIT_S / 0.1)):
            pub.publish(msg)
            if received.wait(0.1):
                break
        assert received.is_set(), 'measurement never arrived'
        assert got[0].step == 7 and got[0].p == pytest.approx(500.0)

        future = client.call_async(RequestSetpoint.Request(p_ref=900.0, q_ref=100.0))
        done = threading.Event()
        future.add_done_callback(lambda _f: done.set())
        assert done.wait(WAIT_S), 'service call timed out'
        response = future.result()
        assert response.admitted is True
        assert list(response.certificate.x_ref) == pytest.approx([900.0, 100.0])
        assert response.certificate.reason == 'smoke'
    finally:
        assert spin.stop(), 'executor thread did not stop'
        talker.destroy_node()
        listener.destroy_node()
