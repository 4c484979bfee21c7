# One inverter's share of a fleet total, as the dispatcher answers it (inv_fleet).
string name                 # inverter name; its suite runs in the namespace /<name>
float64 p_ref               # share, W
float64 q_ref               # var
float64 x0_p                # measured state the share was certified from, W
float64 x0_q                # var
uint64 measurement_step     # step of that measurement
uint32 run_id               # simulator run of that measurement
float64 margin              # smallest margin of the dispatcher's own certificate, V
bool answered               # the inverter's admission answered within the bound
bool admitted               # ... and admitted the share (dry run: certified, not applied)
string error                # why not ("" when admitted): timeout, no measurement, refusal
Certificate certificate     # the inverter's own admission's certificate (valid if answered)
string plan_status          # plan requested: direct | planned | unreachable | not_found ("" none)
uint64 plan_duration_steps  # planned: the last switch, steps after the plan's start
PlanSegment[] segments      # the admission's plan of the share (empty: one step)
