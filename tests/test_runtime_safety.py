"""The robot never receives a non-finite command; bad policy files fail at load, in one line."""
import json
import math
import os
import stat

import jax
import numpy as np
import pytest

from gtrl_jax.runtime import inference, policy_file
from train import demonstrations
from gtrl_jax.export import export_policy
from gtrl_jax.runtime.robot import RobotLoop
from test_export import random_obs, tiny

CFG, NETS = tiny("got")


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    params = NETS.init(jax.random.PRNGKey(0))
    path = tmp_path_factory.mktemp("safety") / "policy.npz"
    export_policy(params, CFG.model, path, CFG.env_config)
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


BAD_META = {   # field -> a value `load` must refuse (the model's fields under "model.")
    "control_period_s": [0, -0.2, math.nan, 1e-4, 100.0, "0.2"],
    "frame_spacing_s": [0.0],
    "v_max": [math.nan, 0.0, -1.0, math.inf, "1.0", None],
    "omega_max": [math.inf, 0],
    "goal_lambda": [-15.0, 0.0, math.nan],
    "goal_radius": [0.0, math.nan],
    "image_height": [0, 12.0, True],
    "frames": [0],
    "channels": [2],
    "action_mapping": ["v = a0 * v_max; omega = a1 * omega_max"],
    "gelu": ["tanh"],
    "ln_eps": [1e-3],
    "source": [5],
    "model.encoder": ["resnet"],
    "model.blocks": [0, "2"],
    "model.heads": [-2],
    "model.ln_eps": [0.0, math.nan],
    "model.gelu_exact": [1],
    "model.grid": [[3], [3, 0], "3x4"],
    "model.actor_hidden": [[]],
    "model.goal_dim": [3],
    "model.image_width": [32],
}


@pytest.mark.parametrize("field,value", [(f, v) for f, vs in BAD_META.items() for v in vs])
def test_every_metadata_field_is_checked_at_load(export, tmp_path, field, value):
    """A control period of 0 (a robot loop at kHz), a NaN v_max, a negative goal normaliser, ...
    fail at load with the field named, not at the robot."""
    meta, arrays = _arrays(export)
    if field.startswith("model."):
        meta["model"][field[len("model."):]] = value
    else:
        meta[field] = value
    bad = tmp_path / "bad.npz"
    _write_raw(bad, meta, arrays)
    with pytest.raises(policy_file.PolicyFileError, match=f"metadata field '{field}'"):
        inference.load(bad)


def test_the_shipped_metadata_fields_pass_and_older_files_without_optional_ones_load(export, tmp_path):
    meta, arrays = _arrays(export)
    policy_file.check_meta(meta)
    for name in ("control_period_s", "frame_spacing_s", "goal_radius", "action_mapping", "gelu",
                 "ln_eps", "source", "created"):
        meta.pop(name, None)
    old = tmp_path / "old.npz"
    _write_raw(old, meta, arrays)
    inference.load(old)


def test_weights_that_overflow_once_folded_or_in_the_forward_pass_are_refused_at_load(export, tmp_path):
    meta, arrays = _arrays(export)
    huge = tmp_path / "huge.npz"          # every weight x1e30: finite, but not multiplied out
    _write_raw(huge, meta, {k: v * np.float32(1e30) for k, v in arrays.items()})
    with pytest.raises(policy_file.PolicyFileError, match="overflow float32 once multiplied out"):
        inference.load(huge)
    # folds finitely, but the actor's two hidden layers together overflow to inf - inf = NaN
    scaled = {k: v * np.float32(1e25) if k.startswith("actor/hidden_") and k.endswith("kernel")
              else v for k, v in arrays.items()}
    hidden = tmp_path / "hidden.npz"
    _write_raw(hidden, meta, scaled)
    with pytest.raises(policy_file.PolicyFileError, match="forward pass on a black image"):
        inference.load(hidden)


def test_wrong_shapes_name_parameter_expected_and_found(export, tmp_path):
    meta, arrays = _arrays(export)
    cases = {
        "kernel": ({**arrays, "encoder/block_0/qkv/kernel": np.zeros((8, 5), np.float32)},
                   meta, r"encoder/block_0/qkv/kernel.*shape \(8, 5\), expected \(8, 24\)"),
        "image size": (arrays, {**meta, "image_width": 32, "model": {**meta["model"], "image_width": 32}},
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
        export_policy(NETS.init(jax.random.PRNGKey(1)), CFG.model, path, CFG.env_config)
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
        folder = demonstrations.save(tmp_path / "d", np.zeros((3, 2, 2, 3), np.uint8),
                                     np.zeros((3, 2)), np.zeros((3, 2)), np.array([0, 3]),
                                     {"world": "x"})
        assert {stat.S_IMODE(p.stat().st_mode) for p in folder.iterdir()} == {0o644}
    finally:
        os.umask(old)
