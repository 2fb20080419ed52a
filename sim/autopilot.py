"""Autopilot behaviour per flavour (PX4, ArduPilot Copter) as pure code: modes, arming, setpoints.

No I/O and no clocks: every call takes the vehicle time `t`. The MAVLink server turns messages
into these calls and the results into COMMAND_ACK / STATUSTEXT; `control(t, observer)` gives the
command the kinematic vehicle flies in the current mode. The behaviour follows what was measured on
the real autopilots (docs/sitl.md):
- PX4: OFFBOARD is refused (TEMPORARILY_REJECTED) unless a setpoint arrived within COM_OF_LOSS_T; when
  setpoints stop for COM_OF_LOSS_T it holds (AUTO_LOITER) but keeps OFFBOARD as the intended mode and
  returns to it by itself when setpoints resume, unless another mode was selected meanwhile.
- ArduPilot: velocity targets count only in GUIDED and in the air (silently ignored otherwise); with no
  new target it keeps the velocity for GUID_TIMEOUT, then brakes to a stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink

from .world import Command, Observer

SETPOINT_TYPE_MASK = 0x09C7  # velocity + yaw, the only one accepted (MAVSDK's set_velocity_ned)
BRAKE_DECELERATION = 5.0  # m/s^2: ArduPilot stopped from 8 m/s in about 1.5 s (measured)
LAND_SPEED = 1.0  # m/s
CLIMB_GAIN = 1.0  # 1/s, altitude P gain for take-off and altitude hold
GROUND_EPS = 0.05  # m: below this altitude the vehicle is on the ground
ARDUPILOT_DISARM_DELAY = 10.0  # s armed on the ground without a take-off, then it disarms

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = mavlink.MAV_RESULT_FAILED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED


@dataclass(frozen=True)
class Result:
    """The outcome of a request: a MAV_RESULT and, for a refusal, the STATUSTEXT to send."""

    result: int
    text: str | None = None

    @property
    def ok(self) -> bool:
        return self.result == ACCEPTED


@dataclass
class Setpoint:
    t: float
    vn: float
    ve: float
    vd: float
    yaw: float


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4_MODES: dict[str, int] = {
    "MANUAL": px4_custom_mode(1),
    "ALTCTL": px4_custom_mode(2),
    "POSCTL": px4_custom_mode(3),
    "AUTO_READY": px4_custom_mode(4, 1),
    "AUTO_TAKEOFF": px4_custom_mode(4, 2),
    "AUTO_LOITER": px4_custom_mode(4, 3),  # HOLD
    "AUTO_MISSION": px4_custom_mode(4, 4),
    "AUTO_RTL": px4_custom_mode(4, 5),
    "AUTO_LAND": px4_custom_mode(4, 6),
    "ACRO": px4_custom_mode(5),
    "OFFBOARD": px4_custom_mode(6),
    "STABILIZED": px4_custom_mode(7),
}
PX4_ALIASES = {"HOLD": "AUTO_LOITER", "LOITER": "AUTO_LOITER", "RTL": "AUTO_RTL", "LAND": "AUTO_LAND",
               "TAKEOFF": "AUTO_TAKEOFF", "POSITION": "POSCTL", "GUIDED": "OFFBOARD", "BRAKE": "AUTO_LOITER",
               "STABILIZE": "STABILIZED", "ALT_HOLD": "ALTCTL"}

ARDUPILOT_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "POSHOLD": 16, "BRAKE": 17,
}
ARDUPILOT_ALIASES = {"POSCTL": "LOITER", "HOLD": "LOITER", "AUTO_LOITER": "LOITER", "OFFBOARD": "GUIDED",
                     "AUTO_RTL": "RTL", "AUTO_LAND": "LAND", "ALTCTL": "ALT_HOLD", "STABILIZED": "STABILIZE",
                     "POSITION": "LOITER", "MANUAL": "STABILIZE"}


def _towards(current: float, target: float, step: float) -> float:
    if abs(target - current) <= step:
        return target
    return current + math.copysign(step, target - current)


class Autopilot:
    """What both flavours share: arming, take-off, landing, braking, the altitude hold."""

    flavour = ""
    mav_autopilot = mavlink.MAV_AUTOPILOT_GENERIC
    modes: ClassVar[dict[str, int]] = {}
    aliases: ClassVar[dict[str, str]] = {}

    def __init__(self, takeoff_altitude: float = 10.0, max_speed: float = 20.0) -> None:
        self.takeoff_altitude = takeoff_altitude
        self.max_speed = max_speed
        self.armed = False
        self.mode = self.initial_mode()
        self.setpoint: Setpoint | None = None
        self.target_altitude = 0.0  # m, what the altitude hold holds
        self.hold_yaw: float | None = None
        self.in_air = False
        self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        self.armed_at = 0.0
        self.statustexts: list[str] = []  # things the vehicle says by itself (failsafes)

    # --- modes ------------------------------------------------------------------------------

    def initial_mode(self) -> str:
        raise NotImplementedError

    def resolve(self, name: str) -> str | None:
        """A mode name of this flavour, or the nearest equivalent for a name of the other flavour."""
        name = name.upper()
        if name in self.modes:
            return name
        return self.aliases.get(name)

    @property
    def custom_mode(self) -> int:
        return self.modes[self.mode]

    def mode_name(self, custom_mode: int) -> str | None:
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        return None

    def base_mode(self) -> int:
        flags = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                 | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED)
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def system_status(self) -> int:
        return mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY

    def set_mode(self, t: float, name: str, by_pilot: bool = False) -> Result:
        raise NotImplementedError

    def set_custom_mode(self, t: float, custom_mode: int) -> Result:
        name = self.mode_name(custom_mode)
        if name is None:
            return Result(DENIED, f"Unknown mode {custom_mode:#x}")
        return self.set_mode(t, name)

    # --- arming, take-off, landing ----------------------------------------------------------

    def arm(self, t: float, arm: bool, force: bool = False) -> Result:
        if arm:
            if not self.armed:
                self.armed, self.armed_at = True, t
            return Result(ACCEPTED)
        if self.in_air and not force:
            return Result(DENIED, "Disarming denied: not landed")
        self.armed = False
        return Result(ACCEPTED)

    def takeoff(self, t: float, altitude: float | None) -> Result:
        raise NotImplementedError

    def land(self, t: float) -> Result:
        return self.set_mode(t, self.resolve("LAND") or "LAND")

    # --- setpoints --------------------------------------------------------------------------

    def accept_setpoint(self, t: float, type_mask: int, frame: int, vn: float, ve: float, vd: float,
                        yaw: float) -> Result:
        """A SET_POSITION_TARGET_LOCAL_NED; a refusal's text goes out as STATUSTEXT."""
        if frame != mavlink.MAV_FRAME_LOCAL_NED:
            return Result(DENIED, f"Setpoint frame {frame} not supported (use LOCAL_NED)")
        if type_mask != SETPOINT_TYPE_MASK:
            return Result(DENIED, f"Setpoint type_mask {type_mask:#06x} not supported (use 0x09C7)")
        if not all(math.isfinite(v) for v in (vn, ve, vd, yaw)):
            return Result(DENIED, "Setpoint not finite")
        self.setpoint = Setpoint(t, vn, ve, vd, yaw)
        return Result(ACCEPTED)

    # --- the flight -------------------------------------------------------------------------

    def update(self, t: float) -> None:
        """Timers: failsafes, auto-disarm. Called every physics step before control()."""

    def control(self, t: float, obs: Observer, dt: float) -> Command:
        """The command the vehicle flies now."""
        alt = obs.altitude
        if not self.armed:
            return Command(0.0, 0.0, None, 0.0 if alt <= GROUND_EPS else LAND_SPEED)
        return self.fly(t, obs, dt)

    def fly(self, t: float, obs: Observer, dt: float) -> Command:
        raise NotImplementedError

    def after_step(self, t: float, obs: Observer) -> None:
        """Landed detection and ground contact after the physics step."""
        if obs.down >= 0.0:
            obs.down = 0.0
            if obs.vd > 0:
                obs.vd = 0.0
            if self.in_air and obs.vd >= 0:
                self.in_air = False
                self.on_landed(t)
        elif obs.altitude > GROUND_EPS and self.armed:
            self.in_air = True
        if self.in_air:
            self.landed_state = (mavlink.MAV_LANDED_STATE_LANDING if self.is_landing()
                                 else mavlink.MAV_LANDED_STATE_IN_AIR)
        else:
            self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND

    def on_landed(self, t: float) -> None:
        if self.is_landing():
            self.armed = False  # both autopilots disarm after an automatic landing

    def is_landing(self) -> bool:
        return self.mode in ("LAND", "AUTO_LAND")

    # helpers for the modes
    def _altitude_hold(self, obs: Observer, target: float | None = None) -> float:
        target = self.target_altitude if target is None else target
        return -CLIMB_GAIN * (target - obs.altitude)  # vd, positive down

    def _brake(self, obs: Observer, dt: float) -> Command:
        """Decelerate along the current velocity, hold altitude and yaw."""
        speed = obs.speed
        new = max(0.0, speed - BRAKE_DECELERATION * dt)
        k = new / speed if speed > 1e-9 else 0.0
        if self.hold_yaw is None:  # first step of a hold: keep this yaw and this altitude
            self.hold_yaw = obs.yaw
            self.target_altitude = obs.altitude
        vd = self._altitude_hold(obs) if self.in_air else 0.0
        return Command(obs.vn * k, obs.ve * k, self.hold_yaw, vd)

    def _land(self, obs: Observer, dt: float) -> Command:
        c = self._brake(obs, dt)
        return Command(c.vn, c.ve, c.yaw, LAND_SPEED)

    def _return(self, obs: Observer, dt: float) -> Command:
        """Fly home (the local origin) at the take-off altitude, then land."""
        dist = math.hypot(obs.north, obs.east)
        if dist < 1.0:
            return self._land(obs, dt)
        v = min(self.max_speed, 5.0, dist)
        vd = self._altitude_hold(obs, max(self.takeoff_altitude, 1.0))
        return Command(-obs.north / dist * v, -obs.east / dist * v, None, vd)

    def _velocity(self, sp: Setpoint, obs: Observer) -> Command:
        vd = sp.vd
        if abs(vd) < 1e-6 and self.in_air:
            # zero vertical speed: hold the altitude exactly (no drift from the response lag)
            vd = self._altitude_hold(obs)
        else:
            self.target_altitude = obs.altitude
        return Command(sp.vn, sp.ve, sp.yaw, vd)

    def _enter_hold(self) -> None:
        self.hold_yaw = None  # the next _brake() latches yaw and altitude


