"""inv_bag: recording and reading runs.

Owns the MCAP bag format as rosbag2 writes it (``mcap_bag``: the writer; ``msg_schemas``:
the schema texts and type hashes; ``qos``: the QoS text; ``split_bag``: split recordings;
``integrity``: checking, opening and recovering a file), the recorder node (``recorder_node``; its configuration ``recorder_config``),
replay of a bag onto topics (``replay``), loading a run into arrays
(``bagdata``), the re-certification of its decisions (``recertify``) and the audit of a
recorded run (``audit``; the controller's rules re-proved in ``reproof``).
It may import ``inv_core``, ``inv_certificate``, ``inv_ros``, the interfaces,
rclpy, mcap and mcap-ros2-support; no node package.
"""
