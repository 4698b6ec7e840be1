"""The autopilot: the PX4-style MAVLink shim, its services and its control cascade."""
