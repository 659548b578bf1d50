"""formations: formation geometry, slot assignment, ruckig trajectories, setpoint streaming."""
