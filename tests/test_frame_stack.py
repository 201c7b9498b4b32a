"""The frame-stack rule (gtrl_jax/runtime/frame_stack.py) shared by the env, the replay, the
demonstration datasets and the robot: hand-worked stacks, numpy and jax.numpy alike, a stack
grown frame by frame (env, robot) equal to one rebuilt from stored frames (replay, datasets),
and the robot's copy of the runtime still importable without jax."""
import pathlib
import shutil
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from envs.env_config import EnvConfig
from gtrl_jax.runtime import frame_stack as fs

RUNTIME = pathlib.Path(__file__).resolve().parents[1] / "gtrl_jax" / "runtime"


def _frame(value, c=1):
    return np.full((2, 3, c), value, np.uint8)


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax.numpy"])
def test_hand_worked_stacks_oldest_first(xp):
    # one grey pixel per frame, K = 3: 1 | 1 1 1 ; 2 | 1 1 2 ; 3 | 1 2 3 ; 4 | 2 3 4
    stack = fs.first_stack(xp.asarray(_frame(1)), 3, xp)
    assert stack.shape == (2, 3, 3) and stack.dtype == np.uint8
    want = [[1, 1, 1], [1, 1, 2], [1, 2, 3], [2, 3, 4]]
    got = [np.asarray(stack)[0, 0].tolist()]
    for v in (2, 3, 4):
        stack = fs.push(stack, xp.asarray(_frame(v)), 1, xp)
        got.append(np.asarray(stack)[0, 0].tolist())
    assert got == want and stack.dtype == np.uint8
    assert np.asarray(fs.newest(stack, 1))[0, 0].tolist() == [4]
    # RGB: channels stay together, frame by frame
    rgb = fs.push(fs.first_stack(xp.asarray(np.arange(3, dtype=np.uint8).reshape(1, 1, 3)), 2, xp),
                  xp.asarray(np.array([[[7, 8, 9]]], np.uint8)), 3, xp)
    assert np.asarray(rgb)[0, 0].tolist() == [0, 1, 2, 7, 8, 9]
    assert np.asarray(fs.history(xp.asarray([0, 1, 5]), 3, xp)).tolist() == \
        [[0, 0, 0], [0, 0, 1], [3, 4, 5]]


@pytest.mark.parametrize("channels, frames", [(3, 4), (1, 3), (3, 1)])
def test_grown_stacks_equal_rebuilt_stacks(channels, frames):
    """Env/robot (first_stack + push) and replay/datasets (history + from_frames) agree on every
    step of two episodes, in numpy and in jax.numpy, as uint8."""
    rng = np.random.default_rng(channels * 10 + frames)
    lengths = (5, 2)
    stored = rng.integers(0, 256, (sum(lengths), 4, 5, channels), dtype=np.uint8)
    start = np.repeat(np.cumsum((0,) + lengths[:-1]), lengths)   # each step's episode start
    step = np.arange(sum(lengths)) - start
    for xp in (np, jnp):
        rebuilt = fs.from_frames(xp.asarray(stored)[start[:, None] + fs.history(step, frames, np)], xp)
        assert rebuilt.shape == (len(stored), *fs.stack_shape(stored.shape[1:], frames))
        assert rebuilt.dtype == np.uint8
        for n, frame in enumerate(stored):
            grown = (fs.first_stack(xp.asarray(frame), frames, xp) if step[n] == 0
                     else fs.push(grown, xp.asarray(frame), channels, xp))
            np.testing.assert_array_equal(np.asarray(grown), np.asarray(rebuilt[n]))


def test_env_config_shapes():
    cfg = EnvConfig(image_width=64, image_height=48, channels=1, frames=3)
    assert (cfg.frame_shape, cfg.image_shape) == ((48, 64, 1), (48, 64, 3))
    assert EnvConfig().image_shape == (120, 160, 12)


def test_robot_copy_of_the_runtime_still_stacks(tmp_path):
    """What a robot copies (gtrl_jax/__init__.py, gtrl_jax/runtime/, gtrl_jax/encoders/), with
    jax, flax and gtrl_common unimportable."""
    package = RUNTIME.parent
    (tmp_path / "gtrl_jax").mkdir()
    shutil.copy(package / "__init__.py", tmp_path / "gtrl_jax" / "__init__.py")
    for sub in ("runtime", "encoders"):
        shutil.copytree(package / sub, tmp_path / "gtrl_jax" / sub,
                        ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import sys\n"
            "for name in ('jax', 'flax', 'gtrl_common'):\n"
            "    sys.modules[name] = None\n"
            "import numpy as np\n"
            "from gtrl_jax.runtime import robot\n"
            "s = robot.FrameStacker(2, 2, 1, 2)\n"
            "s.push(np.zeros((2, 2, 3), np.uint8))\n"
            "print(s.push(np.full((2, 2, 3), 9, np.uint8))[0, 0].tolist(), robot.frame_stack.__file__)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out[:2] == ["[0,", "9]"]
    assert out[2] == str(tmp_path / "gtrl_jax" / "runtime" / "frame_stack.py")
