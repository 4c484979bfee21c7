# A fleet of four inverters on one feeder (docs/fleet.md).
fleet:
  name: feeder-4
  inverters:
    - name: inv1
      grid: {kind: random_walk, vg: 110.0, sigma: 0.05, seed: 1}
    - name: inv2
      plant: {r: 0.15, l: 0.0045}
      grid: {kind: random_walk, vg: 110.0, sigma: 0.05, seed: 2}
    - name: inv3
      plant: {r: 0.10, l: 0.0038, u_max: 116.0}
      grid: {kind: random_walk, vg: 110.0, sigma: 0.05, seed: 3}
    - name: inv4
      plant: {r: 0.20, l: 0.005, vg_min: 106.0, vg_max: 114.0}
      gain: [0.0, 0.0, 0.0, 0.0]      # feedforward only (K = 0)
      grid: {kind: constant, vg: 110.0}
