# A fleet of three inverters with different filters, grid-voltage bounds and limits
# (docs/fleet.md). Each inverter's suite runs in the namespace /<name>.
fleet:
  name: feeder-3
  ts: 0.001
  inverters:
    - name: inv1                      # paper Table I, the shipped gain
      grid: {kind: random_walk, vg: 110.0, sigma: 0.05, seed: 1}
    - name: inv2                      # a longer line: more R and L
      plant: {r: 0.18, l: 0.005}
      hold: [200.0, 0.0]
      x0: [200.0, 0.0]
      grid: {kind: sine, vg: 110.0, amplitude: 2.0, frequency: 1.0}
    - name: inv3                      # a stiffer grid, a wider voltage window
      plant: {r: 0.10, l: 0.0035, vg_min: 106.0, vg_max: 114.0, u_min: 104.0, u_max: 116.0}
      gain: [[0.0288, 0.0937], [0.0978, 0.3207]]
      grid: {kind: constant, vg: 110.0}
