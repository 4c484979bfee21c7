"""A distribution feeder under the fleet (ROS-free).

``feeder`` (the YAML description), ``network`` (the pandapower network and this package's
power flow on its admittance matrix; pandapower internals only in ``_pandapower``),
``bounds`` (sound per-inverter V_G bounds over the capability boxes and the load
scenarios), ``check`` (the network check of a dispatch, the feeder-aware dispatch, the OPF
anchor), ``feeder_grid`` (the grid node's logic), ``fleet_file`` (the bounds as a fleet
description). It may import numpy, scipy, yaml and pandapower; nothing of the suite.
"""

from inv_feeder.feeder import Feeder, FeederError, load_feeder, parse_feeder

__all__ = ['Feeder', 'FeederError', 'load_feeder', 'parse_feeder']
