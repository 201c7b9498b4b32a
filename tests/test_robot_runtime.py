"""Robot-side numpy helpers: goal state, resize, frame stacking, fail-safe loop."""
import math

import numpy as np
import pytest

from gtrl_jax.robot import FrameStacker, RobotLoop, goal_state, resize_frame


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
    meta = {"image_height": 2, "image_width": 2, "channels": 3, "frames": 2, "goal_lambda": 15.0}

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
