# Control input for step `step`, computed from the measurement of that step.
std_msgs/Header header
uint64 step               # the measurement step this command answers
uint32 run_id             # run_id of that measurement
float64 u_p               # u_P = v_Ga u_a + v_Gb u_b, V^2
float64 u_q               # u_Q = v_Gb u_a - v_Ga u_b, V^2
float64 u_alpha           # physical inverter voltage, alpha, V
float64 u_beta            # physical inverter voltage, beta, V
float64 u_mag             # U = |u| / V_G, V
float64 p_ref             # setpoint in force, W
float64 q_ref             # var
string certificate_id     # certificate of the setpoint in force ("" before any)
