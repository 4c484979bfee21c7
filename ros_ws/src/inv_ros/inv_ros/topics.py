"""Topic and service names of one inverter's suite, defined once.

Every name is *relative*: a node resolves it in its own namespace, so one
inverter's suite is one namespace (default :data:`DEFAULT_NAMESPACE`) and a
fleet is many (``--ros-args -r __ns:=/inv2`` moves a whole node, topics and
services included). Use :func:`suite_topics` for the fully qualified names of
one namespace (recorder, replay, tests).
"""

from __future__ import annotations

__all__ = ['DEFAULT_NAMESPACE', 'MEASUREMENT', 'COMMAND', 'TRUTH', 'SETPOINT', 'SETPOINT_ACK',
           'DECISIONS', 'REQUEST_SETPOINT', 'RESERVE_SETPOINT', 'GRID_VG', 'WRITE_WINDOW',
           'FEEDER_NAMESPACE', 'BUS_VOLTAGES', 'BUS_VOLTAGES_TYPE', 'TOPIC_TYPES', 'qualified',
           'suite_topics', 'feeder_topics']

#: Namespace of the single-inverter suite.
DEFAULT_NAMESPACE = '/inverter'

MEASUREMENT = 'measurement'       # simulator -> controller, admission   (Measurement)
COMMAND = 'command'               # controller -> simulator              (Command)
TRUTH = 'truth'                   # simulator: applied U, violations     (VoltageTruth)
SETPOINT = 'setpoint'             # admission -> controller              (Setpoint)
SETPOINT_ACK = 'setpoint_ack'     # controller: the final word on a setpoint (SetpointAck)
DECISIONS = 'decisions'           # admission: every request and its certificate (Decision)
REQUEST_SETPOINT = 'request_setpoint'   # admission's service           (RequestSetpoint)
RESERVE_SETPOINT = 'reserve_setpoint'   # admission: fleet two-phase commit (ReserveSetpoint)
GRID_VG = 'grid_vg'               # grid node -> simulator (grid.kind feeder)  (Measurement)
WRITE_WINDOW = 'write_window'     # SunSpec driver -> admission: the measured write window
                                  # and the reference the device holds (WriteWindow)

#: The grid node's namespace (one per feeder) and its bus voltages at every solve.
FEEDER_NAMESPACE = '/feeder'
BUS_VOLTAGES = 'bus_voltages'     # grid node: every bus's |V| at each solve (BusVoltages)
BUS_VOLTAGES_TYPE = 'inv_interfaces/msg/BusVoltages'

#: Relative topic name -> message type, in recording order.
TOPIC_TYPES = {
    MEASUREMENT: 'inv_interfaces/msg/Measurement',
    COMMAND: 'inv_interfaces/msg/Command',
    TRUTH: 'inv_interfaces/msg/VoltageTruth',
    SETPOINT: 'inv_interfaces/msg/Setpoint',
    SETPOINT_ACK: 'inv_interfaces/msg/SetpointAck',
    DECISIONS: 'inv_interfaces/msg/Decision',
}


def qualified(namespace: str, name: str) -> str:
    """``'/ns/name'`` for a relative ``name`` in ``namespace`` ('' or '/' is the root)."""
    ns = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{ns}/{name}'


def suite_topics(namespace: str = DEFAULT_NAMESPACE) -> dict:
    """Fully qualified topic name -> message type of one suite in ``namespace``."""
    return {qualified(namespace, n): t for n, t in TOPIC_TYPES.items()}


def feeder_topics(namespace: str = FEEDER_NAMESPACE) -> dict:
    """Fully qualified topic name -> message type of a feeder's grid node in ``namespace``
    (what a view serves and a recorder records besides the fleet's suites)."""
    return {qualified(namespace, BUS_VOLTAGES): BUS_VOLTAGES_TYPE}
