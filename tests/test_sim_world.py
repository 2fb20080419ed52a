"""World models: Eq. 1 exactness, limits, response times, target motions, sensor statistics."""

from __future__ import annotations

import ast
import itertools
import math
import re
from pathlib import Path

import numpy as np
import pytest
from rangeloc_sim.scenario import load_scenario
from rangeloc_sim.world import (
    Command,
    Manoeuvre,
    Observer,
    ObserverLimits,
    RangeSensor,
    SensorParams,
    Target,
    World,
    wrap_pi,
)

ROOT = Path(__file__).resolve().parents[1]


def test_eq1_exact_with_ideal_response() -> None:
    obs = Observer(north=20.0, east=50.0, vn=20.0, course=0.0, limits=ObserverLimits(20.0, 1.0))
    rng = np.random.default_rng(1)
    n, e, h = 20.0, 50.0, 0.0
    for _ in range(200):
        h = wrap_pi(h + rng.uniform(-0.1, 0.1))  # feasible: |dh| <= 1 rad/s * 0.1 s
        obs.step(0.1, Command.from_heading(h, 20.0))
        n += 20.0 * 0.1 * math.cos(h)
        e += 20.0 * 0.1 * math.sin(h)
        assert obs.north == pytest.approx(n, abs=1e-9)
        assert obs.east == pytest.approx(e, abs=1e-9)
        assert obs.course == pytest.approx(h, abs=1e-12)
        assert obs.yaw == pytest.approx(h, abs=1e-12)
    assert obs.down == 0.0


def test_speed_and_turn_rate_limits_hold() -> None:
    obs = Observer(vn=10.0, limits=ObserverLimits(max_speed=10.0, max_turn_rate=0.5))
    courses = [obs.course]
    for _ in range(50):
        obs.step(0.1, Command(-30.0, 1.0))  # far too fast, nearly reversed
        assert obs.speed <= 10.0 + 1e-9
        courses.append(obs.course)
    steps = [abs(wrap_pi(b - a)) for a, b in itertools.pairwise(courses)]
    assert max(steps) <= 0.05 + 1e-12
    assert steps[0] == pytest.approx(0.05)  # it turns at the limit, not slower
    # after 50 steps = 2.5 rad it has almost reversed towards atan2(1, -30)
    assert abs(wrap_pi(obs.course - math.atan2(1.0, -30.0))) < 0.7


def test_the_turn_limit_is_a_lateral_acceleration() -> None:
    """max_turn_rate holds at max_speed; at a quarter of it the course turns four times as fast
    (the same lateral acceleration, 0.5 rad/s x 8 m/s), and a slow lagging vehicle can flee
    sideways: after a stop to 0.5 m/s with a 0.5 s lag, a command at right angles is flown within
    20 degrees after 0.5 s (held at 0.5 rad/s it turned 14 degrees and flew north-east)."""
    obs = Observer(vn=2.0, limits=ObserverLimits(max_speed=8.0, max_turn_rate=0.5))
    obs.step(0.1, Command(0.0, 2.0))  # a right angle at 2 m/s
    assert obs.course == pytest.approx(0.5 * 4 * 0.1)
    obs = Observer(vn=8.0, limits=ObserverLimits(max_speed=8.0, max_turn_rate=0.5))
    obs.step(0.1, Command(0.0, 8.0))
    assert obs.course == pytest.approx(0.05)
    lagging = ObserverLimits(max_speed=8.0, max_turn_rate=0.5, velocity_time_constant=0.5)
    obs = Observer(vn=0.5, limits=lagging)
    for _ in range(5):
        obs.step(0.1, Command(0.0, 8.0))
    assert abs(wrap_pi(obs.course - math.pi / 2)) < math.radians(20)
    assert obs.speed > 2.0


