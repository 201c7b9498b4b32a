"""Robot-side numpy helpers: goal state, resize, frame stacking, fail-safe loop."""
import math

import numpy as np
import pytest

from gtrl_jax.runtime.robot import Fault, FrameStacker, RobotLoop, goal_state, resize_frame


def test_goal_state_hand_values():
    # Goal 3 m ahead-left at 45°, robot facing +x: d = 3√2/15, Δφ = π/4 → 0.25.
    np.testing.assert_allclose(goal_state((0, 0, 0), (3, 3)), [3 * math.sqrt(2) / 15, 0.25], atol=1e-6)
    # Far goal saturates at 1; goal behind-left with robot at yaw 3π/4·... wraps into [−1, 1].
    np.testing.assert_allclose(goal_state((0, 0, 0), (100, 0))[0], 1.0)
    # Robot yaw +170°, goal at −170° bearing: raw difference −340° → wrapped +20° → 20/180.
    g = goal_state((0, 0, math.radians(170)), (math.cos(math.radians(-170)), math.sin(math.radians(-170))))
    np.testing.assert_allclose(g[1], 20 / 180, atol=1e-6)
    g = goal_state((0, 0, math.radians(-170)), (math.cos(math.radians(170)), math.sin(math.radians(170))))
    np.testing.assert_allclose(g[1], -20 / 180, atol=1e-6)
    # Un-wrapped yaw (several turns) gives the same heading error.
    np.testing.assert_allclose(goal_state((1, 2, 0.3 + 6 * math.pi), (4, -1)),
                               goal_state((1, 2, 0.3), (4, -1)), atol=1e-6)


@pytest.mark.parametrize("bad", [((0, 0), (1, 1)), ((0, 0, np.nan), (1, 1)), ((0, 0, 0), (1,))])
def test_goal_state_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        goal_state(*bad)


def test_resize_box_and_bilinear():
    frame = np.arange(8 * 12 * 3, dtype=np.uint8).reshape(8, 12, 3)
    small = resize_frame(frame, 4, 6)
    np.testing.assert_array_equal(small[0, 0], np.rint(frame[:2, :2].reshape(-1, 3).mean(0)))
    odd = resize_frame(frame, 5, 7)
    assert odd.shape == (5, 7, 3) and odd.dtype == np.uint8
    # A constant image stays constant under any resize.
    np.testing.assert_array_equal(resize_frame(np.full((7, 9, 3), 77, np.uint8), 4, 5), 77)
    with pytest.raises(ValueError):
        resize_frame(np.zeros((4, 4), np.uint8), 2, 2)


def test_frame_stacker_order_and_reset():
    st = FrameStacker(2, 2, channels=3, frames=4)
    frames = [np.full((2, 2, 3), i, np.uint8) for i in range(1, 6)]
    s = st.push(frames[0])
    np.testing.assert_array_equal(s, 1)  # first frame repeated
    for f in frames[1:]:
        s = st.push(f)
    np.testing.assert_array_equal(s[0, 0], np.repeat([2, 3, 4, 5], 3))  # newest last
    st.reset()
    np.testing.assert_array_equal(st.push(frames[0]), 1)
    grey = FrameStacker(2, 2, channels=1, frames=2).push(np.full((2, 2, 3), 100, np.uint8))
    assert grey.shape == (2, 2, 2) and (grey == 100).all()


class _FakePolicy:
    meta = {"image_height": 2, "image_width": 2, "channels": 3, "frames": 2, "goal_lambda": 15.0,
            "control_period_s": 0.1}

    def __init__(self):
        self.calls = []

    def act(self, stack, goal):
        self.calls.append((stack.copy(), goal.copy()))
        return 0.5, 0.1


