"""The PX4-like MAVLink vehicle: modes, parameters, missions, faults, the vehicle, fleets."""
