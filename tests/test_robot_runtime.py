"""Robot-side numpy helpers: goal state, resize, frame stacking, fail-safe loop."""
import math

import numpy as np
import pytest

from gtrl_jax.runtime.robot import FrameStacker, RobotLoop, goal_state, resize_frame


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
    assert isinstance(errors[0], TimeoutError) and isinstance(errors[1], RuntimeError)
    np.testing.assert_allclose(policy.calls[0][1], [1 / 15, 0.0], atol=1e-7)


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
