# Kerber rural cable network 1 (pandapower.networks.create_kerber_landnetz_kabel_1: one
# 0.1 MVA transformer, two cable feeders, eight 8 kW loads) with four inverters on the
# long feeder. Its lines carry real ampacities (NAYY cables); none is overridden.
feeder:
  name: kerber-landnetz-kabel-1
  network: create_kerber_landnetz_kabel_1
  limits:
    vm_pu: [0.94, 1.06]
  loads:
    factor: [0.1, 1.0]
    start: 0.5
    sigma: 0.01
    seed: 3
  inverters:
    - {name: inv1, bus: loadbus_1_2}
    - {name: inv2, bus: loadbus_1_4}
    - {name: inv3, bus: loadbus_1_6}
    - {name: inv4, bus: loadbus_2_2}