class Px4(Autopilot):
    flavour = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    modes: ClassVar[dict[str, int]] = PX4_MODES
    aliases: ClassVar[dict[str, str]] = PX4_ALIASES

    def __init__(self, takeoff_altitude: float = 10.0, max_speed: float = 20.0,
                 com_of_loss_t: float = 1.0) -> None:
        super().__init__(takeoff_altitude, max_speed)
        self.com_of_loss_t = com_of_loss_t
        self.intended = self.mode  # what the user selected; `mode` is what flies (failsafe aside)
        self.offboard_lost = False

    def initial_mode(self) -> str:
        return "AUTO_LOITER"  # the real SITL boots in HOLD (custom_mode 0x03040000, fixture)

    def setpoint_recent(self, t: float) -> bool:
        return self.setpoint is not None and t - self.setpoint.t <= self.com_of_loss_t

    def set_mode(self, t: float, name: str, by_pilot: bool = False) -> Result:
        if name not in self.modes:
            return Result(DENIED, f"Unknown mode {name}")
        if name == "OFFBOARD" and not self.setpoint_recent(t):
            return Result(TEMPORARILY_REJECTED, "Switching to Offboard is currently not available")
        if name == "AUTO_TAKEOFF" and not self.armed:
            return Result(TEMPORARILY_REJECTED, "Takeoff denied: disarmed")
        self.intended = name
        self.offboard_lost = False
        self._switch(name)
        return Result(ACCEPTED)

    def _switch(self, name: str) -> None:
        if name != self.mode:
            self._enter_hold()
            self.mode = name

    def takeoff(self, t: float, altitude: float | None) -> Result:
        if not self.armed:
            return Result(TEMPORARILY_REJECTED, "Takeoff denied: disarmed")
        if altitude is not None and math.isfinite(altitude) and altitude > 0:
            self.takeoff_altitude = altitude
        self.intended = "AUTO_TAKEOFF"
        self._switch("AUTO_TAKEOFF")
        return Result(ACCEPTED)

    def update(self, t: float) -> None:
        if self.intended != "OFFBOARD":
            return
        if self.setpoint_recent(t):
            if self.offboard_lost:
                # PX4 keeps OFFBOARD as the intended mode and re-takes it by itself (measured)
                self.offboard_lost = False
                self._switch("OFFBOARD")
                self.statustexts.append("Offboard control regained")
        elif not self.offboard_lost:
            self.offboard_lost = True
            self._switch("AUTO_LOITER")
            self.statustexts.append("Failsafe: offboard control lost, holding")

    def fly(self, t: float, obs: Observer, dt: float) -> Command:
        if self.mode == "OFFBOARD" and self.setpoint is not None:
            return self._velocity(self.setpoint, obs)
        if self.mode == "AUTO_TAKEOFF":
            if obs.altitude >= self.takeoff_altitude - 0.1:
                self.intended = "AUTO_LOITER"
                self._switch("AUTO_LOITER")
                self.target_altitude = obs.altitude
            return Command(0.0, 0.0, None, self._altitude_hold(obs, self.takeoff_altitude))
        if self.mode == "AUTO_LAND":
            return self._land(obs, dt)
        if self.mode == "AUTO_RTL":
            return self._return(obs, dt)
        if not self.in_air:
            return Command(0.0, 0.0, None, 0.0)
        # HOLD, and the manual modes with the sticks centred: stop and hold position
        return self._brake(obs, dt)


