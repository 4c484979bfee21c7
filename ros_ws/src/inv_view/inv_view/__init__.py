"""inv_view: the live view of a running suite, and what an engineer reads off it.

Owns
  * ``view_node``: a node in a suite's namespace that serves the suite's topics and
    three derived topics (``names.VIEW_TOPICS``: the decimated U/V_G envelope with its
    limits, the achievable region from the latest measured state with the planned region
    of a background plan map, a decisions table), or the same for every namespace of a
    fleet (``namespaces``) in one node,
    through the Foxglove WebSocket server, read-only, and publishes the derived topics on
    ROS so that the recorder records them;
  * ``server``: the one wrapper around the ``foxglove`` SDK (channels with ``ros2msg``
    schemas and ``cdr`` messages, no client capability);
  * ``derive``: the ROS-free computations behind the derived topics (the plan map too);
  * ``envelope`` and ``textplot``: the predicted worst-case U of a trajectory (one setpoint
    or a schedule of segments) and its compact text plot for the operator CLI;
  * ``layout``: the Foxglove layout (``layouts/inverter.json``) built for one or more
    namespaces.

It may import ``inv_core``, ``inv_certificate``, ``inv_ros`` (names, parameters, node
main), ``inv_bag.msg_schemas`` (the ``ros2msg`` schema text, the same one the bags carry),
numpy, rclpy and ``foxglove``; no node package (``inv_sim``, ``inv_controller``,
``inv_admission``) and not ``inv_bringup``. ``derive``, ``envelope``, ``textplot`` and
``layout`` import neither rclpy nor ``foxglove``.
"""
