# An admitted setpoint for the controller, with the certificate that admits it.
std_msgs/Header header
float64 p_ref              # W
float64 q_ref              # var
uint64 start_step          # first measurement step the controller applies it to
uint32 run_id              # simulator run the certificate was computed for
Certificate certificate
