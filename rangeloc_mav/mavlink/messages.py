"""MAVLink <-> SI conversion at the edge of the service. Pure: no I/O, no clocks.

Decoders turn pymavlink message objects into the core's types (metres, seconds, radians,
local NED, the sender's clock); encoders build pymavlink message objects that a
`MavCodec` packs. `MessageFilter` classifies every decoded message into one event or a
counted rejection reason: it is what stands between the link and the estimator, and what
the fuzz tests target. The reason strings are listed in docs/mavlink.md.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.estimation.measurements import RangeMeasurement, Rejection
from rangeloc_mav.guidance.law import wrap_angle

Flavour = Literal["px4", "ardupilot"]

UINT16_MAX = 0xFFFF
MAV_COMP_ID_AUTOPILOT1 = mavlink2.MAV_COMP_ID_AUTOPILOT1  # 1
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191

# Velocity + yaw, everything else ignored: what MAVSDK's set_velocity_ned sends (docs/mavsdk.md).
# Bits set: ignore x, y, z (0-2), ignore afx, afy, afz (6-8), ignore yaw_rate (11).
VELOCITY_YAW_TYPE_MASK = 0x09C7

# A rejected range uses the estimator's rejection type so both can be counted alike.
RangeReject = Rejection

# --- ranges -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RangeSource:
    """Where target ranges come from: DISTANCE_SENSOR from this system/component with this id."""

    system_id: int = 1
    component_id: int = 158
    sensor_id: int = 7

    def sent(self, msg: Any) -> bool:
        """This source's DISTANCE_SENSOR (any sensor id of its component): what locks a radio's link."""
        return (msg.get_type() == "DISTANCE_SENSOR"
                and (msg.get_srcSystem(), msg.get_srcComponent()) == (self.system_id, self.component_id))

    @property
    def label(self) -> str:
        return f"sys{self.system_id}/comp{self.component_id}/id{self.sensor_id}"


def range_from_distance_sensor(
    msg: Any, source: RangeSource, default_sigma_m: float | None = None, *, use_covariance: bool = True
) -> RangeMeasurement | RangeReject:
    """DISTANCE_SENSOR -> RangeMeasurement (m, s of the sender's boot clock) or a reason.

    sigma: sqrt(covariance cm^2) / 100 m; covariance 0 or 255 means unknown and gives
    `default_sigma_m` (None: the estimator's configured default). use_covariance=False
    ignores the field (some radios fill it with something that is not their noise: the
    fixture radio sends 100 or 1 while its noise is 1 m).
    """
    time_s = _boot_time_s(msg)
    if msg.get_type() != "DISTANCE_SENSOR":
        return RangeReject(time_s, "not DISTANCE_SENSOR", math.nan)
    if msg.get_srcSystem() != source.system_id:
        return RangeReject(time_s, "wrong system", math.nan)
    if msg.get_srcComponent() != source.component_id or msg.id != source.sensor_id:
        return RangeReject(time_s, "other sensor", math.nan)
    d = int(msg.current_distance)
    if d == UINT16_MAX:
        return RangeReject(time_s, "no reading (UINT16_MAX)", float(d))
    if d == 0:
        return RangeReject(time_s, "zero distance", 0.0)
    if d < int(msg.min_distance):
        return RangeReject(time_s, "below min_distance", d / 100.0)
    if d > int(msg.max_distance):
        return RangeReject(time_s, "above max_distance", d / 100.0)
    cov = int(msg.covariance)
    sigma = math.sqrt(cov) / 100.0 if use_covariance and cov not in (0, 255) else default_sigma_m
    return RangeMeasurement(time_s=time_s, range_m=d / 100.0, sigma_m=sigma, source=source.label)


def _boot_time_s(msg: Any) -> float:
    t = getattr(msg, "time_boot_ms", None)
    return t / 1000.0 if isinstance(t, int) else math.nan


# --- own position -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PositionSample:
    """The vehicle's local NED position (m) and velocity (m/s) at time_s (autopilot boot clock)."""

    time_s: float
    north: float
    east: float
    down: float
    vn: float
    ve: float
    vd: float


def position_from_local_position_ned(msg: Any) -> PositionSample | None:
    """LOCAL_POSITION_NED -> PositionSample, or None when any field is NaN or infinite."""
    s = PositionSample(
        msg.time_boot_ms / 1000.0, float(msg.x), float(msg.y), float(msg.z),
        float(msg.vx), float(msg.vy), float(msg.vz),
    )
    if not all(map(math.isfinite, (s.north, s.east, s.down, s.vn, s.ve, s.vd))):
        return None
    return s


# --- vehicle status and modes -----------------------------------------------------------------

PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
                  8: "RATTITUDE"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                      8: "FOLLOW_TARGET", 9: "PRECLAND"}
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LOITER = 3
# HEARTBEAT.type of the ArduCopter firmware's frames (multirotors, helicopters, coaxial/single)
ARDUCOPTER_TYPES = frozenset({
    mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_TYPE_COAXIAL, mavlink2.MAV_TYPE_HELICOPTER,
    mavlink2.MAV_TYPE_HEXAROTOR, mavlink2.MAV_TYPE_OCTOROTOR, mavlink2.MAV_TYPE_TRICOPTER,
    mavlink2.MAV_TYPE_DODECAROTOR, mavlink2.MAV_TYPE_DECAROTOR,
})
# Copter numbering; other ArduPilot vehicle types number their modes differently.
ARDUCOPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 15: "AUTOTUNE", 16: "POSHOLD",
                    17: "BRAKE", 18: "THROW", 21: "SMART_RTL", 27: "AUTO_RTL"}
