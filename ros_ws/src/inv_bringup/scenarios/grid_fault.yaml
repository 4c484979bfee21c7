# Grid fault: the operator declares that V_G moves at most 100 V/s; certificates are proved
# for the band around the measurement they start from (docs/certificate.md, "Grid envelope").
# The simulator holds V_G constant until a fault steps V_G by 4 V at step 1230,
# inside the transient of the setpoint admitted at step 1200. The admission node's grid
# monitor sees it: /diagnostics ERROR, the certificate flagged in the decisions
# (envelope_broken), and new requests refused until the grid has been within its envelope
# for `recovery` seconds. ./run demo ros_ws/src/inv_bringup/scenarios/grid_fault.yaml
name: grid_fault
ts: 0.001
steps: 2400
gain: config
lead_steps: 20
x0: [0.0, 0.0]
envelope:               # declared to the admission node and the controller
  rate: 100.0           # V/s
  measurement_error: 0.0
  recovery: 0.3         # s within the envelope before admissions resume
grid:
  kind: fault           # V_G = vg until at_step, then vg2 (a step: breaks any finite rate)
  vg: 110.0
  vg2: 114.0
  at_step: 1230
requests:
  - {at_step: 200, p: 3000.0, q: -500.0, note: "admitted under the envelope (the box rejects it)"}
  - {at_step: 1200, p: 500.0, q: 0.0, note: "admitted; its transient is running when the fault hits"}
  - {at_step: 1300, p: 1000.0, q: 0.0, note: "refused: the grid broke its envelope"}
  - {at_step: 1800, p: 800.0, q: 0.0, note: "admitted again after the recovery time"}
