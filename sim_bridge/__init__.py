"""Software-in-the-loop bridge: vehicle, slung load, wind and a PX4-like autopilot over MAVLink/UDP."""
