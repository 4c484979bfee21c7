"""inv_admission: Setpoint admission: the achievability certificate and its service node."""