def test_robot_loop_sends_zero_on_stale_and_errors():
    t = [10.0]
    sent, errors = [], []
    frame = np.zeros((4, 4, 3), np.uint8)
    ages = iter([0.1, 2.0, None, 0.1])

    def get_frame():
        age = next(ages)
        if age is None:
            raise RuntimeError("camera unplugged")
        return frame, t[0] - age

    policy = _FakePolicy()
    loop = RobotLoop(policy, get_frame, lambda: ((0.0, 0.0, 0.0), t[0]),
                     lambda v, w: sent.append((v, w)), goal_xy=(1.0, 0.0),
                     clock=lambda: t[0], sleep=lambda s: t.__setitem__(0, t[0] + s),
                     on_error=errors.append)
    loop.run(max_ticks=4)
    assert sent == [(0.5, 0.1), (0.0, 0.0), (0.0, 0.0), (0.5, 0.1), (0.0, 0.0)]  # last: stop on exit
    assert isinstance(errors[0], Fault) and errors[0].reason == "frame_stale"
    assert isinstance(errors[1], RuntimeError) and str(errors[1]) == "camera unplugged"
    assert loop.faults == {"frame_stale": 1, "frame_error": 1}
    np.testing.assert_allclose(policy.calls[0][1], [1 / 15, 0.0], atol=1e-7)


class _Rig:
    """A fake robot on a hand-driven clock: each tick reads the next scripted frame and pose,
    given as (value, timestamp offset from the clock) or a whole reading (`raw`)."""

    FRAME = np.full((4, 4, 3), 9, np.uint8)

    def __init__(self, frames, poses, goal=(1.0, 0.0), **kwargs):
        self.t, self.sent, self.errors = [100.0], [], []
        self.policy = _FakePolicy()
        self._frames, self._poses = iter(frames), iter(poses)
        self.loop = RobotLoop(self.policy, lambda: self._next(self._frames),
                              lambda: self._next(self._poses), lambda v, w: self.sent.append((v, w)),
                              goal_xy=goal, clock=lambda: self.t[0],
                              sleep=lambda s: self.t.__setitem__(0, self.t[0] + s),
                              on_error=self.errors.append, **kwargs)

    def _next(self, readings):
        item = next(readings)
        if isinstance(item, _Raw):
            return item.reading
        value, offset = item
        return value, self.t[0] + offset


class _Raw:
    """A reading returned as it is (not a (value, clock offset) pair)."""

    def __init__(self, reading):
        self.reading = reading


GOOD_POSE = ((0.0, 0.0, 0.0), 0.0)
GOOD_FRAME = (_Rig.FRAME, 0.0)
BAD_READINGS = {   # (frame reading, pose reading) -> the fault it is counted under
    "nan pose": (GOOD_FRAME, ((np.nan, 0.0, 0.0), 0.0), "pose_invalid"),
    "inf yaw": (GOOD_FRAME, ((0.0, 0.0, np.inf), 0.0), "pose_invalid"),
    "2-d pose": (GOOD_FRAME, ((0.0, 0.0), 0.0), "pose_invalid"),
    "no pose": (GOOD_FRAME, (None, 0.0), "pose_invalid"),
    "text pose": (GOOD_FRAME, (("a", "b", "c"), 0.0), "pose_invalid"),
    "empty frame": ((np.zeros((0, 0, 3), np.uint8), 0.0), GOOD_POSE, "frame_invalid"),
    "float frame": ((np.zeros((4, 4, 3), np.float32), 0.0), GOOD_POSE, "frame_invalid"),
    "rgba frame": ((np.zeros((4, 4, 4), np.uint8), 0.0), GOOD_POSE, "frame_invalid"),
    "frame only": (_Raw(_Rig.FRAME), GOOD_POSE, "frame_invalid"),
    "nan frame time": (_Raw((_Rig.FRAME, np.nan)), GOOD_POSE, "frame_bad_time"),
    "inf pose time": (GOOD_FRAME, _Raw(((0.0, 0.0, 0.0), np.inf)), "pose_bad_time"),
    "none pose time": (GOOD_FRAME, _Raw(((0.0, 0.0, 0.0), None)), "pose_bad_time"),
    "text pose time": (GOOD_FRAME, _Raw(((0.0, 0.0, 0.0), "now")), "pose_bad_time"),
    "future frame": ((_Rig.FRAME, 5.0), GOOD_POSE, "frame_future"),
    "future pose": (GOOD_FRAME, ((0.0, 0.0, 0.0), 0.2), "pose_future"),
    "stale pose": (GOOD_FRAME, ((0.0, 0.0, 0.0), -0.6), "pose_stale"),
}


