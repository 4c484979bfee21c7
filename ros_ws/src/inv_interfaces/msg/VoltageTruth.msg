# Ground truth from the simulator: the U of the command it applied at `step`.
std_msgs/Header header
uint64 step
uint32 run_id
float64 vg                # grid voltage magnitude over the step, V
float64 u_mag             # applied U = |u| / V_G, V
float64 u_min             # limits, V
float64 u_max
bool violation            # u_mag outside [u_min, u_max]
uint64 violation_count    # running count of violating steps in this run
string certificate_id     # certificate of the setpoint the command was for
