"""The grid node (``grid_node``): the feeder's power flow in the loop, each inverter's V_G
from the fleet's measured P and Q, bus voltages and the solve cost; its logic is
``inv_feeder.feeder_grid``. It may import ``inv_core``, ``inv_ros`` and ``inv_feeder``.
"""