@pytest.mark.parametrize("name", sorted(BAD_READINGS))
def test_a_bad_reading_stops_the_robot_is_counted_and_keeps_the_goal(name):
    """Every reading is checked before use: a bad one sends zero velocity, is counted under
    its reason, never reaches the goal bookkeeping (a NaN pose is not "at the goal"), and the
    next good reading drives again."""
    frame, pose, reason = BAD_READINGS[name]
    rig = _Rig([frame, GOOD_FRAME], [pose, GOOD_POSE])
    assert rig.loop.tick() == (0.0, 0.0)
    assert rig.loop.status == reason and rig.loop.faults == {reason: 1}
    assert [e.reason for e in rig.errors] == [reason]
    assert rig.loop.leg == 0 and rig.loop.legs == [] and not rig.loop.done
    assert rig.policy.calls == []
    assert rig.loop.tick() == (0.5, 0.1) and rig.loop.status == "driving"
    assert rig.sent == [(0.0, 0.0), (0.5, 0.1)]
    summary = rig.loop.summary()
    assert summary["ticks"] == 2 and summary["faults"] == {reason: 1} and not summary["done"]


def test_a_nan_pose_never_ends_the_mission():
    """hypot(NaN) > r is False: unchecked, a NaN pose recorded the last goal as reached."""
    nan = ((np.nan, np.nan, np.nan), 0.0)
    rig = _Rig([GOOD_FRAME] * 6, [nan] * 5 + [((0.9, 0.0, 0.0), 0.0)])
    rig.loop.run(max_ticks=5)
    assert not rig.loop.done and rig.loop.legs == [] and rig.loop.faults == {"pose_invalid": 5}
    assert rig.sent == [(0.0, 0.0)] * 6
    rig.loop.tick()                                  # a real pose inside the radius: reached
    assert rig.loop.done and rig.loop.legs[0]["goal"] == [1.0, 0.0]


def test_timestamps_must_not_go_backwards_and_the_stack_restarts_after_a_fault():
    dark, bright = np.full((4, 4, 3), 10, np.uint8), np.full((4, 4, 3), 200, np.uint8)
    rig = _Rig([(dark, 0.0), (bright, -0.15), (bright, 0.0)], [GOOD_POSE] * 3)
    rig.loop.tick()                                  # frame at t = 100.0
    rig.t[0] += 0.1                                  # 100.1: a frame stamped 99.95 < 100.0
    assert rig.loop.tick() == (0.0, 0.0) and rig.loop.faults == {"frame_backwards": 1}
    rig.t[0] += 0.1
    assert rig.loop.tick() == (0.5, 0.1)
    # after the fault the stack holds only the new frame (as at an episode start), never the
    # frames from before the outage
    np.testing.assert_array_equal(rig.policy.calls[-1][0], 200)


def test_a_reading_slightly_ahead_of_the_clock_is_accepted_within_the_tolerance():
    rig = _Rig([(_Rig.FRAME, 0.04), (_Rig.FRAME, 0.04)], [GOOD_POSE] * 2)
    assert rig.loop.tick() == (0.5, 0.1)
    rig = _Rig([(_Rig.FRAME, 0.04)], [GOOD_POSE], future_tolerance_s=0.01)
    assert rig.loop.tick() == (0.0, 0.0) and rig.loop.status == "frame_future"


def test_a_broken_clock_stops_the_robot_without_a_busy_loop():
    sent, slept = [], []
    loop = RobotLoop(_FakePolicy(), lambda: GOOD_FRAME, lambda: GOOD_POSE,
                     lambda v, w: sent.append((v, w)), goal_xy=(1.0, 0.0),
                     clock=lambda: math.nan, sleep=slept.append)
    loop.run(max_ticks=3)
    assert sent == [(0.0, 0.0)] * 4 and loop.faults == {"clock_invalid": 3}
    assert slept == [loop.period] * 3


