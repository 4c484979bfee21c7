# Default controller gain K (u = -K (x - x_ref) + feedforward), row-major 2x2.
# Placeholder: the sign-corrected gain reported by the paper. Issue 6 replaces it
# by a chosen point of the S(K) / settling-time Pareto front (see docs/REPRODUCTION.md).
gain: [[0.08, 0.06], [-0.02, 0.16]]
ts: 0.001
