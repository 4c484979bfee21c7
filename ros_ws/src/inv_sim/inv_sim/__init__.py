"""inv_sim: Exact-ZOH inverter simulator node."""
