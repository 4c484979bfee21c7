"""inv_device: the simulated SunSpec inverter, a program of its own (it is the "hardware").

Owns its configuration (``config``: the device file it runs, the true plant, V_G, ratings,
scale factors, faults), the inner loop on its own clock (``loop``: inv_core's law and plant,
computation delay, a truth record of every step's U and V_G), its SunSpec registers
(``registers``: models 1, 701, 702, 704, vendor model 64900, what a write may change) and the
Modbus TCP server with the clock thread (``device_server``, ``./run device``). It may import
``inv_core``, ``inv_sunspec``, pymodbus and numpy only: no ROS, no node package.
"""
