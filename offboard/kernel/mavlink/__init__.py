"""MAVLink as both sides of the link speak it: the codec (pymavlink's v20 dialect with PX4's thrust_body
extension), PX4's vocabulary (modes, type masks), the conversion between the paper's force and what goes on the
wire, the telemetry decoders and the link URLs. Shared by the offboard app and the SITL bridge; no I/O."""