def test_robot_loop_runs_at_the_policys_training_rate():
    policy = _FakePolicy()
    loop = RobotLoop(policy, None, None, None, goal_xy=(1.0, 0.0))
    assert loop.period == 0.1                                   # the metadata's control period
    with pytest.raises(ValueError, match="does not match the policy's training rate"):
        RobotLoop(policy, None, None, None, goal_xy=(1.0, 0.0), rate_hz=5.0)
    assert RobotLoop(policy, None, None, None, goal_xy=(1.0, 0.0), rate_hz=5.0,
                     override_rate=True).period == 0.2
    old = type("Old", (), {"meta": {k: v for k, v in policy.meta.items() if k != "control_period_s"}})()
    with pytest.raises(ValueError, match="pass rate_hz"):
        RobotLoop(old, None, None, None, goal_xy=(1.0, 0.0))
    with pytest.raises(ValueError, match="exactly one"):
        RobotLoop(policy, None, None, None)
    for period in (0.0, -0.2, math.nan, math.inf, "0.2"):   # a policy object not from `load`
        bad = type("Bad", (), {"meta": {**policy.meta, "control_period_s": period}})()
        with pytest.raises(ValueError, match="control_period_s"):
            RobotLoop(bad, None, None, None, goal_xy=(1.0, 0.0))


class _Heading:
    """A stand-in policy with an export's metadata: full speed towards the goal's bearing."""

    def __init__(self, meta):
        self.meta = meta

    def act(self, stack, goal):
        return 0.8, float(np.clip(3.0 * goal[1] * math.pi, -1.5, 1.5))


@pytest.mark.slow
def test_goal_queue_against_the_simulator():
    """A fake robot driven by env steps: RobotLoop stops at each goal, pauses, goes on, and
    reports each leg; the commands it sends are what the env executes."""
    import jax

    from envs import make_env
    from gtrl_jax.runtime import policy_file

    env = make_env("open_room", image_width=16, image_height=12, image_noise_std=0.0)
    meta = policy_file.policy_meta({"encoder": "got"}, env.config)
    state = env.reset_to(jax.random.key(0), np.array([-2.0, -2.0, 0.0]), np.array([2.0, -2.0]))
    step = jax.jit(env.step)
    t = [0.0]
    sent = []

    def send(v, omega):            # the robot: one env step per command, dt of sim time
        nonlocal state
        sent.append((v, omega))
        a0 = 2.0 * v / env.config.v_max - 1.0
        state = step(state, np.array([a0, omega / env.config.omega_max], np.float32))

    frame = lambda: (np.asarray(state.obs["image"][..., -3:]), t[0])     # noqa: E731
    pose = lambda: (tuple(np.asarray(state.info["pose"]).tolist()), t[0])  # noqa: E731
    goals = [(-0.5, -2.0), (0.5, -0.5)]
    loop = RobotLoop(_Heading(meta), frame, pose, send, goals=goals, pause_s=0.4,
                     clock=lambda: t[0], sleep=lambda s: t.__setitem__(0, t[0] + s))
    assert loop.period == env.config.dt
    loop.run(max_ticks=200)
    assert loop.done and [leg["goal"] for leg in loop.legs] == [list(g) for g in goals]
    for leg, start in zip(loop.legs, [(-2.0, -2.0), goals[0]]):
        assert leg["distance_m"] >= np.hypot(*np.subtract(leg["goal"], start)) - 2 * loop.goal_radius
        assert leg["time_s"] > 0
    final = np.asarray(state.info["pose"][:2])
    assert np.hypot(*(final - goals[-1])) <= loop.goal_radius + env.config.v_max * env.config.dt
    assert sent[-1] == (0.0, 0.0) and (0.0, 0.0) in sent[:-1]   # stopped at goal 1, paused


def _fake_ros(monkeypatch, script):
    """Stand-ins for rclpy and the three message packages the ROS example uses: `spin` runs
    `script(node)`, which publishes messages and fires the node's timer, then stops as Ctrl-C."""
    import sys
    import types

    class Msg(types.SimpleNamespace):
        def __init__(self, **kw):
            super().__init__(**kw)

    def twist():
        return Msg(linear=Msg(x=None), angular=Msg(z=None))

    class Node:
        created = []

        def __init__(self, name):
            self.created.append(self)
            self.t, self.subs, self.published, self.logs, self.timer = 50.0, {}, [], [], None
            log = lambda level: lambda m, **kw: self.logs.append((level, m))  # noqa: E731
            self.logger = types.SimpleNamespace(info=log("info"), warn=log("warn"), error=log("error"))

        def get_clock(self):
            return types.SimpleNamespace(now=lambda: types.SimpleNamespace(
                nanoseconds=int(round(self.t * 1e9))))

        def get_logger(self):
            return self.logger

        def create_subscription(self, kind, topic, callback, qos):
            self.subs[kind.__name__] = callback

        def create_publisher(self, kind, topic, depth):
            return types.SimpleNamespace(publish=lambda m: self.published.append(
                (m.linear.x, m.angular.z)))

        def create_timer(self, period, callback):
            self.timer = callback

        def destroy_node(self):
            pass

    def spin(node):
        script(node)
        raise KeyboardInterrupt

    modules = {"rclpy": types.SimpleNamespace(init=lambda: None, spin=spin, shutdown=lambda: None),
               "rclpy.node": types.SimpleNamespace(Node=Node),
               "rclpy.qos": types.SimpleNamespace(qos_profile_sensor_data=None),
               "geometry_msgs.msg": types.SimpleNamespace(Twist=twist),
               "nav_msgs.msg": types.SimpleNamespace(Odometry=type("Odometry", (), {})),
               "sensor_msgs.msg": types.SimpleNamespace(Image=type("Image", (), {}))}
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    return Msg, Node.created


