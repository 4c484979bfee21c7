"""inv_fleet: a fleet of inverters and the dispatcher that certifies a total.

Owns the fleet description (``fleet``: YAML -> validated, frozen data), the
ROS-free dispatch (``dispatch``: split a total (P, Q) across the inverters so
that every share is certified from that inverter's own state, maximising the
smallest margin; the largest achievable total toward a request), the
dispatcher's side of the two-phase commit as a ROS-free state machine
(``commit``), the dispatcher's exchanges with the admissions over a transport
(``coordinator``: dry runs, the commit, the recovery after a restart; ROS-free) and the
dispatcher node (``dispatcher_node``, the only module that imports rclpy or message types).

May import ``inv_core``, ``inv_certificate``, ``inv_ros`` (the node only),
``inv_interfaces`` (the node only), numpy, scipy, cvxpy and yaml. It does not
import a node package (``inv_sim``, ``inv_controller``, ``inv_admission``):
each inverter is reached over its namespace's topics and services.
"""

from inv_fleet.fleet import (Fleet, FleetError, InverterSpec, RESERVED_NAMES, load_fleet,
                             parse_fleet)

__all__ = ['Fleet', 'FleetError', 'InverterSpec', 'RESERVED_NAMES', 'load_fleet', 'parse_fleet']
