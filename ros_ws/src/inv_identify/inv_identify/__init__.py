"""Identification of the running plant, ROS-free: R and L from measurements and commands.

Owns the least-squares (instrumental-variable) estimate of the discretised current dynamics
with intervals at a stated confidence and the residual (``estimate``), the alignment of a
bag's measurements and commands into regression samples (``samples``), reading a bag through
the suite's own reader (``from_bag``: the only module that imports ``inv_bag``), the
parameter file the suite reads (``paramfile``), the plant alarm (``alarm``: the identified
interval against the declared box, the measured trajectory against the certified set) and
``./run identify`` (``cli``). May import inv_core, inv_certificate and inv_bag; imports no ROS
module itself.
"""

from inv_identify.estimate import (IdentificationError, Identification, identify,
                                   DEFAULT_CONFIDENCE)

__all__ = ['IdentificationError', 'Identification', 'identify', 'DEFAULT_CONFIDENCE']
