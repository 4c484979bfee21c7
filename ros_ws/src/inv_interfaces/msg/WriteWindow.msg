# A SunSpec driver's measured write window (docs/device.md): a write to the device is in force
# from a control period within window_steps periods after the device step of the poll it was
# re-verified from. Published by the driver (TRANSIENT_LOCAL) at every change and at 1 Hz.
std_msgs/Header header
uint32 run_id               # the driver's session (the measurements' run_id)
uint64 step                 # session step of the poll it was published after
float64 ts                  # the device's control period, s
uint32 window_steps         # W: the bound certificates must cover (window_min or the measured)
uint32 window_min           # the driver's configured least window, periods
uint32 measured_last        # span of the latest write: its poll's device step -> the read-back's
uint32 measured_max         # largest span over the recent writes (window_history of them)
uint32 writes               # writes measured in this session
bool reference_known        # false: 704 holds no setpoint (disabled), the reference is the device's own
float64[2] reference        # the setpoint 704 holds at the latest poll [P W, Q var] (NaN: not known)
float64[2] quantisation     # half register steps of W and Var: the measurement error of P, Q
bool command_known          # under a computation delay (device file delay 1, snapshot): the command
                            # in force at the poll's step was computed from command_x under
                            # command_reference (the device's snapshot of that step, one read; the
                            # measurement of that step is its state); false: NaN, no delay
float64[2] command_x        # the measured state the command in force was computed from [P W, Q var]
float64[2] command_reference  # the reference it was computed with [P W, Q var]
