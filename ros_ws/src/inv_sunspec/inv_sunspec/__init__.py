"""inv_sunspec: SunSpec over Modbus TCP, ROS-free.

Owns the register maps laid out from pysunspec2's model JSON (``models``: the "SunS" marker,
models 1, 701, 702, 704, the suite's vendor model 64900, the end model), the point codec with
scale factors and "not implemented" values (``codec``), the paper's quantities read from 701
and written to 704 (``der``: RMS -> amplitude, signs, quantised setpoints), a client over
pymodbus (``client``: scan, read a model, one FC16 write spanning points) and the device file
(``device_file``: R, L, uncertainty, gain, ts, delay). It may import ``inv_core``, pysunspec2,
pymodbus and PyYAML only: no rclpy, no other package of the suite.
"""
