# An admitted setpoint for the controller, with the certificate that admits it.
# The setpoint [P, Q] is certificate.x_ref (W, var): it appears once.
std_msgs/Header header
uint64 start_step          # first measurement step the controller applies it to
uint32 run_id              # simulator run the certificate was computed for
Certificate certificate
string pairing_token       # the controller applies only setpoints with its own token
PlanSegment[] segments     # a certified plan (empty: the single reference certificate.x_ref);
                           # the last segment's reference equals certificate.x_ref
# admission signature (docs/security.md)
string target_namespace   # the suite this setpoint is for (signed)
uint64 sequence            # grows strictly per admission key
int64 stamp_ns
string key_id
uint8[] signature
string request_key_id      # the signed request this setpoint answers
uint8[] request_nonce
