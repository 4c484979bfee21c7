"""inv_admission: Setpoint admission: the admission core (request -> certificate -> scheduled setpoint) and its service node. The certificate itself is inv_certificate."""
