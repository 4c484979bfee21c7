"""inv_sim: the inverter simulator node and its ROS-free core.

Owns the exact-ZOH plant stepping in lockstep or real time (``simulator``), the grid-voltage
profiles (``grid``) and the node that publishes ``measurement`` and ``truth`` and applies
``command`` (``sim_node``). It may import ``inv_core``, ``inv_ros``, ``inv_auth``, the interfaces
and rclpy; no other node package (the plant is inv_core's, the same model the certificate uses).
"""
