"""inv_core: the ROS-free model of the grid-connected inverter.

One source of truth for the plant parameters, the model matrices, the exact
zero-order-hold discretisation and the control law, used by the simulator,
the controller and the certificate alike, plus the node-parameter specs as plain
data (``paramspec``) and the shipped gain (``defaults``). It may import numpy, scipy and
PyYAML and the standard library only: no rclpy, no message types, no other package of the suite.
"""

from inv_core.control import (as_gain, check_gain, closed_loop_matrix, control_input, damping_ratio,
                      feedforward_offset, is_stabilising, spectral_radius)
from inv_core.fast import ControlLaw, SampledPlant
from inv_core.model import (Discretisation, discretise, grid_voltage_vector, inverter_voltage,
                    physical_voltage, plant_step, state_matrices)
from inv_core.params import (PARAM_UNITS, PLANT_PARAM_SPECS, PlantParams, plant_params_from,
                             plausible_grid_band)
from inv_core.paramspec import ParamSpec
from inv_core.model_params import DELAYS, MODEL_PARAM_SPECS, loop_model_from, model_box
from inv_core.waiting import wait_until, wait_while_progressing

__all__ = [
    'PlantParams', 'PARAM_UNITS',
    'state_matrices', 'Discretisation', 'discretise', 'plant_step',
    'grid_voltage_vector', 'physical_voltage', 'inverter_voltage',
    'as_gain', 'feedforward_offset', 'control_input', 'closed_loop_matrix',
    'spectral_radius', 'is_stabilising', 'damping_ratio', 'check_gain',
    'ControlLaw', 'SampledPlant', 'ParamSpec', 'PLANT_PARAM_SPECS', 'plant_params_from',
    'plausible_grid_band', 'wait_until', 'wait_while_progressing',
    'MODEL_PARAM_SPECS', 'DELAYS', 'loop_model_from', 'model_box',
]