ARDUCOPTER_GUIDED = 4
ARDUCOPTER_LOITER = 5

_FLAVOUR_OF_AUTOPILOT: dict[int, Flavour] = {
    mavlink2.MAV_AUTOPILOT_PX4: "px4",
    mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
}


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    """What the autopilot's HEARTBEAT says."""

    flavour: Flavour
    custom_mode: int
    mode_name: str
    armed: bool
    system_status: int


def px4_mode_name(custom_mode: int) -> str:
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"PX4_MODE_{main}_{sub}"
    if main == PX4_MAIN_AUTO:
        return f"AUTO_{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
    return name


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def mode_name(flavour: Flavour, custom_mode: int) -> str:
    if flavour == "px4":
        return px4_mode_name(custom_mode)
    return ARDUCOPTER_MODES.get(custom_mode, f"MODE_{custom_mode}")


def heartbeat_reject_reason(msg: Any, autopilot_system: int) -> str | None:
    """Why this HEARTBEAT is not the configured autopilot's, or None when it is."""
    if msg.get_srcSystem() != autopilot_system:
        return "wrong system"
    if msg.get_srcComponent() != MAV_COMP_ID_AUTOPILOT1:
        return "wrong component"
    if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
        return "heartbeat not from an autopilot"
    if msg.autopilot not in _FLAVOUR_OF_AUTOPILOT:
        return "unsupported autopilot"
    if _FLAVOUR_OF_AUTOPILOT[msg.autopilot] == "ardupilot" and msg.type not in ARDUCOPTER_TYPES:
        # ArduPilot numbers its modes per vehicle: 4 is Copter's GUIDED but Plane's ACRO and
        # Rover's HOLD, and GUIDED is 15 there. Only Copter's table is known here.
        return "ArduPilot vehicle that is not a copter"
    return None


def vehicle_status_from_heartbeat(msg: Any, autopilot_system: int) -> VehicleStatus | None:
    """HEARTBEAT -> VehicleStatus, only from the configured autopilot (system, component 1, PX4/ArduPilot).

    Ground-station heartbeats (system 255) and companions' own (component 191, autopilot
    INVALID) return None: both routes carry them and they must not count as the vehicle's.
    """
    if msg.get_type() != "HEARTBEAT" or heartbeat_reject_reason(msg, autopilot_system) is not None:
        return None
    flavour = _FLAVOUR_OF_AUTOPILOT[msg.autopilot]
    custom = int(msg.custom_mode)
    return VehicleStatus(
        flavour=flavour,
        custom_mode=custom,
        mode_name=mode_name(flavour, custom),
        armed=bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
        system_status=int(msg.system_status),
    )


