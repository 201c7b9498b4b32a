"""The committed example policy (examples/policies/) loads with the numpy runtime and drives."""
import pathlib

import numpy as np

from gtrl_jax.runtime.inference import load
from gtrl_jax.runtime.robot import goal_state

POLICY = pathlib.Path(__file__).resolve().parents[1] / "examples" / "policies" / "gtrl_lab_demo.npz"


def test_example_policy_loads_and_gives_finite_commands_within_limits():
    policy = load(POLICY)
    m = policy.meta
    assert (m["image_width"], m["image_height"], m["channels"], m["frames"]) == (32, 24, 3, 4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        stack = rng.integers(0, 256, (24, 32, 12), np.uint8)
        goal = goal_state(pose=(0.0, 0.0, 0.0), goal_xy=tuple(rng.uniform(-3, 3, 2)))
        v, omega = policy.act(stack, goal)
        assert np.isfinite([v, omega]).all()
        assert 0.0 <= v <= m["v_max"] + 1e-6 and abs(omega) <= m["omega_max"] + 1e-6


def test_example_policy_metadata_names_no_folder_of_the_machine_it_came_from():
    """A shipped file records where it came from by the run folder's name, never a path."""
    meta = load(POLICY).meta
    assert meta["source"].startswith("gtrl/checkpoints/4 (agent 0, seed 0")
    strings = [v for v in meta.values() if isinstance(v, str)]
    assert not any(s.startswith("/") or "/work/" in s or ":\\" in s for s in strings), strings
