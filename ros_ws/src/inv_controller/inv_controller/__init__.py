"""inv_controller: the state-feedback controller node and its ROS-free core.

Owns the law's execution on every measurement, certified setpoint switching with
re-verification from the measured state, gain changes at switch steps (``controller``) and
the node that subscribes ``measurement``/``setpoint`` and publishes ``command``/``setpoint_ack``
(``controller_node``). It may import ``inv_core``, ``inv_certificate``, ``inv_ros``,
``inv_auth``, the interfaces and rclpy; no other node package.
"""
