# Every request to the admission node and what it decided.
std_msgs/Header header
uint64 request_seq         # per-node request counter
float64 p_ref_requested    # W (as requested, may be non-finite)
float64 q_ref_requested    # var
string mode_requested
bool dry_run
bool refused               # the request could not be certified (error says why)
string error
bool admitted
bool scheduled             # published to the controller for certificate.start_step;
                           # the controller's SetpointAck is the final word
Certificate certificate    # valid when not refused
bool has_suggestion
float64 suggested_p        # W
float64 suggested_q        # var
# plan (see RequestSetpoint.srv)
bool plan_requested
string plan_status
PlanSegment[] segments
uint64 plan_duration_steps
# the request's signature and its verdict (recorded for the audit)
string target_namespace   # the suite this setpoint is for (signed)
string key_id
uint8[] nonce
int64 stamp_ns
uint8[] signature
string auth_code
string signer              # principal name of key_id ("" unsigned/unknown)
# a fleet reservation op (reserve_setpoint) instead of a request_setpoint: its signed
# fields (inv_auth.fleet_auth.reservation_bytes; p/q/mode above are the share's)
string reservation_op      # "" = request_setpoint; prepare | commit | abort
string txn_id
float64 switch_time        # host clock, s
float64 deadline           # host clock, s
uint64 switch_step
string[] envelope_broken   # ids of this node's certificates whose grid envelope the measured
                           # V_G broke while in their transient (cumulative, this run)
