"""World models: kinematic observer (paper Eq. 1), target motion and range sensor.

Pure and synchronous, SI units, local NED (north, east, down); headings in radians,
0 = north, clockwise. Scalar maths uses `math`, not numpy: the offline simulator steps
these models tens of thousands of times per second. Randomness comes only from the
seeded `numpy.random.Generator` each model is given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    from .scenario import Scenario

TWO_PI = 2.0 * math.pi
# Below this speed the course is undefined: a multicopter at rest may set off in any direction.
_COURSE_FREE_SPEED = 1e-3  # m/s


def wrap_pi(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % TWO_PI - math.pi


def _alpha(dt: float, tau: float) -> float:
    """Fraction of a step error removed in dt by a first-order lag (1 for tau = 0: ideal)."""
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


# --- observer ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """What the guidance asks the vehicle for: NED velocity (m/s), yaw (rad, None = keep), vd."""

    vn: float
    ve: float
    yaw: float | None = None
    vd: float = 0.0  # m/s, positive down; 0 holds the altitude

    @staticmethod
    def from_heading(heading: float, speed: float, yaw: float | None = None) -> Command:
        """The paper's command: fly at `speed` along `heading` (yaw follows the heading by default)."""
        return Command(speed * math.cos(heading), speed * math.sin(heading),
                       heading if yaw is None else yaw)


@dataclass(frozen=True)
class ObserverLimits:
    max_speed: float = 20.0  # m/s, horizontal
    max_turn_rate: float = 1.0  # rad/s, on the course at max_speed (faster when slower: step 3)
    velocity_time_constant: float = 0.0  # s, first-order response of the velocity; 0 = ideal
    yaw_time_constant: float = 0.0  # s, first-order response of the yaw; 0 = ideal
    max_yaw_rate: float = math.inf  # rad/s
    max_vertical_speed: float = 3.0  # m/s


@dataclass
class Observer:
    """The own vehicle: a kinematic point with course-rate and speed limits (paper Eq. 1); the
    course-rate limit is a lateral acceleration, max_turn_rate x max_speed.

    With both time constants 0 and a command within the limits, one step is exactly
    p += V dt [cos h, sin h] with the commanded velocity.
    """

    north: float = 0.0
    east: float = 0.0
    down: float = 0.0
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0
    yaw: float = 0.0
    course: float = 0.0  # rad, kept while at rest so the turn limit has a reference
    limits: ObserverLimits = field(default_factory=ObserverLimits)

    @property
    def speed(self) -> float:
        return math.hypot(self.vn, self.ve)

    @property
    def altitude(self) -> float:
        return -self.down

    def step(self, dt: float, command: Command) -> None:
        lim = self.limits
        # 1. speed limit on the command
        cvn, cve = command.vn, command.ve
        cspeed = math.hypot(cvn, cve)
        if cspeed > lim.max_speed:
            k = lim.max_speed / cspeed
            cvn, cve = cvn * k, cve * k
        # 2. first-order velocity response
        a = _alpha(dt, lim.velocity_time_constant)
        vn = self.vn + a * (cvn - self.vn)
        ve = self.ve + a * (cve - self.ve)
        # 3. turn-rate limit on the course, keeping the new speed. The limit is a lateral
        #    acceleration, max_turn_rate at max_speed: slower, the course turns faster (a
        #    multicopter at 1 m/s changes direction as hard as it can accelerate; held at
        #    max_turn_rate, one with a velocity lag could not flee sideways after a stop)
        speed = math.hypot(vn, ve)
        if speed > _COURSE_FREE_SPEED:
            course = math.atan2(ve, vn)
            if self.speed > _COURSE_FREE_SPEED:
                max_turn = lim.max_turn_rate * dt * max(1.0, lim.max_speed / self.speed)
                turn = wrap_pi(course - self.course)
                if abs(turn) > max_turn:
                    course = self.course + math.copysign(max_turn, turn)
                    vn, ve = speed * math.cos(course), speed * math.sin(course)
            self.course = wrap_pi(course)
        self.vn, self.ve = vn, ve
        # 4. vertical channel
        cvd = max(-lim.max_vertical_speed, min(lim.max_vertical_speed, command.vd))
        self.vd += a * (cvd - self.vd)
        # 5. yaw: first-order towards the command, rate-limited
        if command.yaw is not None:
            err = wrap_pi(command.yaw - self.yaw)
            dyaw = err * _alpha(dt, lim.yaw_time_constant)
            max_dyaw = lim.max_yaw_rate * dt
            if abs(dyaw) > max_dyaw:
                dyaw = math.copysign(max_dyaw, dyaw)
            self.yaw = wrap_pi(self.yaw + dyaw)
        # 6. integrate with the new velocity (Eq. 1)
        self.north += self.vn * dt
        self.east += self.ve * dt
        self.down += self.vd * dt


