"""inv_controller: State-feedback controller node."""
