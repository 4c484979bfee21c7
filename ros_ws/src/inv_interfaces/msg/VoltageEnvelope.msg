# The live view's decimated U and V_G: extremes over a window of simulator steps, with the
# limits and the certificate's predicted worst case in force (inv_view, e.g. 50 Hz).
std_msgs/Header header
uint32 run_id
uint64 first_step          # first and last simulator step of the window
uint64 last_step
uint32 samples             # truth messages in the window
float64 u                  # applied U of the last step of the window, V
float64 u_lo               # smallest and largest applied U in the window, V
float64 u_hi
float64 u_min              # U limits, V
float64 u_max
float64 u_pred_lo          # worst-case U range of the certificate in force, V (NaN: none)
float64 u_pred_hi
float64 vg                 # grid voltage of the last step, V
float64 vg_lo              # smallest and largest V_G in the window, V
float64 vg_hi
float64 vg_min             # declared V_G bounds, V
float64 vg_max
uint32 violations          # steps in the window with U outside its limits
string certificate_id      # certificate of the setpoint in force at the last step