def test_velocity_time_constant_63_percent() -> None:
    tau, dt = 0.5, 0.01
    obs = Observer(limits=ObserverLimits(max_speed=20.0, velocity_time_constant=tau))
    for _ in range(round(tau / dt)):
        obs.step(dt, Command(10.0, 0.0))
    assert obs.speed == pytest.approx(10.0 * (1 - math.exp(-1)), rel=1e-6)
    assert obs.speed / 10.0 == pytest.approx(0.632, abs=0.001)


def test_yaw_time_constant_and_rate_limit() -> None:
    obs = Observer(limits=ObserverLimits(yaw_time_constant=1.0))
    for _ in range(100):
        obs.step(0.01, Command(0.0, 0.0, yaw=1.0))
    assert obs.yaw == pytest.approx(1 - math.exp(-1), rel=1e-6)
    obs = Observer(limits=ObserverLimits(max_yaw_rate=0.2))
    for _ in range(10):
        obs.step(0.1, Command(0.0, 0.0, yaw=-3.0))
    assert obs.yaw == pytest.approx(-0.2)
    # yaw takes the short way round through +-pi
    obs = Observer(yaw=3.0)
    obs.step(0.1, Command(0.0, 0.0, yaw=-3.0))
    assert obs.yaw == pytest.approx(-3.0)


def test_vertical_channel_limited_and_holds() -> None:
    obs = Observer(down=-10.0, limits=ObserverLimits(max_vertical_speed=2.0))
    obs.step(1.0, Command(0.0, 0.0, vd=-5.0))
    assert obs.down == pytest.approx(-12.0)
    obs.step(1.0, Command(5.0, 0.0))
    assert obs.down == pytest.approx(-12.0)


def test_target_constant_velocity_and_turn() -> None:
    t = Target(speed=5.83, heading=0.54)
    for _ in range(200):
        t.step(0.1)
    assert t.north == pytest.approx(20 * 5.83 * math.cos(0.54))
    assert t.east == pytest.approx(20 * 5.83 * math.sin(0.54))
    # a full circle at 0.1 rad/s returns to the start; radius v/w
    w = 0.1
    t = Target(speed=2.0, heading=0.0, motion="constant_turn", turn_rate=w)
    far = 0.0
    for _ in range(round(2 * math.pi / w / 0.01)):
        t.step(0.01)
        far = max(far, math.hypot(t.north, t.east))
    assert math.hypot(t.north, t.east) < 1e-2
    assert far == pytest.approx(2 * 2.0 / w, rel=1e-3)


def test_target_random_acceleration_statistics() -> None:
    finals = []
    for seed in range(300):
        t = Target(speed=0.0, motion="random_acceleration", acceleration_sigma=0.5,
                   rng=np.random.default_rng(seed))
        for _ in range(100):
            t.step(0.1)
        finals.append((t.vn, t.ve))
    v = np.array(finals)
    # velocity is a random walk: std after 10 s = sigma * sqrt(N) * dt = 0.5 * 10 * 0.1 * sqrt(100)/10
    expected = 0.5 * 0.1 * math.sqrt(100)
    assert v.std(axis=0) == pytest.approx([expected, expected], rel=0.15)
    assert abs(v.mean()) < 0.15


def test_target_scheduled_manoeuvres() -> None:
    t = Target(speed=1.0, heading=0.0,
               manoeuvres=[Manoeuvre(time=1.0, heading=math.pi / 2, speed=2.0)])
    for _ in range(20):
        t.step(0.1)
    assert t.north == pytest.approx(1.0)
    assert t.east == pytest.approx(2.0)


def _samples(params: SensorParams, n: int, seed: int = 3, r: float = 50.0) -> list:
    """Readings of a target r m away horizontally, from 10 m above it."""
    s = RangeSensor(params, np.random.default_rng(seed))
    return [s.measure(i * 0.1, (0.0, 0.0, -10.0), (r, 0.0, 0.0)) for i in range(n)]


def _plane(**kw: float) -> SensorParams:
    """The paper's horizontal range (the statistics below are about the noise, not the geometry)."""
    return SensorParams(geometry="horizontal", **kw)


