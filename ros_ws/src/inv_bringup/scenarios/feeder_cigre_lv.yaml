# A fleet on a feeder (docs/feeder.md): the six inverters of CIGRE LV (inv_feeder's
# cigre_lv.yaml) in lockstep, their V_G from the grid node's power flow every 100 steps,
# every certificate under its inverter's feeder V_G bounds.
# ./run demo ros_ws/src/inv_bringup/scenarios/feeder_cigre_lv.yaml
feeder_demo:
  name: feeder-cigre-lv
  feeder: ../../inv_feeder/feeders/cigre_lv.yaml   # relative to this file
  period_steps: 100
  steps: 600
  switch_steps: 30
  requests:
    - {at_step: 50, p: 3000, q: 0, dry_run: true, note: "certify a split under the feeder bounds"}
    - {at_step: 100, p: 3000, q: 0, note: "commit it: the next solves see the fleet's P"}
    - {at_step: 300, p: 40000, q: 0, note: "not achievable: the largest total on the segment"}
    - {at_step: 400, p: 5000, q: -300, note: "commit a larger total"}
