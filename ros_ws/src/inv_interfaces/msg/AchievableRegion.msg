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
string planned             # "" (no planned region yet; a later issue computes it)
