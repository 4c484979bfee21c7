# Default demo scenario: ./run demo [this file]
# Lockstep simulator at 1 kHz, V_G a seeded random walk inside its bounds. The
# scripted operator holds the simulator at each `at_step`, sends the request
# through the admission service, and lets it run on.
name: default
ts: 0.001               # s, control period = simulation step
steps: 4000             # total simulated steps
gain: config            # 'config' = ros_ws/src/inv_core/inv_core/controller.yaml, or [[a, b], [c, d]]
lead_steps: 20          # steps from the latest measurement to the switch
x0: [0.0, 0.0]          # W, var
grid:                   # simulator grid.* parameters
  kind: random_walk
  vg: 110.0             # V, start
  sigma: 0.4            # V per step, reflected into [vg_min, vg_max]
  seed: 7
requests:
  - {at_step: 200, p: 500.0, q: 0.0, note: "admissible from the origin"}
  - {at_step: 800, p: 900.0, q: 100.0, note: "the paper's [900, 100]"}
  - {at_step: 1400, p: 3300.0, q: -525.0, note: "steady state admissible, transient from here is not"}
  - {at_step: 1400, p: suggestion, q: suggestion, note: "the operator follows the suggestion"}
  - {at_step: 2200, p: .nan, q: 0.0, note: "invalid (NaN)"}
  - {at_step: 2400, p: 3000.0, q: -611.0, mode: steady, dry_run: true, note: "steady mode: necessary only, dry run"}
  - {at_step: 2600, p: 500.0, q: 0.0, mode: paper, dry_run: true, note: "the paper's S-lemma test"}
  - {at_step: 2800, p: 1200.0, q: 300.0, note: "the paper's [1200, 300]"}
  - {at_step: 3000, p: 8000.0, q: -3000.0, note: "steady state admissible, rejected as one step"}
  - {at_step: 3000, p: 8000.0, q: -3000.0, plan: true, note: "the same target reached with a certified plan"}
