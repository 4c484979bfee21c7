# The controller's answer to a Setpoint: applied (re-verified from its own state) or refused.
std_msgs/Header header
string certificate_id      # id of the certificate that came with the setpoint
bool accepted              # applied from applied_step on
uint64 applied_step        # measurement step at which it took (or would have taken) effect
uint32 run_id
float64 p_ref              # W
float64 q_ref              # var
string reason              # why refused ("" when accepted)
Certificate certificate    # the controller's own re-verification from its state at applied_step
string auth_code           # "" when the setpoint's signature verified (or none required)
# plans (Setpoint.segments non-empty): one ack when the plan starts and one final ack
string plan_phase          # "" single setpoint | started | completed | stopped (refused at a
                           # switch, cancelled by a new setpoint or a simulator restart)
uint32 plan_segment        # index of the segment the ack is about (stopped: the one refused)
