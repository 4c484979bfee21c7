"""The admission node takes its own simulator's lag from /diagnostics (the simulator's
``lag_s`` / ``max_lag_s``), and only its own: the lag that makes a switch mapped from a
host time too late (tests/unit/test_reservation_lag.py)."""

from __future__ import annotations

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')


def _status(ns, lag, max_lag):
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
    ds = DiagnosticStatus(name=f'{ns}/sim: real time', hardware_id=ns)
    ds.values = [KeyValue(key='timing', value='wait'), KeyValue(key='lag_s', value=str(lag)),
                 KeyValue(key='max_lag_s', value=str(max_lag))]
    return ds


def test_the_admission_follows_its_own_simulators_lag(ros_context):
    from diagnostic_msgs.msg import DiagnosticArray
    from inv_admission.admission_node import AdmissionNode
    from inv_ros.spin import SpinThread
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    adm = AdmissionNode(context=ros_context, namespace='/lag1', parameter_overrides=[
        Parameter('fleet_reservations', value=True)])
    pub_node = rclpy.create_node('diag_pub', context=ros_context)
    pub = pub_node.create_publisher(DiagnosticArray, '/diagnostics', 10)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(adm)
    spin = SpinThread(ex).start()
    try:
        assert wait_until(lambda: pub.get_subscription_count() >= 1, timeout=30.0)
        arr = DiagnosticArray(status=[_status('/lag2', 9.0, 9.0),      # another inverter's
                                      _status('/lag1', 0.020, 0.250)])
        assert wait_until(lambda: (pub.publish(arr), adm.reservations.sim_lag)[1] is not None,
                          timeout=30.0)
        assert adm.reservations.sim_lag[0] == pytest.approx(0.250)     # the larger, its own
    finally:
        spin.stop()
        adm.destroy_node()
        pub_node.destroy_node()
