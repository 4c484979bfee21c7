# One simulator step: the state and the grid voltage at the start of step `step`.
std_msgs/Header header   # stamp: node clock at publication
uint64 step              # sample index k (the plant is at x_k)
uint32 run_id            # changes when the simulator restarts
float64 ts               # sample period, s
float64 p                # active power P, W
float64 q                # reactive power Q, var
float64 vg               # grid voltage magnitude V_G held over step k, V
float64 v_alpha          # grid voltage alpha component, V
float64 v_beta           # grid voltage beta component, V
float64 theta            # grid angle omega*t, rad
