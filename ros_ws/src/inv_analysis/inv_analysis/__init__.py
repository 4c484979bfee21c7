"""inv_analysis: research code and figures, never on a node's path.

Owns the paper reproduction (``reproduce``), the gain search over S(K) and
damping (``gain_search``), the MPC baseline (``mpc_baseline``) and the
matplotlib figures (``plots``). It may import ``inv_core``,
``inv_certificate``, ``inv_bag`` (to read runs), numpy, scipy, cvxpy and
matplotlib; no node package and no rclpy.
"""
