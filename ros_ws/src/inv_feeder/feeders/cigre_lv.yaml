# CIGRE LV benchmark (pandapower.networks.create_cigre_network_lv: 20 kV external grid, three
# 20/0.4 kV transformers feeding a residential, an industrial and a commercial feeder) with
# six inverters. Its lines carry the placeholder max_i_ka = 1.0 kA: the ampacities below are
# typical values for the conductor types of each std_type (UG: underground cable, OH:
# overhead line), chosen for this demo, not taken from the CIGRE report.
feeder:
  name: cigre-lv
  network: create_cigre_network_lv
  slack_vm_pu: 1.03
  limits:
    vm_pu: [0.94, 1.06]
    line_loading_percent: 100.0
    trafo_loading_percent: 100.0
    line_max_i_ka: {UG1: 0.36, UG2: 0.27, UG3: 0.20, OH1: 0.31, OH2: 0.17, OH3: 0.14}
  loads:
    factor: [0.2, 0.6]
    start: 0.4
    sigma: 0.005
    seed: 7
  inverters:
    - {name: inv1, bus: Bus R11, units: 2}
    - {name: inv2, bus: Bus R15, units: 2}
    - {name: inv3, bus: Bus R17, units: 2}
    - {name: inv4, bus: Bus R18, units: 2}
    - {name: inv5, bus: Bus C12, units: 2}
    - {name: inv6, bus: Bus C17, units: 2}