class ArduPilot(Autopilot):
    flavour = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes: ClassVar[dict[str, int]] = ARDUPILOT_MODES
    aliases: ClassVar[dict[str, str]] = ARDUPILOT_ALIASES

    def __init__(self, takeoff_altitude: float = 10.0, max_speed: float = 20.0,
                 guid_timeout: float = 3.0) -> None:
        super().__init__(takeoff_altitude, max_speed)
        self.guid_timeout = guid_timeout
        self.taking_off = False

    def initial_mode(self) -> str:
        return "STABILIZE"

    def base_mode(self) -> int:
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode == "GUIDED":
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def set_mode(self, t: float, name: str, by_pilot: bool = False) -> Result:
        if name not in self.modes:
            return Result(DENIED, f"Unknown mode {name}")
        if name != self.mode:
            self._enter_hold()
            self.mode = name
            self.taking_off = False
            self.setpoint = None  # a new GUIDED starts without a target: it holds
        return Result(ACCEPTED)

    def arm(self, t: float, arm: bool, force: bool = False) -> Result:
        if arm and self.mode in ("AUTO", "RTL", "LAND", "CIRCLE", "BRAKE"):
            return Result(FAILED, f"Arm: Mode not armable ({self.mode})")
        return super().arm(t, arm, force)

    def takeoff(self, t: float, altitude: float | None) -> Result:
        if self.mode != "GUIDED":
            return Result(FAILED, "Takeoff: not in GUIDED")
        if not self.armed:
            return Result(FAILED, "Takeoff: not armed")
        if self.in_air:
            return Result(FAILED, "Takeoff: already flying")
        if altitude is not None and math.isfinite(altitude) and altitude > 0:
            self.takeoff_altitude = altitude
        self.taking_off = True
        return Result(ACCEPTED)

    def accept_setpoint(self, t: float, type_mask: int, frame: int, vn: float, ve: float, vd: float,
                        yaw: float) -> Result:
        result = super().accept_setpoint(t, type_mask, frame, vn, ve, vd, yaw)
        if result.ok and (self.mode != "GUIDED" or not self.in_air or self.taking_off):
            self.setpoint = None  # the real one drops it without a word
        return result

    def update(self, t: float) -> None:
        if self.armed and not self.in_air and not self.taking_off \
                and t - self.armed_at > ARDUPILOT_DISARM_DELAY:
            self.armed = False
            self.statustexts.append("Disarming motors: auto disarm")

    def fly(self, t: float, obs: Observer, dt: float) -> Command:
        if self.mode == "GUIDED":
            if self.taking_off:
                if obs.altitude >= self.takeoff_altitude - 0.1:
                    self.taking_off = False
                    self.target_altitude = obs.altitude
                return Command(0.0, 0.0, None, self._altitude_hold(obs, self.takeoff_altitude))
            sp = self.setpoint
            if sp is not None and t - sp.t <= self.guid_timeout:
                self.hold_yaw = None
                return self._velocity(sp, obs)
            if not self.in_air:
                return Command(0.0, 0.0, None, 0.0)
            return self._brake(obs, dt)  # GUID_TIMEOUT: keep yaw, stop
        if self.mode == "LAND":
            return self._land(obs, dt)
        if self.mode == "RTL":
            return self._return(obs, dt)
        if not self.in_air:
            return Command(0.0, 0.0, None, 0.0)
        return self._brake(obs, dt)  # LOITER, BRAKE, and the manual modes with sticks centred


def make_autopilot(flavour: str, takeoff_altitude: float, max_speed: float, com_of_loss_t: float,
                   guid_timeout: float) -> Autopilot:
    if flavour == "px4":
        return Px4(takeoff_altitude, max_speed, com_of_loss_t)
    if flavour == "ardupilot":
        return ArduPilot(takeoff_altitude, max_speed, guid_timeout)
    raise ValueError(f"unknown autopilot flavour {flavour!r} (px4 or ardupilot)")
