"""An emulated autopilot that behaves like PX4 on the wire, flying the bridge's plant.

What it does, in MAVLink terms (the facts are in the design notes on MAVLink):

* HEARTBEAT at 1 Hz from (system_id, component_id): MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode with
  CUSTOM_MODE_ENABLED (and SAFETY_ARMED when armed), custom_mode = main << 16 | sub << 24. The load is a
  second component (``autopilot.load_component_id``) with its own 1 Hz HEARTBEAT (MAV_TYPE_GENERIC,
  MAV_AUTOPILOT_INVALID), its ODOMETRY and a WINCH_STATUS carrying the cable's length |P - p| and its true
  tension (in kg of force, as the message defines it: tension_n / 9.81).
* Telemetry at ``autopilot.telemetry_hz`` (each message's rate can be changed with SET_MESSAGE_INTERVAL):
  LOCAL_POSITION_NED, ATTITUDE_QUATERNION, ODOMETRY (frame LOCAL_NED, child BODY_FRD: the velocity is in
  body axes), all stamped with the bridge's boot clock (time_boot_ms / time_usec). SYS_STATUS,
  EXTENDED_SYS_STATE and SYSTEM_TIME at 1 Hz; HOME_POSITION and AUTOPILOT_VERSION on request
  (MAV_CMD_REQUEST_MESSAGE 512, REQUEST_AUTOPILOT_CAPABILITIES 520, GET_HOME_POSITION 410). TIMESYNC
  requests (tc1 = 0) are answered with tc1 = the boot clock in ns and ts1 echoed.
* Commands (COMMAND_LONG or COMMAND_INT, each answered by COMMAND_ACK addressed to the sender): arm/disarm
  (400), NAV_LAND (21, a switch to AUTO.LAND), DO_SET_MODE (176; SET_MODE too, without an ack, as PX4):
  OFFBOARD (main 6) only while setpoints stream at >= 2 Hz; AUTO.LOITER (4/3) holds the position; AUTO.LAND
  (4/6) descends at ``LAND_SPEED_M_S``.
  Every rejection and every failsafe is also told in a STATUSTEXT.
* Setpoints as PX4 takes them: SET_ATTITUDE_TARGET with the attitude and thrust_body (normalised per axis by
  ``vehicle.max_thrust_n``; without THRUST_BODY_SET the collective thrust along -z body), and
  SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED: accelerations map to the force
  accel_mass_kg (a_sp - g); position/velocity targets go through the hold controller. FORCE_SET (512) is
  refused unless ``autopilot.accept_force_setpoints`` (then afx, afy, afz are the force in N, NED).
* Offboard loss (PX4's COM_OF_LOSS_T = ``autopilot.offboard_loss_timeout_s``): in OFFBOARD with no valid
  setpoint for that long (boot clock), the ``autopilot.failsafe_action`` (hold or land, COM_OBL_RC_ACT 5 or 4)
  is taken.
* Parameters (:mod:`sim_bridge.parameters`): PARAM_REQUEST_LIST and PARAM_REQUEST_READ are answered with
  PARAM_VALUE of the parameters the emulator honours or reports, under PX4's names; PARAM_SET (a command:
  from the served system ids only) writes COM_OF_LOSS_T, COM_OBL_RC_ACT and a quadrotor's MC_* and MPC_*,
  honoured from the next step, and is answered with PARAM_VALUE of the value now held.
* SYS_STATUS as PX4 fills it from its health report (src/modules/mavlink/streams/SYS_STATUS.hpp): a subsystem
  is healthy unless a check reports it failing, enabled when present (or required and failing), and the
  pre-arm bit is healthy when arming is possible in the current mode. Present here: gyro, accelerometer,
  magnetometer, barometer, the attitude estimate (AHRS and attitude stabilisation) and the local position
  estimate (x/y position control); no battery (voltage UINT16_MAX, current and remaining -1, as PX4 reports
  a missing battery). PX4 never fills the geofence bit (so a ground station that reads a clear bit as a
  breach, like MAVProxy, announces "fence breach" against PX4); the emulator has no fence and nothing failing
  there, and by PX4's own rule (healthy unless reported) sets that health bit alone, not present, not enabled.

The vehicle (``vehicle.kind``, :mod:`sim_bridge.vehicle`) flies each step on what the mode and the setpoint
demand: the fully actuated one (the default) as an ideal force source whose attitude follows its setpoint
through a first-order response (``plant.attitude_time_constant_s``); the quadrotor as a rigid body with four
rotors behind PX4's multicopter chain (attitude and rate controllers, allocation, and for acceleration, hold
and land the acceleration -> thrust -> attitude mapping), with the mission's PX4 parameters. Only a quadrotor
takes rates-only SET_ATTITUDE_TARGET (attitude ignored: the body rates go to its rate loop); the fully
actuated vehicle refuses them. On a quadrotor, thrust_body's z component alone is used, as PX4 does on a
multicopter. Telemetry adds ATTITUDE (body rates also in ATTITUDE_QUATERNION and ODOMETRY) and, on a
quadrotor, ACTUATOR_OUTPUT_STATUS with the true rotor thrusts in newtons (actuator[0..3], PX4's quadx motor
order, ``active`` = 4), both at ``autopilot.telemetry_hz``.

Clock and flight: the boot clock advances one step (1/telemetry_hz, rounded to a whole microsecond) per
:meth:`Autopilot.tick`. The physics stays frozen at the mission's initial state until the vehicle is armed
and in OFFBOARD for the first time; t = 0 is the first step after that acknowledgement (the COMMAND_ACK that
completes it carries the boot time of t = 0 in ms in ``result_param2``; telemetry stamped T describes the
state at t = T - that time, and the first physics step waits, in lockstep, for the setpoint answering the
telemetry of t = 0). The sensor noise generator is re-seeded at t = 0, so a flight's noise does not depend
on how long the bridge waited before it. A disarm in flight is accepted (PX4 would refuse it without the
force flag) and freezes the simulation where it is: the emulator models no ground or crash. LAND descends
until the vehicle is disarmed. Deviations from PX4 are named here.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pymavlink.dialects.v20 import common as MAV

from offboard.kernel import frames
from offboard.kernel.mavlink import px4, setpoints
from offboard.kernel.mavlink.codec import Codec, FastType, FramePacker, parse_datagram, scan_fast
from offboard.kernel.mission import Mission
from offboard.kernel.model import GRAVITY_M_S2
from sim_bridge.parameters import Parameters, of_mission, retuned
from sim_bridge.plant import Plant, PlantError
from sim_bridge.vehicle import AttitudeDemand, Demand, ForceDemand, Quadrotor, RatesDemand, make_vehicle
from sim_bridge.vehicle import slerp, tilt_attitude  # noqa: F401 - re-exported
from sim_bridge.wind import WindModel

HOLD_KP_1_S2 = 2.0      # hold controller: a = kp (P_ref - P) + kd (V_ref - V), on the vehicle
HOLD_KD_1_S = 2.5
LAND_SPEED_M_S = 0.5
STREAM_MIN_HZ = 2.0      # OFFBOARD needs setpoints at least this often (PX4)
# Setpoints beyond these are refused (with a STATUSTEXT), not flown: finite but absurd values would drive the
# plant's state out of floating point (the ODE solver fails), and no vehicle flies them.
MAX_SETPOINT_ACCEL_M_S2 = 200.0    # ~20 g: an acceleration (or force / accel_mass_kg) setpoint
MAX_SETPOINT_SPEED_M_S = 100.0     # a velocity target
MAX_TARGET_DISTANCE_M = 1000.0     # a position target, from where the vehicle is
MAX_BODY_RATE_RAD_S = 100.0        # body rates (PX4's rate limits are ~4 rad/s)
THRUST_SLACK = 1e-3                # normalised thrust is -1..1; rounding beyond it is clipped, more refused
# Messages that command the vehicle: taken only from link.system_id and security.command_system_ids.
CONTROL_MESSAGES = frozenset(("COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_ATTITUDE_TARGET",
                              "SET_POSITION_TARGET_LOCAL_NED", "PARAM_SET"))
HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM = 473977420, 85455940, 488000   # PX4 SITL's default home
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255            # "1.15.0, official release"

MODE_OFFBOARD, MODE_HOLD, MODE_LAND = px4.MODE_OFFBOARD, px4.MODE_HOLD, px4.MODE_LAND

# SYS_STATUS: the subsystems the emulator has (PX4's health components gyro, accel, magnetometer,
# absolute_pressure, attitude_estimate (two bits) and local_position_estimate), and the other bits PX4 fills
# from its health report, healthy when no check fails (battery, motors, GPS, RC, logging, airspeed; the
# parachute, MAV_SYS_STATUS_RECOVERY_SYSTEM, in the extended fields).
SYS_STATUS_PRESENT = (MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                      | MAV.MAV_SYS_STATUS_SENSOR_3D_MAG | MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                      | MAV.MAV_SYS_STATUS_AHRS | MAV.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                      | MAV.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
SYS_STATUS_PX4_HEALTHY = (MAV.MAV_SYS_STATUS_SENSOR_BATTERY | MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                          | MAV.MAV_SYS_STATUS_SENSOR_GPS
                          | MAV.MAV_SYS_STATUS_SENSOR_RC_RECEIVER | MAV.MAV_SYS_STATUS_LOGGING
                          | MAV.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE)

# Messages streamed by default: id -> default rate ("tel" = autopilot.telemetry_hz), per component kind.
StreamRates = dict[int, float | str]
VEHICLE_STREAMS: StreamRates = {
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "tel", MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "tel",
    MAV.MAVLINK_MSG_ID_ODOMETRY: "tel", MAV.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0, MAV.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    MAV.MAVLINK_MSG_ID_HOME_POSITION: 0.0, MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION: 0.0,
    MAV.MAVLINK_MSG_ID_ATTITUDE: "tel", MAV.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: "tel"}  # the latter: rotors only
LOAD_STREAMS: StreamRates = {MAV.MAVLINK_MSG_ID_ODOMETRY: "tel", MAV.MAVLINK_MSG_ID_WINCH_STATUS: "tel"}
STATE_MESSAGES = {"vehicle": frozenset((MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, MAV.MAVLINK_MSG_ID_ODOMETRY,
                                        MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)),
                  "load": frozenset((MAV.MAVLINK_MSG_ID_ODOMETRY,))}
NAN21 = [math.nan] + [0.0] * 20   # covariance unknown
ODOMETRY = MAV.MAVLink_odometry_message
# frame_id LOCAL_NED, child_frame_id BODY_FRD, reset_counter, estimator_type, quality (in wire order)
ODOMETRY_TAIL = (MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_FRD, 0, MAV.MAV_ESTIMATOR_TYPE_NAIVE, 100)
ODOMETRY_CONSTANT = (*NAN21, *NAN21, *ODOMETRY_TAIL)   # what follows the pose and velocity, every time
WINCH_CONSTANT = (math.nan, math.nan, MAV.MAV_WINCH_STATUS_HEALTHY, 0)   # voltage, current, status, temperature
ZERO_OFFSET_Q = (0.0, 0.0, 0.0, 0.0)   # ATTITUDE_QUATERNION's repr_offset_q


RATE_IGNORE_BITS = (MAV.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,  # body roll, pitch, yaw rates ignored
                    MAV.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
                    MAV.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
ATTITUDE_IGNORE = MAV.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


def _clipped(x: float, y: float, z: float) -> tuple[float, float, float]:
    """The vector clipped to -1..1 per axis (a normalised thrust)."""
    return (-1.0 if x < -1.0 else 1.0 if x > 1.0 else x, -1.0 if y < -1.0 else 1.0 if y > 1.0 else y,
            -1.0 if z < -1.0 else 1.0 if z > 1.0 else z)


@dataclass(slots=True)
class Command:
    """The vehicle's current setpoint: a body thrust at an attitude (thrust_body) or a world force (one per setpoint
    taken: a record to treat as read-only)."""

    q_wxyz: tuple[float, float, float, float] | None = None   # attitude setpoint, FRD -> NED
    thrust_body: tuple[float, float, float] | None = None     # normalised, FRD
    force_ned_n: np.ndarray | None = None  # world force (acceleration and force setpoints)
    position_ned_m: np.ndarray | None = None   # position/velocity targets through the hold controller
    velocity_ned_m_s: np.ndarray | None = None
    rates_frd_rad_s: tuple[float, float, float] | None = None  # rates-only attitude setpoint (a quadrotor's rate loop)
    yaw_rate_rad_s: float = 0.0                # beside an attitude: PX4's yaw_sp_move_rate (a quadrotor)
    demand: AttitudeDemand | RatesDemand | None = None  # what the vehicle flies in OFFBOARD, for those two kinds


class Autopilot:
    """The emulated PX4 and its plant; the server feeds it messages and calls :meth:`tick` once per step.

    Every method returns the frames to send (bytes, already packed from the right component).
    """

    def __init__(self, mission: Mission, plant: Plant, wind: WindModel) -> None:
        """``plant`` at the mission's initial state (see :func:`sim_bridge.scenario.autopilot`), ``wind`` its winds."""
        ap = mission.autopilot
        self.mission = mission
        self.step_us = max(1, round(1e6 / ap.telemetry_hz))
        self.dt = self.step_us * 1e-6
        self.k = 0
        self.vehicle_codec = Codec(ap.system_id, ap.component_id)
        self.load_codec = Codec(ap.system_id, ap.load_component_id)
        vehicle_codec, load_codec = self.vehicle_codec, self.load_codec  # the telemetry's packers
        self._pack_local_position = FramePacker(vehicle_codec, MAV.MAVLink_local_position_ned_message)
        self._pack_attitude = FramePacker(vehicle_codec, MAV.MAVLink_attitude_quaternion_message, ZERO_OFFSET_Q)
        self._pack_euler = FramePacker(vehicle_codec, MAV.MAVLink_attitude_message)
        self._pack_rotors = FramePacker(vehicle_codec, MAV.MAVLink_actuator_output_status_message)
        self._pack_vehicle_odometry = FramePacker(vehicle_codec, ODOMETRY, ODOMETRY_CONSTANT)
        self._pack_load_odometry = FramePacker(load_codec, ODOMETRY, ODOMETRY_CONSTANT)
        self._pack_winch = FramePacker(load_codec, MAV.MAVLink_winch_status_message, WINCH_CONSTANT)
        self.plant, self.wind = plant, wind
        self.home_ned = frames.enu_to_ned(plant.vehicle_position_m)
        self.yaw_ned = frames.yaw_enu_to_ned(math.radians(mission.vehicle.yaw_deg))
        self.vehicle = make_vehicle(mission)
        self.params = Parameters(of_mission(mission), self._apply_param)
        self.rng = np.random.default_rng(mission.plant.noise_seed)
        self.armed = False
        self.mode = MODE_HOLD
        self.t0_k: int | None = None            # step of t = 0 (the first armed OFFBOARD)
        self.frozen = False                      # disarmed in flight
        self.command = Command()
        self.hold_ned: np.ndarray | None = None  # hold/land reference position
        self.setpoint_times_us: deque[int] = deque(maxlen=2)
        self.setpoint_stamp_ms = -1              # time_boot_ms of the latest valid setpoint
        self.telemetry_stamp_ms = -1             # time_boot_ms of the latest vehicle telemetry sent
        self._stamp_us = self._stamp_ms = 0      # the boot time the telemetry builders stamp (see _stamp)
        self.failsafe: str | None = None
        self.accepted_setpoints = 0
        self._refusals: dict[str, int] = {}      # reason -> boot us of its last STATUSTEXT (rate limit)
        self._periods = {"vehicle": self._default_periods(VEHICLE_STREAMS),
                         "load": self._default_periods(LOAD_STREAMS)}
        if self.vehicle.rotor_thrusts_n is None:  # no rotors, no rotor thrusts to report
            del self._periods["vehicle"][MAV.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS]
        self._update_state_streams()
        self._out: list[bytes] = []
        self._builders = self._make_builders()
        self._update_schedule()
        self._steps_per_s = max(1, round(1e6 / self.step_us))
        self._served = frozenset((mission.link.system_id, *mission.security.command_system_ids))
        self._vehicle_systems, self._vehicle_components = (0, ap.system_id), (0, ap.component_id)  # a setpoint's target
        self._handlers: dict[str, Callable[[MAV.MAVLink_message], None]] = {
            "COMMAND_LONG": self._on_command, "COMMAND_INT": self._on_command,
            "SET_ATTITUDE_TARGET": self._on_attitude_target, "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "SET_MODE": self._on_set_mode, "TIMESYNC": self._on_timesync, "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_REQUEST_READ": self._on_param_read, "PARAM_SET": self._on_param_set}
        cfg = mission.plant
        self._noise_sigma = np.repeat([[cfg.position_noise_m], [cfg.position_noise_m], [cfg.velocity_noise_m_s],
                                       [cfg.velocity_noise_m_s]], 3, axis=1)
        self._noisy_telemetry = cfg.position_noise_m > 0 or cfg.velocity_noise_m_s > 0

    # ---- clock -----------------------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """The vehicle's attitude, FRD -> NED quaternion (w, x, y, z)."""
        return self.vehicle.q

    @property
    def boot_us(self) -> int:
        return self.k * self.step_us

    @property
    def boot_ms(self) -> int:
        return self.boot_us // 1000

    @property
    def flying(self) -> bool:
        return self.t0_k is not None and self.k >= self.t0_k and not self.frozen

    @property
    def time_s(self) -> float:
        """Flight time t (0 until the flight starts)."""
        return 0.0 if self.t0_k is None else max(0, self.k - self.t0_k) * self.dt

    @property
    def mode_name(self) -> str:
        return px4.mode_name(self.mode)

    @property
    def t0_boot_ms(self) -> int | None:
        return None if self.t0_k is None else (self.t0_k * self.step_us) // 1000

    @property
    def offboard_flight(self) -> bool:
        """Flying, armed, in OFFBOARD: the phase the lockstep clock serves."""
        return self.flying and self.armed and self.mode == MODE_OFFBOARD

    def awaiting_setpoint(self) -> bool:
        """Lockstep gate: in offboard flight, and no setpoint yet answers the latest whole state sample."""
        return self.offboard_flight and self.setpoint_stamp_ms < self.telemetry_stamp_ms

    def answered(self) -> bool:
        """A setpoint has answered the latest whole state sample (its stamp echoed), in any phase."""
        return 0 < self.telemetry_stamp_ms <= self.setpoint_stamp_ms

    def _default_periods(self, streams: StreamRates) -> dict[int, int]:
        steps_per_s = 1e6 / self.step_us
        periods = {}
        for msg_id, rate in streams.items():
            hz = self.mission.autopilot.telemetry_hz if rate == "tel" else float(rate)
            periods[msg_id] = 0 if hz <= 0 else max(1, round(steps_per_s / hz))
        return periods

    # ---- output helpers --------------------------------------------------------------------------------------
    def _send(self, msg: MAV.MAVLink_message, load: bool = False) -> None:
        self._out.append((self.load_codec if load else self.vehicle_codec).frame(msg))

    def drain(self) -> list[bytes]:
        out, self._out = self._out, []
        return out

    def statustext(self, text: str, severity: int = MAV.MAV_SEVERITY_WARNING) -> None:
        self._send(MAV.MAVLink_statustext_message(severity, text[:50].encode()))

    def _refuse(self, reason: str, text: str) -> None:
        """STATUSTEXT for a refused setpoint, at most once a second per reason (setpoints come at 250 Hz)."""
        last = self._refusals.get(reason)
        if last is None or self.boot_us - last >= 1_000_000:
            self._refusals[reason] = self.boot_us
            self.statustext(text)

    def _ack(self, msg: MAV.MAVLink_message, result: int, load: bool = False, param2: int = 0) -> None:
        self._send(MAV.MAVLink_command_ack_message(msg.command, result, 0, param2, msg.get_srcSystem(),
                                                   msg.get_srcComponent()), load)

    # ---- incoming --------------------------------------------------------------------------------------------
    untrusted_commands = 0  # commands and setpoints refused for their sender's system id

    def handle(self, msg: MAV.MAVLink_message) -> list[bytes]:
        """Take one received message; return the frames it causes. Commands and setpoints are obeyed only from
        the system ids served (``link.system_id`` and ``security.command_system_ids``); others are counted."""
        kind = msg.get_type()
        if kind in CONTROL_MESSAGES and msg.get_srcSystem() not in self._served:
            self._untrusted(msg.get_srcSystem())
            return self.drain()
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(msg)
        return self.drain()

    def handle_frame(self, fast: FastType, data: bytes, start: int, end: int, mlen: int, incompat: int,
                     signed: bool) -> list[bytes]:
        """:meth:`handle` of the checked frame data[start:end] (:func:`offboard.kernel.mavlink.codec.scan_fast`'s
        type, payload length and incompatibility flags; ``signed``: the parser has a key): a SET_ATTITUDE_TARGET,
        every lockstep step's setpoint, is taken straight from its payload's values, any other message is decoded
        first. The same frames and the same state as :meth:`handle` of the decoded message."""
        if fast.msg_id != MAV.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            return self.handle(fast.decode(bytearray(data[start:end]), mlen, incompat, signed))
        source = data[start + 5]
        if source in self._served:
            self._attitude_target(fast.values(data, start, mlen))
        else:
            self._untrusted(source)
        return self.drain()

    def handle_datagram(self, parser: Codec, data: bytes) -> list[bytes]:
        """:meth:`handle` of every message of a datagram read with ``parser``; the frames they cause, in order. A
        datagram of fast frames only (every lockstep answer) is taken frame by frame from its bytes
        (:meth:`handle_frame`), anything else as pymavlink parses it. The bridge's server takes datagrams so too,
        counting each message for its link (:meth:`sim_bridge.server.Bridge._parse`)."""
        scanned, start = scan_fast(parser, data)
        frames: list[bytes] = []
        if scanned and start == len(data):
            signed = parser.signing.secret_key is not None
            for fast, begin, end, mlen, incompat in scanned:
                frames += self.handle_frame(fast, data, begin, end, mlen, incompat, signed)
            return frames
        for msg in parse_datagram(parser, data).messages:
            frames += self.handle(msg)
        return frames

    def _untrusted(self, system: int) -> None:
        self.untrusted_commands += 1
        self._refuse("sender", f"refused: system {system} is not served")

    def _for_vehicle(self, target_system: int, target_component: int) -> bool:
        return target_system in self._vehicle_systems and target_component in self._vehicle_components

    def _for_parameters(self, msg: MAV.MAVLink_message) -> bool:
        """PX4 answers parameter messages for its own system id exactly, its component or all (0)."""
        ap = self.mission.autopilot
        return msg.target_system == ap.system_id and msg.target_component in (0, ap.component_id)

    def _on_param_list(self, msg: MAV.MAVLink_message) -> None:
        if self._for_parameters(msg):
            for answer in self.params.all():
                self._send(answer)

    def _on_param_read(self, msg: MAV.MAVLink_message) -> None:
        if self._for_parameters(msg):
            self._send(self.params.read(msg))

    def _on_param_set(self, msg: MAV.MAVLink_message) -> None:
        if not self._for_parameters(msg):
            return
        result = self.params.set(msg)
        if result.outcome != "written":
            self.statustext(result.reason)
        if result.outcome == "unknown":
            self._send(self.params.error(msg))
        elif result.parameter is not None and result.outcome != "ignored":
            self._send(self.params.message(result.parameter))

    def _apply_param(self, name: str, value: float) -> bool:
        """A PARAM_SET takes effect: the quadrotor's chain is retuned (COM_* are read from the table where used)."""
        if not name.startswith(("MC_", "MPC_")):
            return True
        vehicle = self.vehicle
        if not isinstance(vehicle, Quadrotor):
            return False
        tuned = retuned(vehicle.px4, name, value)
        if tuned is None:
            return False
        vehicle.retune(tuned)
        return True

    def _on_timesync(self, msg: MAV.MAVLink_message) -> None:
        if msg.tc1 == 0:
            self._send(MAV.MAVLink_timesync_message(self.boot_us * 1000, msg.ts1))

    def _on_set_mode(self, msg: MAV.MAVLink_message) -> None:
        if msg.target_system in (0, self.mission.autopilot.system_id):
            self._set_mode(msg.base_mode, (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)

    def _on_command(self, msg: MAV.MAVLink_message) -> None:
        ap = self.mission.autopilot
        if msg.target_system not in (0, ap.system_id):
            return
        to_load = msg.target_component == ap.load_component_id
        if not (to_load or msg.target_component in (0, ap.component_id)):
            return
        command = msg.command
        if command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(msg, self._set_interval(int(msg.param1), msg.param2, msg.target_component), to_load)
        elif command == MAV.MAV_CMD_REQUEST_MESSAGE:
            self._request_message(msg, int(msg.param1), to_load)
        elif to_load:
            self._ack(msg, MAV.MAV_RESULT_UNSUPPORTED, True)
        elif command == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, MAV.MAV_RESULT_ACCEPTED)
            self._send(self._autopilot_version())
        elif command == MAV.MAV_CMD_GET_HOME_POSITION:
            self._ack(msg, MAV.MAV_RESULT_ACCEPTED)
            self._send(self._home_position())
        elif command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            self._arm(msg)
        elif command == MAV.MAV_CMD_NAV_LAND:  # PX4 takes it as a switch to AUTO.LAND (MAVSDK's action.land)
            self._enter(MODE_LAND)
            self._ack(msg, MAV.MAV_RESULT_ACCEPTED)
        elif command == MAV.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(int(msg.param1), int(msg.param2), int(msg.param3))
            self._ack(msg, result, param2=(self.t0_boot_ms or 0) if result == MAV.MAV_RESULT_ACCEPTED else 0)
        else:
            self._ack(msg, MAV.MAV_RESULT_UNSUPPORTED)
            self.statustext(f"command {command} not supported")

    def _arm(self, msg: MAV.MAVLink_message) -> None:
        if msg.param1 >= 0.5:
            self.armed = True
            self._maybe_start()
            self._ack(msg, MAV.MAV_RESULT_ACCEPTED, param2=self.t0_boot_ms or 0)
            return
        if self.flying:
            self.frozen = True
            self.statustext("disarmed in flight: simulation frozen", MAV.MAV_SEVERITY_CRITICAL)
        self.armed = False
        self._ack(msg, MAV.MAV_RESULT_ACCEPTED)

    def _set_mode(self, base_mode: int, main: int, sub: int) -> int:
        if not base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.statustext("mode change refused: base mode without custom mode")
            return MAV.MAV_RESULT_DENIED
        mode = (main, sub)
        if mode == MODE_OFFBOARD:
            if not self.streaming():
                self.statustext("offboard refused: no setpoint stream (>= 2 Hz)")
                return MAV.MAV_RESULT_DENIED
            self.mode, self.failsafe = mode, None
            self._maybe_start()
            return MAV.MAV_RESULT_ACCEPTED
        if mode in (MODE_HOLD, MODE_LAND):
            self._enter(mode)
            return MAV.MAV_RESULT_ACCEPTED
        self.statustext(f"mode {main}/{sub} not supported (OFFBOARD, HOLD, LAND)")
        return MAV.MAV_RESULT_UNSUPPORTED

    def _enter(self, mode: tuple[int, int]) -> None:
        self.mode = mode
        self.hold_ned = frames.enu_to_ned(self.plant.vehicle_position_m)

    def _maybe_start(self) -> None:
        if self.t0_k is None and self.armed and self.mode == MODE_OFFBOARD:
            self.t0_k = self.k + 1
            self.statustext(f"offboard flight started, t = 0 at {self.t0_boot_ms} ms", MAV.MAV_SEVERITY_INFO)

    def _set_interval(self, msg_id: int, interval_us: float, target_component: int) -> int:
        kinds = [kind for kind, periods in self._periods.items() if msg_id in periods
                 and (target_component == 0 or (kind == "load") == (target_component
                                                                     == self.mission.autopilot.load_component_id))]
        if not kinds:
            return MAV.MAV_RESULT_UNSUPPORTED
        for kind in kinds:
            if interval_us < 0:
                period = 0
            elif interval_us == 0:
                period = self._default_periods(VEHICLE_STREAMS if kind == "vehicle" else LOAD_STREAMS)[msg_id]
            else:
                period = max(1, round(interval_us / self.step_us))
            self._periods[kind][msg_id] = period
        self._update_state_streams()
        self._update_schedule()
        return MAV.MAV_RESULT_ACCEPTED

    def _request_message(self, msg: MAV.MAVLink_message, msg_id: int, to_load: bool) -> None:
        build = self._builders["load" if to_load else "vehicle"].get(msg_id)
        if build is None:
            self._ack(msg, MAV.MAV_RESULT_UNSUPPORTED, to_load)
            return
        self._ack(msg, MAV.MAV_RESULT_ACCEPTED, to_load)
        self._stamp()
        self._out.append(build())

    # ---- setpoints -------------------------------------------------------------------------------------------
    def streaming(self) -> bool:
        """Valid setpoints arrive at >= 2 Hz: the last two within 1/2 s of each other, the last within 1/2 s."""
        if len(self.setpoint_times_us) < 2:
            return False
        period_us = 1e6 / STREAM_MIN_HZ
        first, last = self.setpoint_times_us
        return last - first <= period_us and self.boot_us - last <= period_us

    def _accept(self, command: Command, time_boot_ms: int) -> None:
        self.command = command
        self.accepted_setpoints += 1
        self.setpoint_times_us.append(self.boot_us)
        if time_boot_ms > self.setpoint_stamp_ms:
            self.setpoint_stamp_ms = time_boot_ms

    def _on_attitude_target(self, msg: MAV.MAVLink_message) -> None:
        """A SET_ATTITUDE_TARGET message object: its fields as floats, in wire order (thrust_body zero if the
        message has none)."""
        q, thrust_body = msg.q, getattr(msg, "thrust_body", (0.0, 0.0, 0.0))
        self._attitude_target((msg.time_boot_ms, float(q[0]), float(q[1]), float(q[2]), float(q[3]),
                               float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate),
                               float(msg.thrust), msg.target_system, msg.target_component, msg.type_mask,
                               float(thrust_body[0]), float(thrust_body[1]), float(thrust_body[2])))

    def _attitude_target(self, values: Sequence[Any]) -> None:
        """SET_ATTITUDE_TARGET from its payload's values (wire order, q flattened, thrust_body last:
        :meth:`offboard.kernel.mavlink.codec.FastType.values`): checked, then accepted or refused."""
        (time_boot_ms, qw, qx, qy, qz, roll, pitch, yaw, thrust, target_system, target_component, mask,
         tx, ty, tz) = values
        if target_system not in self._vehicle_systems or target_component not in self._vehicle_components:
            return
        rates_only = mask & ATTITUDE_IGNORE != 0
        if rates_only and not self.vehicle.takes_rates:
            self._refuse("rates", "attitude setpoint refused: attitude ignored")
            return
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not rates_only and not 0.5 <= norm < math.inf:  # not finite (or |q| beyond 1e154), or far from unit
            self._refuse("q", "attitude setpoint refused: bad quaternion")
            return
        x, y, z = (tx, ty, tz) if mask & px4.THRUST_BODY_SET else (0.0, 0.0, -thrust)
        isfinite = math.isfinite
        if not (isfinite(x) and isfinite(y) and isfinite(z)):
            self._refuse("thrust", "attitude setpoint refused: thrust not finite")
            return
        largest = 1.0 + THRUST_SLACK
        if abs(x) > largest or abs(y) > largest or abs(z) > largest:
            self._refuse("thrust_range", "attitude setpoint refused: thrust beyond -1..1")
            return
        if mask & setpoints.ATTITUDE_THRUST_MASK == setpoints.ATTITUDE_THRUST_MASK:  # no body rate (thrust_body's)
            roll = pitch = yaw = 0.0
        else:
            roll_ignored, pitch_ignored, yaw_ignored = RATE_IGNORE_BITS  # the ignored axes' rates are zero
            roll, pitch, yaw = (0.0 if mask & roll_ignored else roll, 0.0 if mask & pitch_ignored else pitch,
                                0.0 if mask & yaw_ignored else yaw)
            limit = MAX_BODY_RATE_RAD_S   # a finite rate beyond it (a non-finite one is refused, or ignored, below)
            if (abs(roll) > limit and isfinite(roll)) or (abs(pitch) > limit and isfinite(pitch)) \
                    or (abs(yaw) > limit and isfinite(yaw)):
                self._refuse("rates_range", f"setpoint refused: body rate above {MAX_BODY_RATE_RAD_S:g} rad/s")
                return
        thrust_body = _clipped(x, y, z)
        if rates_only:  # a quadrotor's rate loop: the body rates and the thrust
            if not (isfinite(roll) and isfinite(pitch) and isfinite(yaw)):
                self._refuse("rates_finite", "rates setpoint refused: rates not finite")
                return
            rates = (roll, pitch, yaw)
            self._accept(Command(rates_frd_rad_s=rates, thrust_body=thrust_body,
                                 demand=RatesDemand(rates, thrust_body)), time_boot_ms)
            return
        q = (qw / norm, qx / norm, qy / norm, qz / norm)
        yaw_rate = yaw if isfinite(yaw) else 0.0
        self._accept(Command(q_wxyz=q, thrust_body=thrust_body, yaw_rate_rad_s=yaw_rate,
                             demand=AttitudeDemand(q, thrust_body, yaw_rate)), time_boot_ms)

    def _on_position_target(self, msg: MAV.MAVLink_message) -> None:
        if not self._for_vehicle(msg.target_system, msg.target_component):
            return
        if msg.coordinate_frame != MAV.MAV_FRAME_LOCAL_NED:
            self._refuse("frame", f"setpoint refused: frame {msg.coordinate_frame} (use LOCAL_NED)")
            return
        mask = msg.type_mask
        accel = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        if mask & px4.FORCE_SET:
            if not self.mission.autopilot.accept_force_setpoints:
                self._refuse("force", "FORCE setpoint not supported")
                return
            if not np.all(np.isfinite(accel)) or np.linalg.norm(accel) > (
                    MAX_SETPOINT_ACCEL_M_S2 * self.mission.autopilot.accel_mass_kg):
                self._refuse("force_range", "FORCE setpoint refused: not finite or beyond reach")
                return
            self._accept(Command(force_ned_n=accel), msg.time_boot_ms)
            return
        use_accel = (mask & px4.ACCEL_IGNORE) == 0
        use_pos = (mask & px4.POSITION_IGNORE) == 0
        use_vel = (mask & px4.VELOCITY_IGNORE) == 0
        values = [accel] if use_accel else []
        position = np.array([msg.x, msg.y, msg.z], dtype=float) if use_pos else None
        velocity = np.array([msg.vx, msg.vy, msg.vz], dtype=float) if use_vel else None
        values += [v for v in (position, velocity) if v is not None]
        if not values or not all(np.all(np.isfinite(v)) for v in values):
            self._refuse("mask", f"setpoint refused: type mask {mask}")
            return
        here = frames.enu_to_ned(self.plant.vehicle_position_m)
        if (use_accel and np.linalg.norm(accel) > MAX_SETPOINT_ACCEL_M_S2) \
                or (velocity is not None and np.linalg.norm(velocity) > MAX_SETPOINT_SPEED_M_S) \
                or (position is not None and np.linalg.norm(position - here) > MAX_TARGET_DISTANCE_M):
            self._refuse("range", "setpoint refused: beyond the vehicle's reach")
            return
        if use_pos or use_vel:
            self._accept(Command(force_ned_n=setpoints.acceleration_ned_to_force(accel, self.mission.autopilot
                                                                           .accel_mass_kg) if use_accel else None,
                                 position_ned_m=position, velocity_ned_m_s=velocity), msg.time_boot_ms)
        else:
            self._accept(Command(force_ned_n=setpoints.acceleration_ned_to_force(accel, self.mission.autopilot
                                                                           .accel_mass_kg)), msg.time_boot_ms)

    # ---- one step ------------------------------------------------------------------------------------------
    def tick(self) -> list[bytes]:
        """Advance the clock one step (the physics too, once flying); return the frames due at the new time."""
        if self.flying:
            self._check_offboard_loss()
            demand = self._demand()
            w_load, w_vehicle = self.wind.forces(self.time_s)
            try:
                self.vehicle.step(self.dt, demand, self.plant, w_load, w_vehicle)
            except PlantError as exc:  # the emulated world cannot go on: freeze it, as a crash would, and say why
                self.frozen, self.failsafe = True, f"the emulated vehicle diverged: {exc}"
                self.statustext("emulated vehicle diverged: simulation frozen", MAV.MAV_SEVERITY_CRITICAL)
        elif self.mode == MODE_OFFBOARD:
            self._check_offboard_loss()
        self.k += 1
        if self.k == self.t0_k:  # the noise of a flight does not depend on how long the bridge waited for it
            self.rng = np.random.default_rng(self.mission.plant.noise_seed)
        self._telemetry()
        return self.drain()

    def _check_offboard_loss(self) -> None:
        if self.mode != MODE_OFFBOARD or not self.setpoint_times_us:
            return
        silence_s = (self.boot_us - self.setpoint_times_us[-1]) * 1e-6
        if silence_s > self.params.value(px4.COM_OF_LOSS_T):
            action = "land" if self.params.value(px4.COM_OBL_RC_ACT) == px4.OFFBOARD_LOSS_ACTIONS["land"] else "hold"
            self._enter(MODE_LAND if action == "land" else MODE_HOLD)
            self.failsafe = f"offboard setpoints lost for {silence_s:.2f} s"
            self.statustext(f"failsafe: setpoints lost, {action}", MAV.MAV_SEVERITY_CRITICAL)

    def _demand(self) -> Demand:
        """What the current mode and setpoint ask of the vehicle: in OFFBOARD an attitude or rates setpoint's demand
        (made with the setpoint), else the force of the mode (the hold controller reads the state now)."""
        demand = self.command.demand
        if demand is not None and self.mode == MODE_OFFBOARD:
            return demand
        return ForceDemand(self._world_force_ned())

    def _world_force_ned(self) -> np.ndarray:
        cmd = self.command
        if self.mode == MODE_OFFBOARD and cmd.position_ned_m is None and cmd.velocity_ned_m_s is None \
                and cmd.force_ned_n is not None:
            return cmd.force_ned_n
        P = frames.enu_to_ned(self.plant.vehicle_position_m)
        V = frames.enu_to_ned(self.plant.vehicle_velocity_m_s)
        if self.mode == MODE_OFFBOARD:
            feedforward = cmd.force_ned_n if cmd.force_ned_n is not None else np.zeros(3)
            accel = feedforward / self.mission.autopilot.accel_mass_kg
            if cmd.position_ned_m is not None:
                accel = accel + HOLD_KP_1_S2 * (cmd.position_ned_m - P)
            v_ref = cmd.velocity_ned_m_s if cmd.velocity_ned_m_s is not None else np.zeros(3)
            return setpoints.acceleration_ned_to_force(accel + HOLD_KD_1_S * (v_ref - V), self.mission.autopilot
                                                  .accel_mass_kg)
        reference = self.hold_ned if self.hold_ned is not None else P
        v_ref = np.zeros(3)
        if self.mode == MODE_LAND:
            reference = np.array([reference[0], reference[1], P[2]])
            v_ref = np.array([0.0, 0.0, LAND_SPEED_M_S])
        accel = HOLD_KP_1_S2 * (reference - P) + HOLD_KD_1_S * (v_ref - V)
        return setpoints.acceleration_ned_to_force(accel, self.mission.autopilot.accel_mass_kg)

    # ---- telemetry -------------------------------------------------------------------------------------------
    def _telemetry(self) -> None:
        self._noisy = None  # a new state: the sample a request between the steps drew is the previous one's
        if self.k % self._steps_per_s == 1 % self._steps_per_s:
            # The load's first: a ground station that keeps "the latest HEARTBEAT" (pymavlink's mavutil, so
            # MAVProxy) then reads the autopilot's, and its PX4 mode names keep working.
            self._send(self._load_heartbeat(), load=True)
            self._send(self._heartbeat())
        if not self._schedule:  # every stream switched off (the offline loop reads the plant instead)
            return
        self._stamp()
        vehicle_sent = load_sent = False
        k, out = self.k, self._out
        for load, period, build, state in self._schedule:
            if k % period == 0:
                out.append(build())
                if state:
                    if load:
                        load_sent = True
                    else:
                        vehicle_sent = True
        if self._complete_sample(vehicle_sent, load_sent):
            self.telemetry_stamp_ms = self._stamp_ms

    def _stamp(self) -> None:
        """The boot time (us, ms) the telemetry builders stamp their messages with: now's."""
        boot_us = self.boot_us
        self._stamp_us, self._stamp_ms = boot_us, boot_us // 1000

    def _complete_sample(self, vehicle_sent: bool, load_sent: bool) -> bool:
        """Whether this step's telemetry is a whole state sample (vehicle and load), the lockstep's unit.

        With the rates the peer asked for, a step that carries only part of the state (say the vehicle's
        ODOMETRY at 250 Hz while the load's comes at 50 Hz) is not waited for. When one body's state is
        switched off altogether, the other's alone makes the sample.
        """
        streams = self._state_streams
        return (vehicle_sent or load_sent) and (vehicle_sent or not streams["vehicle"]) \
            and (load_sent or not streams["load"])

    def _update_schedule(self) -> None:
        """The streamed messages in sending order (vehicle first): (is the load's, period, builder, carries the
        state)."""
        self._schedule = [(kind == "load", period, self._builders[kind][msg_id], msg_id in STATE_MESSAGES[kind])
                          for kind in ("vehicle", "load") for msg_id, period in self._periods[kind].items()
                          if period > 0]

    def _update_state_streams(self) -> None:
        self._state_streams = {kind: any(self._periods[kind].get(msg_id, 0) > 0 for msg_id in ids)
                               for kind, ids in STATE_MESSAGES.items()}

    def _make_builders(self) -> dict[str, dict[int, Callable[[], bytes]]]:
        """Per component, message id -> the frame of that message now (telemetry on the fast path)."""
        def vehicle(build: Callable[[], MAV.MAVLink_message]) -> Callable[[], bytes]:
            return lambda: self.vehicle_codec.frame(build())

        return {"load": {MAV.MAVLINK_MSG_ID_ODOMETRY: self._load_odometry, MAV.MAVLINK_MSG_ID_WINCH_STATUS: self._winch,
                         MAV.MAVLINK_MSG_ID_HEARTBEAT: lambda: self.load_codec.frame(self._load_heartbeat())},
                "vehicle": {MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
                            MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude,
                            MAV.MAVLINK_MSG_ID_ATTITUDE: self._attitude_euler,
                            MAV.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._rotor_thrusts,
                            MAV.MAVLINK_MSG_ID_ODOMETRY: self._vehicle_odometry,
                            MAV.MAVLINK_MSG_ID_SYS_STATUS: vehicle(self._sys_status),
                            MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: vehicle(self._extended_sys_state),
                            MAV.MAVLINK_MSG_ID_SYSTEM_TIME: vehicle(self._system_time),
                            MAV.MAVLINK_MSG_ID_HOME_POSITION: vehicle(self._home_position),
                            MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION: vehicle(self._autopilot_version),
                            MAV.MAVLINK_MSG_ID_HEARTBEAT: vehicle(self._heartbeat)}}

    def _load_heartbeat(self) -> MAV.MAVLink_message:
        return MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GENERIC, MAV.MAV_AUTOPILOT_INVALID, 0, 0,
                                             MAV.MAV_STATE_ACTIVE, 3)

    _noisy: tuple[list[float], list[float], list[float], list[float]] | None = None

    def measured(self) -> tuple[list[float], list[float], list[float], list[float]]:
        """(P, V, p, v) in NED with the plant's sensor noise, drawn once per step (shared by its messages)."""
        if self._noisy is None:
            y = self.plant.state
            if not self._noisy_telemetry:
                self._noisy = ([y[4], y[3], -y[5]], [y[10], y[9], -y[11]], [y[1], y[0], -y[2]], [y[7], y[6], -y[8]])
                return self._noisy
            z_ned = [y[1], y[0], -y[2], y[4], y[3], -y[5], y[7], y[6], -y[8], y[10], y[9], -y[11]]  # p, P, v, V
            z_ned = (np.array(z_ned) + (self.rng.normal(0.0, 1.0, (4, 3)) * self._noise_sigma).ravel()).tolist()
            self._noisy = (z_ned[3:6], z_ned[9:12], z_ned[0:3], z_ned[6:9])
        return self._noisy

    def _heartbeat(self) -> MAV.MAVLink_message:
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        main, sub = self.mode
        status = MAV.MAV_STATE_CRITICAL if self.failsafe else (MAV.MAV_STATE_ACTIVE if self.armed
                                                               else MAV.MAV_STATE_STANDBY)
        return MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, base,
                                             (main << 16) | (sub << 24), status, 3)

    def _local_position(self) -> bytes:
        P, V, _, _ = self.measured()
        return self._pack_local_position(self._stamp_ms, *P, *V)

    def _attitude(self) -> bytes:
        vehicle = self.vehicle
        return self._pack_attitude(self._stamp_ms, *vehicle.q_values, *vehicle.rates_values)

    def _attitude_euler(self) -> bytes:
        """ATTITUDE: roll, pitch, yaw (z-y-x, NED) and the body rates (FRD), rad and rad/s."""
        vehicle = self.vehicle
        return self._pack_euler(self._stamp_ms, *vehicle.euler, *vehicle.rates_values)

    def _rotor_thrusts(self) -> bytes:
        """ACTUATOR_OUTPUT_STATUS carrying the true rotor thrusts, N (actuator[0..3], PX4 quadx motor order)."""
        thrusts = self.vehicle.rotor_thrusts_n
        values = [] if thrusts is None else thrusts.tolist()
        return self._pack_rotors(self._stamp_us, len(values), *values, *[0.0] * (32 - len(values)))

    def _vehicle_odometry(self) -> bytes:
        """ODOMETRY of the vehicle: LOCAL_NED pose, velocity in BODY_FRD (the child frame)."""
        P, V, _, _ = self.measured()
        vehicle = self.vehicle
        return self._pack_vehicle_odometry(self._stamp_us, *P, *vehicle.q_values, *vehicle.to_body(V),
                                           *vehicle.rates_values)

    def _load_odometry(self) -> bytes:
        """The load as a point mass: identity attitude, so its body-frame velocity is its NED velocity."""
        _, _, p, v = self.measured()
        return self._pack_load_odometry(self._stamp_us, *p, 1.0, 0.0, 0.0, 0.0, *v, 0.0, 0.0, 0.0)

    def _winch(self) -> bytes:
        """The true cable: distance |P - p|, its rate, and the tension (kg of force, the message's unit)."""
        y = self.plant.state
        rx, ry, rz = y[3] - y[0], y[4] - y[1], y[5] - y[2]
        distance = math.sqrt(rx * rx + ry * ry + rz * rz)
        speed = (rx * (y[9] - y[6]) + ry * (y[10] - y[7]) + rz * (y[11] - y[8])) / max(distance, 1e-9)
        return self._pack_winch(self._stamp_us, distance, speed, self.plant.tension_n / GRAVITY_M_S2)

    def _sys_status(self) -> MAV.MAVLink_message:
        """SYS_STATUS as PX4 fills it (see the module docstring): the present subsystems present, enabled and
        healthy; every other subsystem PX4 reports healthy (nothing fails), the geofence's too; no battery."""
        present = SYS_STATUS_PRESENT
        health = present | SYS_STATUS_PX4_HEALTHY | MAV.MAV_SYS_STATUS_GEOFENCE | MAV.MAV_SYS_STATUS_PREARM_CHECK
        return MAV.MAVLink_sys_status_message(present, present, health, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0,
                                              0, 0, MAV.MAV_SYS_STATUS_RECOVERY_SYSTEM)

    def _extended_sys_state(self) -> MAV.MAVLink_message:
        if self.mode == MODE_LAND and self.flying:
            landed = MAV.MAV_LANDED_STATE_LANDING
        else:
            landed = MAV.MAV_LANDED_STATE_IN_AIR if self.flying else MAV.MAV_LANDED_STATE_ON_GROUND
        return MAV.MAVLink_extended_sys_state_message(MAV.MAV_VTOL_STATE_UNDEFINED, landed)

    def _system_time(self) -> MAV.MAVLink_message:
        return MAV.MAVLink_system_time_message(0, self.boot_ms)

    def _home_position(self) -> MAV.MAVLink_message:
        return MAV.MAVLink_home_position_message(HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM, *map(float, self.home_ned),
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.boot_us)

    def _autopilot_version(self) -> MAV.MAVLink_message:
        caps = (MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        return MAV.MAVLink_autopilot_version_message(caps, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                     0, 0, 0x5155_4C4F_4144 + self.mission.autopilot.system_id)
