"""inv_bringup: the in-process suite, the demo and its scenarios, ``./run up``, the operator CLI
and the load client. Bringup may import every package of the suite; nothing imports bringup.
"""
