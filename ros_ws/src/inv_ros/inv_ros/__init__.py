"""inv_ros: the suite's ROS glue, each piece defined once.

Owns the ``main()`` of every node process and the executor choice
(``nodemain``, ``spin``), parameter declaration from ``inv_core.ParamSpec``
(``rosparam``), the conversions between messages and the cores' objects
(``conversions``), the per-step CDR codec (``cdr``) and the topic and service
names (``topics``). It may import ``inv_core``, ``inv_certificate``,
``inv_interfaces`` and rclpy; no node package.
"""
