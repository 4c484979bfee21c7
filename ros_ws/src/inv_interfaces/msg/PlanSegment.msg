# One piece of a certified transition plan: the reference in force for the commands of
# steps start_step <= k < (next segment's start_step), steps relative to the plan's start
# (the setpoint's start_step). The last segment's reference is held forever.
uint64 start_step          # relative to the plan's start
float64 p_ref              # W
float64 q_ref              # var
