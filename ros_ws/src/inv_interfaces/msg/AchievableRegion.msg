# Setpoints admitted from the latest measured state on a coarse grid of the paper domain
# (inv_view, a few Hz). one_step: mode sampled (a single switch from x0, the whole
# transient); steady: steady state only (K-independent, necessary).
std_msgs/Header header
uint32 run_id
uint64 step                # measurement step of x0
float64[2] x0              # state the region is computed from [P, Q], W, var
float64[2] x_ref           # setpoint in force [P, Q], W, var (NaN: unknown)
float64[4] gain            # K, row-major, V^2/W
float64 ts                 # control period, s
float64[] p                # grid points [P, Q] (W, var), P-major
float64[] q
bool[] one_step            # per grid point: admitted in mode sampled from x0
bool[] steady              # per grid point: steady state admissible
float64[] column_p         # outline, per distinct P of the grid (W):
float64[] one_step_q_lo    #   smallest / largest admitted Q in that column, var (NaN: none)
float64[] one_step_q_hi
float64[] steady_q_lo
float64[] steady_q_hi
uint32 one_step_count
uint32 steady_count
float64 compute_time_s     # time the two masks took, s
# Planned region: the latest plan map of the view's background worker (docs/view.md), from
# ITS state plan_x0 (measured at plan_step, older than x0), on the points plan_evaluated of
# the grid above (a sub-grid); every array empty until the first map is done.
bool[] plan_evaluated      # per grid point: decided by the plan map
bool[] planned             # per grid point: one step from plan_x0, or a certified plan
                           #   (inv_certificate.plan_transition, admitted) from plan_x0
uint64 plan_step           # measurement step of plan_x0
float64[2] plan_x0         # state the plans start from [P, Q], W, var (NaN: none yet)
float64[2] plan_reference  # reference in force the plans start from, W, var (NaN: at rest)
float64[] planned_q_lo     # outline of planned per column_p, var (NaN: none in that column)
float64[] planned_q_hi
uint32 plan_evaluated_count
uint32 planned_count       # of which planned (one step or with a plan)
uint32 plan_one_step_count # of which in one step from plan_x0
float64 plan_compute_time_s  # CPU time of that plan map (worker thread), s
float64 plan_age_s         # wall time from plan_x0's arrival to this message, s
