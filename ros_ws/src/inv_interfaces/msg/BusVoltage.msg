# One bus of a feeder's power flow (in BusVoltages).
string name              # the bus's name in the pandapower network
float64 vm_pu            # voltage magnitude |V|, pu
float64 v                # line-to-line |V|, V (vm_pu x the bus's nominal voltage)
bool slack               # the external grid's bus (held at the slack voltage, outside the band)