def test_ros2_example_stops_on_bad_readings_and_reports_them(monkeypatch, capsys):
    """examples/ros2_node.py against fake rclpy: zero velocity before any message, on a NaN
    pose and on a truncated image (the old frame then goes stale); logs each stop and the fault
    counts at exit."""
    import importlib.util
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    spec_ = importlib.util.spec_from_file_location("ros2_node", root / "examples" / "ros2_node.py")
    ros2_node = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(ros2_node)
    msg = None

    def stamp(node):
        sec = int(node.t)
        return msg(stamp=msg(sec=sec, nanosec=int(round((node.t - sec) * 1e9))))

    def image(node, data=None):
        data = np.full(24 * 32 * 3, 120, np.uint8).tobytes() if data is None else data
        node.subs["Image"](msg(encoding="rgb8", height=24, width=32, step=96, data=data,
                               header=stamp(node)))

    def odom(node, x=0.0):
        node.subs["Odometry"](msg(header=stamp(node), pose=msg(pose=msg(
            position=msg(x=x, y=0.0), orientation=msg(x=0.0, y=0.0, z=0.0, w=1.0)))))

    def script(node):
        node.timer()                                   # nothing received yet
        image(node), odom(node), node.timer()          # good: drives
        node.t += 0.2
        image(node), odom(node, x=math.nan), node.timer()   # NaN pose
        node.t += 0.2
        image(node, data=b"\0" * 10), odom(node), node.timer()   # truncated image: old frame
        node.t += 0.4
        image(node, data=b"\0" * 10), odom(node), node.timer()   # ... now 0.6 s old: stale

    msg, nodes = _fake_ros(monkeypatch, script)
    policy = root / "examples" / "policies" / "gtrl_lab_demo.npz"
    assert ros2_node.main(["--policy", str(policy), "--goals", "3", "0"]) == 0
    (node,) = nodes
    sent = node.published
    assert len(sent) == 6 and sent[0] == sent[2] == sent[4] == sent[5] == (0.0, 0.0)
    assert sent[1] != (0.0, 0.0) and sent[3] != (0.0, 0.0)
    stops = [m for level, m in node.logs if m.startswith("stopped")]
    assert stops == [f"stopped (zero velocity): {r}" for r in ("frame_error", "pose_invalid",
                                                               "frame_stale")]
    assert any(level == "error" and "malformed image" in m for level, m in node.logs)
    out = capsys.readouterr().out
    assert ("zero-velocity ticks by reason: {'frame_error': 1, 'pose_invalid': 1, "
            "'frame_stale': 1}") in out, out


def test_the_stop_is_sent_before_on_error_runs():
    """An on_error that raises (a logger that fails) must not keep the stop from being sent."""
    sent = []

    def on_error(e):
        sent.append("on_error")
        raise RuntimeError("logger down")

    loop = RobotLoop(_FakePolicy(), lambda: GOOD_FRAME, lambda: ((math.nan, 0.0, 0.0), 0.0),
                     lambda v, w: sent.append((v, w)), goal_xy=(1.0, 0.0), clock=lambda: 0.0,
                     on_error=on_error)
    with pytest.raises(RuntimeError, match="logger down"):
        loop.tick()
    assert sent == [(0.0, 0.0), "on_error"] and loop.faults == {"pose_invalid": 1}
