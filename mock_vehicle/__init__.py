"""The emulated world: physics (power, wind, battery, charging, PX4's battery failsafe), scenarios,
and the PX4-like MAVLink vehicle and fleet (`mock_vehicle.px4`)."""
