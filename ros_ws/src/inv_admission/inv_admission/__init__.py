"""inv_admission: the admission node and its ROS-free core.

Owns the admission core (``admission``: a request -> a certificate from the state predicted
at the switch step, or over a device's write window, ``device_window`` -> a scheduled
setpoint, suggestions, the gain the controller will use) and the node that serves ``request_setpoint`` and publishes ``setpoint`` and ``decisions``
(``admission_node``). The certificate itself is ``inv_certificate``. It may import
``inv_core``, ``inv_certificate``, ``inv_ros``, ``inv_auth``, the interfaces and rclpy; no other
node package.
"""
