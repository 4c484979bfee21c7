# The plant a user has (issue 22): the controller's law and the certificates use the nominal
# Table I plant, but the inverter's L is only known to +-10 %, and the simulated (true)
# plant sits at a corner of that box (L 10 % below nominal). The admission node and the
# controller prove every setpoint for every L in the box (plant.uncertainty.*).
#   ./run demo ros_ws/src/inv_bringup/scenarios/robust.yaml
# Request 1 is admitted by the exact (nominal) certificate from the origin, and refused
# here: its witness is the plant L = 3.6 mH, V_G held at 114.4 V, U = 115.526 V at step 3
# (above the 115.5 V limit). Request 2 is admitted for every plant of the box and held on
# the true plant with 0 violations.
name: robust
ts: 0.001
steps: 1500
gain: config
lead_steps: 20
x0: [0.0, 0.0]
plant: {}               # nominal: Table I (R 0.12 ohm, L 4 mH)
true_plant: {l: 0.0036} # the simulated inverter: L 10 % below nominal (a corner of the box)
uncertainty: {l_lo: 0.0036, l_hi: 0.0044}   # H; R exact (r_lo/r_hi 0: the nominal R)
grid:
  kind: random_walk
  vg: 112.0
  sigma: 0.4
  seed: 11
requests:
  - {at_step: 200, p: 1900.0, q: -250.0, note: "the exact model admits it; refused for L in [3.6, 4.4] mH"}
  - {at_step: 600, p: 1400.0, q: -200.0, note: "admitted for every L of the box; held on the true plant"}
