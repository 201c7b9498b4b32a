"""The committed example policies (examples/policies/) load with the numpy runtime and drive."""
import pathlib

import numpy as np
import pytest

from gtrl_jax.runtime.inference import load
from gtrl_jax.runtime.robot import goal_state

FOLDER = pathlib.Path(__file__).resolve().parents[1] / "examples" / "policies"
POLICIES = sorted(FOLDER.glob("*.npz"))
# the camera each file was trained with (examples/policies/README.md)
CAMERA = {"gtrl_lab_demo.npz": (32, 24, 3, 4), "gtrl_lab_cpu.npz": (64, 48, 1, 4),
          "got_sac_lab_cpu.npz": (64, 48, 1, 4)}


def test_every_example_policy_is_described():
    assert POLICIES and {p.name for p in POLICIES} == set(CAMERA)
    readme = (FOLDER / "README.md").read_text()
    assert all(f"`{p.name}`" in readme for p in POLICIES)


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: p.name)
def test_example_policy_loads_and_gives_finite_commands_within_limits(path):
    policy = load(path)
    m = policy.meta
    w, h, c, f = CAMERA[path.name]
    assert (m["image_width"], m["image_height"], m["channels"], m["frames"]) == (w, h, c, f)
    rng = np.random.default_rng(0)
    for _ in range(5):
        stack = rng.integers(0, 256, (h, w, c * f), np.uint8)
        goal = goal_state(pose=(0.0, 0.0, 0.0), goal_xy=tuple(rng.uniform(-3, 3, 2)))
        v, omega = policy.act(stack, goal)
        assert np.isfinite([v, omega]).all()
        assert 0.0 <= v <= m["v_max"] + 1e-6 and abs(omega) <= m["omega_max"] + 1e-6


@pytest.mark.parametrize("path", POLICIES, ids=lambda p: p.name)
def test_example_policy_metadata_names_no_folder_of_the_machine_it_came_from(path):
    """A shipped file records where it came from by the run folder's name, never a path."""
    meta = load(path).meta
    assert "/checkpoints/" in meta["source"] and "(agent 0, seed 0" in meta["source"]
    strings = [v for v in meta.values() if isinstance(v, str)]
    assert not any(s.startswith("/") or "/work/" in s or ":\\" in s for s in strings), strings
