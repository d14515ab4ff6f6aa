"""The emulated world: physics, scenarios, and (later) the PX4-like MAVLink vehicle."""
