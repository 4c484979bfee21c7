# Default controller gain K (u = -K (x - x_ref) + feedforward), row-major 2x2.
# A point of the S(K) / settling-time Pareto front (issue 6): the largest S(K) with a
# 2 % settling time <= 40 ms of the sampled loop (zeta 0.30, S = 0.1304 vs 0.1858 for K = 0,
# which settles in 131 ms with zeta 0.095). Reason and commands: docs/REPRODUCTION.md.
# The one source of the default gain: every node, ./run up, ./run demo and the
# in-process suite read it through inv_core.defaults.
gain: [[0.0288, 0.0937], [0.0978, 0.3207]]
ts: 0.001
