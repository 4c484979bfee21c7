# One row of the live view's decisions table (a summary of a Decision).
builtin_interfaces/Time stamp
uint64 request_seq
float64 p_ref              # requested P, W
float64 q_ref              # requested Q, var
string mode
string verdict             # admitted | applied | rejected | refused | dry-run
float64 u_min_worst        # worst-case U range of the certificate, V (NaN when refused)
float64 u_max_worst
float64 margin             # smaller of the two margins to the limits, V
string certificate_id
string reason
