# Achievability certificate (inv_certificate.Certificate), typed fields only (the one encoding).
# Convert with inv_ros.conversions.certificate_to_msg / certificate_from_msg.
# Message-level (not part of the Certificate dataclass): id, start_step.
string id                   # unique id; the controller applies setpoints only with one
bool admitted
string mode                 # steady | sampled | continuous | paper
float64[2] x_ref            # requested setpoint [P, Q], W, var
float64[2] x0               # state the certificate starts from, W, var
uint64 start_step           # simulator step at which the setpoint takes effect
float64[4] gain             # K, row-major
float64 ts                  # control period, s
PlantParams params
float64 u_min_worst         # worst-case U over the trajectory and every V_G, V
float64 u_max_worst
float64 margin_lower        # u_min_worst - u_min, V (negative: violated)
float64 margin_upper        # u_max - u_max_worst, V
int64 binding_step          # step of the binding extreme (-1: steady state)
float64 binding_time        # s (NaN: steady state)
float64 binding_vg          # V
string binding_limit        # lower | upper
bool has_witness            # true for a rejection with a counterexample
int64 witness_step          # -1: steady-state witness (or none)
float64 witness_time        # s (NaN: steady state or none)
float64 witness_vg
float64 witness_u           # U produced with V_G held at witness_vg, V
string witness_limit        # lower | upper
string reason               # operator-readable sentence
int64 horizon_steps
float64 tail_bound          # V
float64 compute_time_s
string[] solver_status      # mode paper: statuses of P1, P2 (empty: none)
float64[] multipliers       # mode paper: lambda_1, lambda_2 (NaN if not solved; empty: none)
float64 steady_u_min        # steady-state extremes of U over V_G, V
float64 steady_u_max
bool horizon_capped         # the step cap ended the walk before the extremes were resolved
float64 grid_step           # step of the walk, s (NaN: none, modes steady and paper)
string solver               # mode paper: solver name ("": none)
float64[4] envelope         # grid envelope assumed [vg_measured V, rate V/s, steps_since_measurement,
                            # measurement_error V]; all NaN: the box (V_G anywhere in bounds every step)
float64[3] noise            # sensor-noise bounds assumed per step [P W, Q var, V_G V]; zeros: none
float64[2] x0_box           # half widths [W, var] of the box around x0 the true state was in; zeros: exact
float64 margin              # decision margin it was decided with, V: admitted only with margins
                            # >= margin; 0 or absent (recorded before the field): 1e-9 V
float64[6] uncertainty      # plant box proved [r_lo, r_hi ohm, l_lo, l_hi H, omega_lo,
                            # omega_hi rad/s]; all NaN or all 0 (absent: recorded before the
                            # field): the nominal plant params exactly; omega NaN: nominal
uint8 delay                 # periods of computation delay of the loop proved (0: none)
float64[3] witness_plant    # [R ohm, L H, omega rad/s] of the true plant the witness runs on;
                            # all NaN or all 0: the nominal plant
bool has_window             # a device's write window (inv_certificate.window): admitted for a switch
                            # at any of the window_steps + 1 control periods after the measured state
                            # window_x; x0 +- x0_box is the box of those states. false (absent:
                            # recorded before the field): the switch step is known exactly
uint32 window_steps         # W, control periods
float64[2] window_x         # the measured state the window starts from [P W, Q var]
float64[2] window_reference # the reference in force until the switch [P W, Q var]
float64[2] window_quantisation  # half widths [W, var] of the measurement error of window_x
