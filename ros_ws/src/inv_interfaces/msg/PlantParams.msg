# Plant parameters a certificate was computed with (inv_core.PlantParams).
float64 r        # filter resistance, ohm
float64 l        # filter inductance, H
float64 omega    # grid angular frequency, rad/s
float64 vg_min   # grid voltage magnitude bounds, V
float64 vg_max
float64 u_min    # inverter output voltage magnitude limits, V
float64 u_max
