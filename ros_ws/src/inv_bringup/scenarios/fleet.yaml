# The fleet demo (docs/fleet.md): the three inverters of fleet3.yaml in one process, in
# lockstep, one recorder for the fleet. ./run demo ros_ws/src/inv_bringup/scenarios/fleet.yaml
fleet_demo:
  name: fleet-demo
  fleet: fleet3.yaml            # relative to this file
  steps: 600
  switch_steps: 30              # a commit switches every inverter at one common step
  requests:
    - {at_step: 50, p: 2400, q: -150, dry_run: true, note: "certify a split, apply nothing"}
    - {at_step: 100, p: 2400, q: -150, note: "commit it (two phases)"}
    - {at_step: 250, p: 30000, q: 0, note: "not achievable: the largest total on the segment"}
    - {at_step: 300, p: 1200, q: 50, note: "commit a smaller total"}
    - {at_step: 420, p: 3500, q: 0, plan: true,
       note: "no one-step split reaches it: committed with plans (each admission plans its share)"}