def test_sensor_noise_bias_statistics() -> None:
    out = _samples(_plane(sigma=1.5, bias=0.4), 20000)
    err = np.array([m.range - 50.0 for m in out])
    assert err.mean() == pytest.approx(0.4, abs=0.05)  # 5 sigma of the mean's 0.0106
    assert err.std() == pytest.approx(1.5, rel=0.03)
    assert all(m.true_range == 50.0 for m in out)


def test_sensor_slant_geometry_is_the_default() -> None:
    assert SensorParams().geometry == "slant"  # what a radio measures
    (m,) = _samples(SensorParams(sigma=0.0), 1, r=40.0)
    assert m.range == pytest.approx(math.hypot(40.0, 10.0))
    (m,) = _samples(_plane(sigma=0.0), 1, r=40.0)
    assert m.range == pytest.approx(40.0)


def test_sensor_dropout_and_outliers() -> None:
    out = _samples(_plane(sigma=0.1, dropout_probability=0.2, outlier_probability=0.1,
                          outlier_size=30.0), 20000)
    missing = sum(m is None for m in out) / len(out)
    assert missing == pytest.approx(0.2, abs=0.015)
    got = [m for m in out if m is not None]
    outl = [m for m in got if m.outlier]
    assert len(outl) / len(got) == pytest.approx(0.1, abs=0.012)
    assert all(m.range == pytest.approx(80.0, abs=1.0) for m in outl)
    assert all(abs(m.range - 50.0) < 1.0 for m in got if not m.outlier)


def test_sensor_min_max_range() -> None:
    p = _plane(sigma=0.0, min_range=5.0, max_range=100.0)
    assert _samples(p, 1, r=4.0) == [None]
    assert _samples(p, 1, r=101.0) == [None]
    assert _samples(p, 1, r=99.0)[0].range == pytest.approx(99.0)


def test_sensor_forced_faults_keep_noise_sequence() -> None:
    a = RangeSensor(SensorParams(), np.random.default_rng(5))
    b = RangeSensor(SensorParams(), np.random.default_rng(5))
    b.forced_dropout = True
    assert b.measure(0, (0, 0, 0), (10, 0, 0)) is None
    a.measure(0, (0, 0, 0), (10, 0, 0))
    b.forced_dropout = False
    assert a.measure(0, (0, 0, 0), (10, 0, 0)) == b.measure(0, (0, 0, 0), (10, 0, 0))


def test_world_paper_scenario_runs_fast_and_seeded() -> None:
    import time

    sc = load_scenario(ROOT / "config/scenarios/paper.yaml")
    t0 = time.perf_counter()
    ranges = []
    for seed in (0, 0, 1):
        w = World(sc, seed)
        rs = []
        for _ in range(sc.steps):
            w.step(sc.dt, Command.from_heading(w.observer.course + 0.05, 20.0))
            m = w.measure()
            rs.append(m.range if m else None)
        ranges.append(rs)
    elapsed = time.perf_counter() - t0
    print(f"\n3 x {sc.steps} world steps in {elapsed * 1e3:.0f} ms")
    assert ranges[0] == ranges[1] and ranges[0] != ranges[2]
    # A defect bound, not a speed goal (~10 ms here; 100 x 200 must fit in a few seconds): a world
    # step gone pathological (an O(n) history per step) is far slower; a busy shared machine is not.
    assert elapsed < 5.0
    assert w.target_position() == pytest.approx((20 * 5.83 * math.cos(0.54), 20 * 5.83 * math.sin(0.54)))
    assert w.truth()["t"] == pytest.approx(20.0)


def test_sim_never_imports_rangeloc_mav() -> None:
    for path in (ROOT / "sim").rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            assert not any(n.split(".")[0] == "rangeloc_mav" for n in names), f"{path} imports {names}"
        # dynamic imports too
        assert not re.search(r"""(import_module|__import__)\(\s*["']rangeloc_mav""", path.read_text()), path
