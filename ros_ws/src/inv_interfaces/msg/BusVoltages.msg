# Every bus voltage of a feeder at one power-flow solve (the grid node, docs/feeder.md).
std_msgs/Header header   # stamp: node clock at publication
string feeder            # the feeder's name
uint64 step              # control step of the solve (its V_G is the simulators' at step + 1)
uint32 solve             # solves so far, this one included
float64 band_min_pu      # the feeder's voltage band (every bus but the slack), pu
float64 band_max_pu
float64 lowest_pu        # the smallest and largest |V| over the buses but the slack, pu
float64 highest_pu
string lowest_bus        # their buses
string highest_bus
BusVoltage[] buses       # every bus of the power flow, in the solver's bus order