# --- target -----------------------------------------------------------------------------------

Motion = Literal["constant_velocity", "constant_turn", "random_acceleration"]


@dataclass(frozen=True)
class Manoeuvre:
    """At vehicle time `time` the target takes `heading` and/or `speed` (None = keep)."""

    time: float
    heading: float | None = None
    speed: float | None = None
    turn_rate: float | None = None


@dataclass
class Target:
    north: float = 0.0
    east: float = 0.0
    down: float = 0.0
    speed: float = 0.0
    heading: float = 0.0
    motion: Motion = "constant_velocity"
    turn_rate: float = 0.0  # rad/s, for constant_turn
    acceleration_sigma: float = 0.0  # m/s^2 per axis, for random_acceleration
    manoeuvres: Sequence[Manoeuvre] = ()
    rng: np.random.Generator | None = None
    t: float = 0.0
    _next: int = 0

    def __post_init__(self) -> None:
        self.manoeuvres = sorted(self.manoeuvres, key=lambda m: m.time)
        if self.motion == "random_acceleration" and self.rng is None:
            self.rng = np.random.default_rng(0)

    @property
    def vn(self) -> float:
        return self.speed * math.cos(self.heading)

    @property
    def ve(self) -> float:
        return self.speed * math.sin(self.heading)

    def manoeuvre(self, heading: float | None = None, speed: float | None = None,
                  turn_rate: float | None = None) -> None:
        if heading is not None:
            self.heading = wrap_pi(heading)
        if speed is not None:
            self.speed = speed
        if turn_rate is not None:
            self.turn_rate = turn_rate

    def step(self, dt: float) -> None:
        # scheduled manoeuvres take effect at the start of the step that crosses their time
        while self._next < len(self.manoeuvres) and self.manoeuvres[self._next].time <= self.t + 1e-9:
            m = self.manoeuvres[self._next]
            self.manoeuvre(m.heading, m.speed, m.turn_rate)
            self._next += 1
        v, h = self.speed, self.heading
        if self.motion == "constant_turn" and abs(self.turn_rate) > 1e-12:
            w = self.turn_rate
            h2 = h + w * dt  # exact arc, not Euler: the track stays a circle
            self.north += v / w * (math.sin(h2) - math.sin(h))
            self.east += v / w * (math.cos(h) - math.cos(h2))
            self.heading = wrap_pi(h2)
        elif self.motion == "random_acceleration":
            assert self.rng is not None
            an, ae = self.rng.normal(0.0, self.acceleration_sigma, 2)
            vn, ve = v * math.cos(h), v * math.sin(h)
            self.north += vn * dt + 0.5 * an * dt * dt
            self.east += ve * dt + 0.5 * ae * dt * dt
            vn += an * dt
            ve += ae * dt
            self.speed = math.hypot(vn, ve)
            if self.speed > 0:
                self.heading = math.atan2(ve, vn)
        else:
            self.north += v * math.cos(h) * dt
            self.east += v * math.sin(h) * dt
        self.t += dt


# --- range sensor -----------------------------------------------------------------------------


@dataclass(frozen=True)
class SensorParams:
    sigma: float = 1.0  # m, white Gaussian noise
    rate: float = 10.0  # Hz (the stub's publishing rate; the offline loop measures every dt)
    bias: float = 0.0  # m, added to every reading
    dropout_probability: float = 0.0  # a sample is missing
    outlier_probability: float = 0.0  # a sample gets +outlier_size
    outlier_size: float = 0.0  # m
    min_range: float = 0.0  # m; a true range outside [min, max] gives no reading
    max_range: float = 1.0e4  # m
    geometry: Literal["horizontal", "slant"] = "slant"  # slant: what a radio measures; horizontal: 2-D


@dataclass(frozen=True)
class RangeReading:
    t: float  # s, vehicle time of the sample
    range: float  # m, what the sensor reports
    true_range: float  # m
    outlier: bool = False


