"""BLE in: the DWM1001 Location Data codec, BLE transports, live acquisition and notification decoding."""
