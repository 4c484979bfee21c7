"""inv_driver: the SunSpec driver node, the suite's link to a real (or simulated) inverter.

Owns the Modbus link with reconnection, polling and the write-then-read-back of one setpoint
(``link``, ROS-free), the node that publishes ``measurement`` and ``/diagnostics`` and writes
certified, signed setpoints to model 704 (``driver_node``), the measured write window
(``write_window``, ROS-free: in how many control periods a write lands), and the device's
side of the suite's one re-verification (``setpoint_check``: ``inv_control``'s over the
write window, on the quantised reference). It may import ``inv_core``, ``inv_certificate``, ``inv_ros``, ``inv_auth``,
``inv_control``, ``inv_sunspec``, the interfaces and rclpy.
"""