def is_offboard_mode(status: VehicleStatus | None) -> bool:
    """True in the mode the service may command in: PX4 OFFBOARD, ArduPilot GUIDED."""
    if status is None:
        return False
    if status.flavour == "px4":
        return (status.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
    return status.custom_mode == ARDUCOPTER_GUIDED


# --- encoders ---------------------------------------------------------------------------------


def command_long(
    target_system: int, target_component: int, command: int, *params: float, confirmation: int = 0
) -> Any:
    """COMMAND_LONG with up to 7 params (missing ones are 0)."""
    if len(params) > 7:
        raise ValueError("COMMAND_LONG has 7 params")
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink2.MAVLink_command_long_message(target_system, target_component, command, confirmation, *p)


def set_mode_command(flavour: Flavour, mode: str, target_system: int, target_component: int = 1) -> Any:
    """MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.

    PX4: param2 = main mode, param3 = sub mode ("OFFBOARD", "POSCTL", "AUTO_LOITER", ...).
    ArduPilot: param2 = custom mode (Copter names: "GUIDED", "LOITER", "BRAKE", ...).
    """
    base = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if flavour == "px4":
        main, sub = _px4_mode_numbers(mode)
        return command_long(target_system, target_component, mavlink2.MAV_CMD_DO_SET_MODE, base, main, sub)
    if flavour == "ardupilot":
        numbers = {v: k for k, v in ARDUCOPTER_MODES.items()}
        if mode not in numbers:
            raise ValueError(f"unknown ArduPilot Copter mode {mode!r}")
        return command_long(target_system, target_component, mavlink2.MAV_CMD_DO_SET_MODE, base,
                            numbers[mode])
    raise ValueError(f"unknown autopilot flavour {flavour!r}")


def _px4_mode_numbers(mode: str) -> tuple[int, int]:
    if mode.startswith("AUTO_"):
        subs = {v: k for k, v in PX4_AUTO_SUB_MODES.items()}
        if mode[5:] in subs:
            return PX4_MAIN_AUTO, subs[mode[5:]]
    mains = {v: k for k, v in PX4_MAIN_MODES.items()}
    if mode in mains and mode != "AUTO":
        return mains[mode], 0
    raise ValueError(f"unknown PX4 mode {mode!r}")


def offboard_mode_command(flavour: Flavour, target_system: int, target_component: int = 1) -> Any:
    """Enter the commandable mode: PX4 OFFBOARD, ArduPilot GUIDED."""
    mode = "OFFBOARD" if flavour == "px4" else "GUIDED"
    return set_mode_command(flavour, mode, target_system, target_component)


def hold_mode_command(flavour: Flavour, target_system: int, target_component: int = 1) -> Any:
    """Hold position: PX4 AUTO_LOITER (HOLD), ArduPilot LOITER."""
    return set_mode_command(flavour, "AUTO_LOITER" if flavour == "px4" else "LOITER", target_system,
                            target_component)


def arm_command(target_system: int, target_component: int = 1, arm: bool = True) -> Any:
    return command_long(target_system, target_component, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                        1.0 if arm else 0.0)


def takeoff_command(
    flavour: Flavour, target_system: int, target_component: int = 1, altitude_m: float = 10.0,
    amsl_m: float | None = None,
) -> Any:
    """MAV_CMD_NAV_TAKEOFF. ArduPilot: param7 = altitude above home (m).

    PX4 reads param7 as AMSL: pass amsl_m, or leave it None for NaN (PX4 then climbs to
    MIS_TAKEOFF_ALT); altitude_m is not used for PX4.
    """
    alt = altitude_m if flavour == "ardupilot" else (math.nan if amsl_m is None else amsl_m)
    nan = math.nan if flavour == "px4" else 0.0
    return command_long(target_system, target_component, mavlink2.MAV_CMD_NAV_TAKEOFF,
                        0.0, 0.0, 0.0, nan, nan, nan, alt)


def message_interval_command(
    msg_id: int, rate_hz: float, target_system: int = 1, target_component: int = 1
) -> Any:
    """MAV_CMD_SET_MESSAGE_INTERVAL: rate_hz > 0 streams at that rate, <= 0 stops the stream."""
    interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
    return command_long(target_system, target_component, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                        float(msg_id), interval_us)


def velocity_setpoint(
    time_boot_ms: int, target_system: int, target_component: int, vn: float, ve: float, vd: float, yaw: float,
) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 0x09C7: velocity (m/s) + yaw (rad).

    z is ignored with this mask, so altitude is held through vd (see altitude_hold_vd).
    Non-finite values raise ValueError: never a NaN setpoint.
    """
    values = (vn, ve, vd, yaw)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite setpoint {values}")
    yaw = wrap_angle(yaw)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, mavlink2.MAV_FRAME_LOCAL_NED,
        VELOCITY_YAW_TYPE_MASK, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, yaw, 0.0,
    )


def altitude_hold_vd(down: float, target_down: float, gain: float, max_vd: float) -> float:
    """Down velocity (m/s) from a P controller on altitude, clamped to +-max_vd.

    Used because type_mask 0x09C7 ignores position z. Non-finite inputs give 0.0 (do not
    climb or sink on bad data; the service stops commanding on stale data anyway).
    """
    vd = gain * (target_down - down)
    if not math.isfinite(vd):
        return 0.0
    return max(-max_vd, min(max_vd, vd))


def statustext(text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> Any:
    """STATUSTEXT; text is ASCII and cut to the 50 characters the field holds."""
    raw = text.encode("ascii", errors="replace")[:50]
    return mavlink2.MAVLink_statustext_message(severity, raw, 0, 0)


def heartbeat(mav_type: int = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, system_status: int = 4) -> Any:
    """The companion's HEARTBEAT: autopilot INVALID, so nobody mistakes it for the vehicle."""
    return mavlink2.MAVLink_heartbeat_message(mav_type, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                              system_status, 3)


# --- the service's own records in the tlog ----------------------------------------------------
# DEBUG_FLOAT_ARRAY (id 350) named RL_EST / RL_CMD; array_id is the layout version.
# time_usec carries the record's time (autopilot boot clock, us) exactly; data[0] repeats it
# as float32 seconds for tools that only show the array. Unused slots are NaN.

RL_EST = "RL_EST"
RL_CMD = "RL_CMD"
RECORD_LAYOUT_VERSION = 1
STATE_PREFIX = "RL_STATE "
_N_FLOATS = 58
_COV_INDEX = [(i, j) for i in range(4) for j in range(i, 4)]  # upper triangle, row-major

# RL_EST data: 0 time_s, 1 north, 2 east, 3 v_north, 4 v_east,
# 5..14 covariance of [n, e, vn, ve] upper triangle row-major (00 01 02 03 11 12 13 22 23 33),
# 15 healthy (0/1), 16 converged (0/1), 17 position_sigma_m, 18 range_sigma_m, 19 target_q
# (NaN in records written before it was added).
ESTIMATE_FIELDS = ("time_s", "north", "east", "vn", "ve", *(f"p{i}{j}" for i, j in _COV_INDEX),
                   "healthy", "converged", "position_sigma_m", "range_sigma_m", "target_q")

# RL_CMD data, in this order (NaN when not applicable).
DECISION_FIELDS = (
    "time_s",          # s, autopilot boot clock of the range that triggered the step
    "heading",         # rad, commanded course (0 = north, clockwise)
    "objective",       # J of the chosen heading
    "family",          # the decision's family: its index in guidance.law.Family (-1 unknown)
    "turn_limited",    # 1 when the max turn rate clipped the heading
    "det_fim",         # det of the Fisher information after the step
    "range_m",         # the range used by this step, m
    "vn", "ve", "vd",  # m/s, the commanded velocity
    "yaw",             # rad, the commanded yaw
    "observer_north", "observer_east", "observer_down",  # m, own position interpolated to time_s
    "state_code",      # the supervisor's state as a number (service-defined, -1 unknown)
)


def _record(name: str, time_s: float, values: list[float]) -> Any:
    data = [float(v) for v in values] + [math.nan] * (_N_FLOATS - len(values))
    time_usec = round(time_s * 1e6) if math.isfinite(time_s) and time_s >= 0 else 0
    return mavlink2.MAVLink_debug_float_array_message(time_usec, name.encode(), RECORD_LAYOUT_VERSION, data)


def estimate_record(est: Estimate) -> Any:
    """The target estimate as DEBUG_FLOAT_ARRAY "RL_EST" (layout: ESTIMATE_FIELDS)."""
    cov = np.asarray(est.covariance, dtype=float)
    values = [est.time_s, est.position[0], est.position[1], est.velocity[0], est.velocity[1]]
    values += [cov[i, j] for i, j in _COV_INDEX]
    values += [float(est.healthy), float(est.converged), est.position_sigma_m]
    values += [est.range_sigma_m, est.target_q]
    return _record(RL_EST, est.time_s, values)


@dataclass(frozen=True, slots=True)
class DecisionRecord:
    """One guidance decision as logged (fields as DECISION_FIELDS)."""

    time_s: float
    heading: float = math.nan
    objective: float = math.nan
    family: int = -1
    turn_limited: bool = False
    det_fim: float = math.nan
    range_m: float = math.nan
    vn: float = math.nan
    ve: float = math.nan
    vd: float = math.nan
    yaw: float = math.nan
    observer_north: float = math.nan
    observer_east: float = math.nan
    observer_down: float = math.nan
    state_code: int = -1


def decision_record(time_s: float, **fields: float) -> Any:
    """A guidance decision as DEBUG_FLOAT_ARRAY "RL_CMD"; keyword names as DecisionRecord."""
    d = DecisionRecord(time_s, **fields)  # type: ignore[arg-type]  # unknown names raise TypeError
    return _record(RL_CMD, time_s, [float(getattr(d, f)) for f in DECISION_FIELDS])


def _record_values(msg: Any, name: str) -> list[float] | None:
    if msg.get_type() != "DEBUG_FLOAT_ARRAY" or msg.name != name:
        return None
    return [float(v) for v in msg.data]


def decode_estimate_record(msg: Any) -> Estimate | None:
    """RL_EST -> Estimate (time from time_usec, exact), None for any other message."""
    v = _record_values(msg, RL_EST)
    if v is None:
        return None
    cov = np.zeros((4, 4))
    for k, (i, j) in enumerate(_COV_INDEX):
        cov[i, j] = cov[j, i] = v[5 + k]
    return Estimate(time_s=msg.time_usec / 1e6, position=(v[1], v[2]), velocity=(v[3], v[4]), covariance=cov,
                    healthy=v[15] > 0.5, converged=v[16] > 0.5,
                    range_sigma_m=v[18] if len(v) > 18 else math.nan,
                    target_q=v[19] if len(v) > 19 else math.nan)


def decode_decision_record(msg: Any) -> DecisionRecord | None:
    """RL_CMD -> DecisionRecord, None for any other message."""
    v = _record_values(msg, RL_CMD)
    if v is None:
        return None
    kw: dict[str, Any] = dict(zip(DECISION_FIELDS, v, strict=False))
    kw["time_s"] = msg.time_usec / 1e6
    kw["family"] = int(kw["family"]) if math.isfinite(kw["family"]) else -1
    kw["state_code"] = int(kw["state_code"]) if math.isfinite(kw["state_code"]) else -1
    kw["turn_limited"] = kw["turn_limited"] > 0.5
    return DecisionRecord(**kw)


def state_record(state: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> Any:
    """The supervisor state as STATUSTEXT "RL_STATE <state>" (also fit to send to the GCS)."""
    return statustext(STATE_PREFIX + state, severity)


def decode_state_record(msg: Any) -> str | None:
    if msg.get_type() != "STATUSTEXT" or not str(msg.text).startswith(STATE_PREFIX):
        return None
    return str(msg.text)[len(STATE_PREFIX):]


# --- the message filter -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RangeEvent:
    measurement: RangeMeasurement


@dataclass(frozen=True, slots=True)
class PositionEvent:
    """reset: the history before this sample must not be interpolated across (reboot or accepted jump)."""

    sample: PositionSample
    reset: bool = False


@dataclass(frozen=True, slots=True)
class StatusEvent:
    status: VehicleStatus


@dataclass(frozen=True, slots=True)
class CommandAckEvent:
    command: int
    result: int


@dataclass(frozen=True, slots=True)
class StatusTextEvent:
    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class Ignored:
    """From the autopilot, valid, but nothing the service uses (ATTITUDE, SYS_STATUS, ...)."""

    msg_type: str


@dataclass(frozen=True, slots=True)
class Rejected:
    reason: str
    msg_type: str


Event = RangeEvent | PositionEvent | StatusEvent | CommandAckEvent | StatusTextEvent | Ignored | Rejected

_AUTOPILOT_TYPES = frozenset({"HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_ACK", "STATUSTEXT"})


OUT_OF_ORDER_S = 1.0  # s a stamp may go back and be a late datagram, not a reboot
# s a stamp may go forward and be a gap (a recorded ArduPilot flight has a 22.6 s gap in its
# positions, 128 m flown); further is a new timeline or a bad stamp, and waits for confirmation
MAX_FORWARD_S = 60.0
CONFIRM_S = 5.0  # s after an unconfirmed jump within which the next sample confirms its timeline


@dataclass
class StampOrder:
    """The order of one stream's stamps (MessageFilter's time rules): `judge` says what a stamp is."""

    last: float | None = None
    pending: float | None = None  # an unconfirmed jump's stamp

    def judge(self, time_s: float) -> str:
        """'next' (in order), 'new timeline' (a jump the previous sample announced), or why it is
        dropped: 'duplicate', 'out of order', 'unconfirmed jump'."""
        if self.last is None:
            self.last = time_s
            return "next"
        step = time_s - self.last
        if 0.0 < step <= MAX_FORWARD_S:
            self.last, self.pending = time_s, None
            return "next"
        if step == 0.0:
            return "duplicate"
        if -OUT_OF_ORDER_S <= step < 0.0:
            return "out of order"
        if self.pending is not None and 0.0 < time_s - self.pending <= CONFIRM_S:
            self.last, self.pending = time_s, None
            return "new timeline"
        self.pending = time_s
        return "unconfirmed jump"


@dataclass
class MessageFilter:
    """Classify decoded messages against the configured ids; count everything by reason.

    Position jumps: a sample further than max_position_jump_m + max_speed_m_s * dt from the
    last accepted one is rejected ("position jump"). After jump_reset_after consecutive rejections the
    autopilot evidently moved its origin (EKF reset): the sample is accepted with reset=True.

    Time, per stream (positions; ranges; StampOrder): a sample stamped as the last one is a
    duplicate (a router with two paths, a resend) and one stamped up to OUT_OF_ORDER_S before it
    arrived out of order: both are rejected and counted. A stamp further back, or more than
    MAX_FORWARD_S ahead, starts a new timeline (an autopilot or radio reboot) only once the next
    sample confirms it; alone it is a stale or bad datagram ("unconfirmed jump"). A confirmed
    position is accepted with reset=True, a confirmed range passed on (the tracker restarts on
    time going back).
    """

    autopilot_system: int = 1
    autopilot_component: int = MAV_COMP_ID_AUTOPILOT1
    range_source: RangeSource = field(default_factory=RangeSource)
    own_system: int = 1
    own_component: int = MAV_COMP_ID_ONBOARD_COMPUTER
    default_sigma_m: float | None = None
    use_covariance: bool = True
    max_position_jump_m: float = 5.0
    max_speed_m_s: float = 40.0
    jump_reset_after: int = 10
    accepted: Counter[str] = field(default_factory=Counter)
    rejections: Counter[str] = field(default_factory=Counter)
    ignored: Counter[str] = field(default_factory=Counter)
    _last_position: PositionSample | None = field(default=None, init=False, repr=False)
    _range_order: StampOrder = field(default_factory=StampOrder, init=False, repr=False)
    _position_order: StampOrder = field(default_factory=StampOrder, init=False, repr=False)
    _jumps_in_a_row: int = field(default=0, init=False, repr=False)

    def classify(self, msg: Any) -> Event:
        ev = self._classify(msg)
        if isinstance(ev, Rejected):
            self.rejections[ev.reason] += 1
        elif isinstance(ev, Ignored):
            self.ignored[ev.msg_type] += 1  # bounded: one key per dialect message type
        else:
            self.accepted[type(ev).__name__] += 1
        return ev

    def _classify(self, msg: Any) -> Event:
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN_"):
            return Rejected("undecodable", "BAD_DATA" if mtype == "BAD_DATA" else "UNKNOWN")
        if mtype == "DISTANCE_SENSOR" and (
            msg.get_srcSystem(), msg.get_srcComponent()) == (self.range_source.system_id,
                                                              self.range_source.component_id):
            return self._range(msg)
        sys_id, comp_id = msg.get_srcSystem(), msg.get_srcComponent()
        if sys_id != self.autopilot_system:
            return Rejected("wrong system", mtype)
        if comp_id != self.autopilot_component:
            return Rejected("wrong component", mtype)
        if mtype == "DISTANCE_SENSOR":
            return Rejected("other sensor", mtype)  # e.g. PX4's own downward rangefinder
        if mtype not in _AUTOPILOT_TYPES:
            return Ignored(mtype)
        if mtype == "HEARTBEAT":
            reason = heartbeat_reject_reason(msg, self.autopilot_system)
            if reason is not None:
                return Rejected(reason, mtype)
            status = vehicle_status_from_heartbeat(msg, self.autopilot_system)
            assert status is not None
            return StatusEvent(status)
        if mtype == "LOCAL_POSITION_NED":
            return self._position(msg)
        if mtype == "COMMAND_ACK":
            if (msg.target_system not in (0, self.own_system)
                    or msg.target_component not in (0, self.own_component)):
                return Rejected("ack for someone else", mtype)
            return CommandAckEvent(int(msg.command), int(msg.result))
        return StatusTextEvent(int(msg.severity), str(msg.text))  # STATUSTEXT

    def _range(self, msg: Any) -> Event:
        r = range_from_distance_sensor(msg, self.range_source, self.default_sigma_m,
                                       use_covariance=self.use_covariance)
        if isinstance(r, RangeMeasurement):
            order = self._range_order.judge(r.time_s)
            if order not in ("next", "new timeline"):
                return Rejected(f"range {order}", "DISTANCE_SENSOR")
            return RangeEvent(r)
        return Rejected(r.reason, "DISTANCE_SENSOR")

    def _position(self, msg: Any) -> Event:
        s = position_from_local_position_ned(msg)
        if s is None:
            return Rejected("position not finite", "LOCAL_POSITION_NED")
        last = self._last_position
        order = self._position_order.judge(s.time_s)
        if order not in ("next", "new timeline"):
            return Rejected(f"position {order}", "LOCAL_POSITION_NED")
        if last is None or order == "new timeline":  # the first, or a reboot
            self._accept(s)
            return PositionEvent(s, reset=last is not None)
        dt = s.time_s - last.time_s
        jump = math.dist((s.north, s.east, s.down), (last.north, last.east, last.down))
        if jump > self.max_position_jump_m + self.max_speed_m_s * dt:
            self._jumps_in_a_row += 1
            if self._jumps_in_a_row < self.jump_reset_after:
                return Rejected("position jump", "LOCAL_POSITION_NED")
            self._accept(s)
            return PositionEvent(s, reset=True)
        self._accept(s)
        return PositionEvent(s)

    def _accept(self, s: PositionSample) -> None:
        self._last_position = s
        self._jumps_in_a_row = 0

