# An admitted setpoint for the controller, with the certificate that admits it.
# The setpoint [P, Q] is certificate.x_ref (W, var): it appears once.
std_msgs/Header header
uint64 start_step          # first measurement step the controller applies it to
uint32 run_id              # simulator run the certificate was computed for
Certificate certificate
string pairing_token       # the controller applies only setpoints with its own token