@dataclass
class RangeSensor:
    params: SensorParams = field(default_factory=SensorParams)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    # fault injection: the stub switches these on for an interval
    forced_dropout: bool = False
    forced_outlier_size: float | None = None

    def true_range(self, observer: tuple[float, float, float], target: tuple[float, float, float]) -> float:
        dn, de = target[0] - observer[0], target[1] - observer[1]
        if self.params.geometry == "slant":
            return math.sqrt(dn * dn + de * de + (target[2] - observer[2]) ** 2)
        return math.hypot(dn, de)

    def measure(self, t: float, observer: tuple[float, float, float],
                target: tuple[float, float, float]) -> RangeReading | None:
        """One sample, or None (dropout, or the true range outside [min_range, max_range])."""
        p = self.params
        r = self.true_range(observer, target)
        # draw the same random numbers every call so a fault or a dropout does not shift the
        # rest of the run's noise sequence
        u_drop, u_out, z = self.rng.random(), self.rng.random(), self.rng.standard_normal()
        if r < p.min_range or r > p.max_range or self.forced_dropout or u_drop < p.dropout_probability:
            return None
        value = r + p.bias + p.sigma * z
        outlier = False
        if self.forced_outlier_size is not None:
            value += self.forced_outlier_size
            outlier = True
        elif u_out < p.outlier_probability:
            value += p.outlier_size
            outlier = True
        return RangeReading(t, max(value, 0.0), r, outlier)


# --- the whole world --------------------------------------------------------------------------


class World:
    """Observer + target + range sensor built from a Scenario, with independent seeded streams."""

    def __init__(self, scenario: Scenario, seed: int = 0) -> None:
        s = scenario
        # one SeedSequence, separate children: the target's randomness does not change the noise
        seq = np.random.SeedSequence(seed)
        target_seed, sensor_seed, extra_seed = seq.spawn(3)
        self.rng = np.random.default_rng(extra_seed)  # for callers (e.g. the estimator's prior)
        o = s.observer
        self.observer = Observer(
            north=o.position[0], east=o.position[1], down=-o.altitude,
            vn=o.speed * math.cos(o.heading), ve=o.speed * math.sin(o.heading),
            yaw=o.heading, course=o.heading,
            limits=ObserverLimits(
                max_speed=o.max_speed, max_turn_rate=o.max_turn_rate,
                velocity_time_constant=o.velocity_time_constant, yaw_time_constant=o.yaw_time_constant,
                max_yaw_rate=o.max_yaw_rate, max_vertical_speed=o.max_vertical_speed,
            ),
        )
        tg = s.target
        self.target = Target(
            north=tg.position[0], east=tg.position[1], down=-tg.altitude, speed=tg.speed,
            heading=tg.heading, motion=tg.motion, turn_rate=tg.turn_rate,
            acceleration_sigma=tg.acceleration_sigma,
            manoeuvres=[Manoeuvre(m.time, m.heading, m.speed, m.turn_rate) for m in tg.manoeuvres],
            rng=np.random.default_rng(target_seed),
        )
        self.sensor = RangeSensor(s.sensor_params(), np.random.default_rng(sensor_seed))
        self.t = 0.0

    def step(self, dt: float, command: Command) -> None:
        self.observer.step(dt, command)
        self.target.step(dt)
        self.t += dt

    def measure(self, t: float | None = None) -> RangeReading | None:
        o, tg = self.observer, self.target
        return self.sensor.measure(self.t if t is None else t, (o.north, o.east, o.down),
                                   (tg.north, tg.east, tg.down))

    # truth accessors
    def observer_position(self) -> tuple[float, float]:
        return (self.observer.north, self.observer.east)

    def target_position(self) -> tuple[float, float]:
        return (self.target.north, self.target.east)

    def target_velocity(self) -> tuple[float, float]:
        return (self.target.vn, self.target.ve)

    def true_range(self) -> float:
        o, tg = self.observer, self.target
        return self.sensor.true_range((o.north, o.east, o.down), (tg.north, tg.east, tg.down))

    def truth(self) -> dict[str, float]:
        """One row of ground truth (SI, NED)."""
        o, tg = self.observer, self.target
        return {
            "t": self.t, "north": o.north, "east": o.east, "down": o.down, "vn": o.vn, "ve": o.ve,
            "yaw": o.yaw, "target_north": tg.north, "target_east": tg.east,
            "target_vn": tg.vn, "target_ve": tg.ve,
        }
