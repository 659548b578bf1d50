"""sitl: simulated DWM1001 radios, an emulated gatttool, mock MAVLink vehicles, scenarios."""
