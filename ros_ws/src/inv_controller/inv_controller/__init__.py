"""inv_controller: the state-feedback controller node (node wiring only).

The node subscribes ``measurement``/``setpoint`` and publishes ``command``/``setpoint_ack``
(``controller_node``); its logic (re-verification, plan runner, gain changes) is the
ROS-free :mod:`inv_control`. It may import ``inv_core``, ``inv_control``, ``inv_ros``, ``inv_auth``,
the interfaces and rclpy; no other node package.
"""
