"""The robot never receives a non-finite command; bad policy files fail at load, in one line."""
import json
import math
import os
import stat

import jax
import numpy as np
import pytest

from gtrl_jax.runtime import inference, policy_file
from train import demos
from gtrl_jax.export import export_policy
from gtrl_jax.runtime.robot import RobotLoop
from test_export import random_obs, tiny

CFG, NETS = tiny("got")


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    params = NETS.init(jax.random.PRNGKey(0))
    path = tmp_path_factory.mktemp("safety") / "policy.npz"
    export_policy(params, CFG.model, path, CFG.camera)
    return path


def _arrays(path):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    return json.loads(arrays.pop(policy_file.META_KEY).tobytes()), arrays


def _write_raw(path, meta, arrays):
    """A file written past every check (what a damaged copy or another tool could leave)."""
    np.savez(path, **arrays, **{policy_file.META_KEY: np.frombuffer(json.dumps(meta).encode(), np.uint8)})


def _loop(policy, sent, errors):
    t = [0.0]
    frame = np.zeros((policy.meta["image_height"], policy.meta["image_width"], 3), np.uint8)
    return RobotLoop(policy, lambda: (frame, t[0]), lambda: ((0.0, 0.0, 0.0), t[0]),
                     lambda v, w: sent.append((v, w)), goal_xy=(2.0, 1.0), clock=lambda: t[0],
                     sleep=lambda s: t.__setitem__(0, t[0] + s), on_error=errors.append)


def test_nan_weights_are_refused_at_load(export, tmp_path):
    meta, arrays = _arrays(export)
    arrays["actor/mean/bias"] = np.array([np.nan, 0.0], np.float32)
    bad = tmp_path / "nan.npz"
    _write_raw(bad, meta, arrays)
    with pytest.raises(ValueError, match="actor/mean/bias.*NaN or inf"):
        inference.load(bad)


def test_act_raises_instead_of_returning_nan_and_the_loop_stops(export):
    policy = inference.load(export)
    image, goal = random_obs(CFG, np.random.default_rng(0))
    policy.act(image, goal)                                 # fine as loaded
    policy.mean_b = np.array([np.nan, np.inf], np.float32)   # weights damaged in memory
    with pytest.raises(FloatingPointError):
        policy.act(image, goal)
    sent, errors = [], []
    _loop(policy, sent, errors).run(max_ticks=3)
    assert sent == [(0.0, 0.0)] * 4 and all(isinstance(e, FloatingPointError) for e in errors)


class _BadPolicy:
    """A policy object (not ours) that returns whatever it is told."""
    meta = {"image_height": 4, "image_width": 4, "channels": 3, "frames": 2, "goal_lambda": 15.0,
            "v_max": 1.0, "omega_max": math.pi / 2, "control_period_s": 0.2}

    def __init__(self, command):
        self.command = command

    def act(self, stack, goal):
        return self.command


@pytest.mark.parametrize("command", [(math.nan, 0.0), (0.5, math.inf), (2.0, 0.0), (-0.1, 0.0),
                                     (0.5, 3.0)])
def test_robot_loop_sends_zero_for_non_finite_or_out_of_range_commands(command):
    sent, errors = [], []
    _loop(_BadPolicy(command), sent, errors).run(max_ticks=2)
    assert sent == [(0.0, 0.0)] * 3 and len(errors) == 2
    ok = []
    _loop(_BadPolicy((0.5, 0.2)), ok, []).run(max_ticks=1)
    assert ok[0] == (0.5, 0.2)


def test_wrong_shapes_name_parameter_expected_and_found(export, tmp_path):
    meta, arrays = _arrays(export)
    cases = {
        "kernel": ({**arrays, "encoder/block_0/qkv/kernel": np.zeros((8, 5), np.float32)},
                   meta, r"encoder/block_0/qkv/kernel.*shape \(8, 5\), expected \(8, 24\)"),
        "image size": (arrays, {**meta, "image_width": 32},
                       r"encoder/patch_embed/kernel.*shape \(96, 8\), expected \(192, 8\)"),
        "missing": ({k: v for k, v in arrays.items() if k != "actor/log_std/bias"}, meta,
                    "actor/log_std/bias.*missing"),
        "extra": ({**arrays, "encoder/block_9/qkv/kernel": np.zeros((8, 24), np.float32)}, meta,
                  "unexpected parameter"),
        "no model": (arrays, {k: v for k, v in meta.items() if k != "model"}, "no 'model' entry"),
    }
    for name, (a, m, pattern) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.npz"
        _write_raw(path, m, a)
        with pytest.raises(ValueError, match=pattern):
            inference.load(path)


def test_empty_file_is_one_value_error(tmp_path):
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        inference.load(empty)
    with pytest.raises(ValueError, match="is a folder"):
        inference.load(tmp_path)


@pytest.mark.parametrize("goal", [[5.0, 0.0], [-0.1, 0.0], [0.5, 1.5], [0.5, -3.2]])
def test_out_of_range_goals_are_refused(export, goal):
    policy = inference.load(export)
    image, _ = random_obs(CFG, np.random.default_rng(1))
    with pytest.raises(ValueError, match=r"goal_state\(pose, goal_xy\)"):
        policy.act(image, np.array(goal, np.float32))
    policy.act(image, np.array([1.0, -1.0], np.float32))     # the range's ends are fine


def test_outputs_get_the_umask_mode(export, tmp_path):
    old = os.umask(0o022)
    try:
        path = tmp_path / "p.npz"
        export_policy(NETS.init(jax.random.PRNGKey(1)), CFG.model, path, CFG.camera)
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
        folder = demos.save(tmp_path / "d", np.zeros((3, 2, 2, 3), np.uint8), np.zeros((3, 2)),
                            np.zeros((3, 2)), np.array([0, 3]), {"world": "x"})
        assert {stat.S_IMODE(p.stat().st_mode) for p in folder.iterdir()} == {0o644}
    finally:
        os.umask(old)
