"""inv_bringup: In-process runner, scenarios, recorder, replay and operator CLI."""
