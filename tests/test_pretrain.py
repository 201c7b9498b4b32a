"""Imitation pre-training on a tiny real dataset: it beats the untrained model on validation,
keeps the best-validation weights, writes what `gtrl train --init` loads (arrays compared), works
for got/vit/convnet and the CIL baseline (evaluated as a policy), and fails clearly on bad input."""
import csv
import json

import jax
import numpy as np
import pytest

from eval.evaluate import evaluate_imitation
from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError
from test_demonstrations import tiny_demos_dir
from train import demonstrations
from train import policies
from train import pretrain as pt
from train import train_config as tc
from gtrl_jax.compile_options import fast_compile_options

pytestmark = pytest.mark.slow   # end-to-end: `pytest -m "not slow"` skips it

SMOKE_MODEL = tc.preset("smoke").model          # the tiny model of `gtrl train --preset smoke`
FAST_COMPILE = fast_compile_options(True)
FAST = pt.PretrainConfig(epochs=4, patience=3, batch_size=16)


def tiny_model(kind):
    return dataclass_flags.replace(SMOKE_MODEL, encoder="convnet" if kind == "cil" else kind)


@pytest.fixture(scope="module")
def demos():
    return demonstrations.load(tiny_demos_dir())


@pytest.fixture(scope="module")
def got_run(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("pre") / "got"
    cfg = dataclass_flags.replace(FAST, epochs=25, patience=25)
    return out, pt.pretrain(demos, tiny_model("got"), cfg, out, kind="got", log=lambda *_: None)


def test_pretrained_beats_untrained_and_keeps_best(got_run, demos):
    out, summary = got_run
    assert summary["best_val_rmse"] < 0.8 * summary["untrained_val_rmse"]
    rows = list(csv.DictReader(open(out / "loss.csv")))
    vals = [float(r["val_rmse"]) for r in rows]
    assert float(rows[0]["epoch"]) == 0 and vals[0] == pytest.approx(summary["untrained_val_rmse"])
    assert min(vals) == pytest.approx(summary["best_val_rmse"])
    assert (out / "loss.png").stat().st_size > 0
    # the saved policy IS the best-validation model: recompute its validation RMSE
    policy, params, cfg, meta = policies.load_imitation_policy(out)
    _, val_idx = demonstrations.split_episodes(demos, FAST.val_fraction, FAST.seed)
    obs = {"image": demos.stacks(val_idx, meta["frames"]), "goal": demos.goal[val_idx]}
    pred = np.asarray(policy.deterministic_action(params, obs))
    rmse = float(np.sqrt(np.mean((pred - demos.action[val_idx]) ** 2)))
    assert rmse == pytest.approx(summary["best_val_rmse"], rel=1e-4)


def test_train_init_loads_the_saved_weights(got_run):
    out, _ = got_run
    from gtrl_jax.networks import make_networks

    demos = demonstrations.load(tiny_demos_dir())
    env_config = pt.env_config_of(demos)
    nets = make_networks(SMOKE_MODEL, pt.image_shape_of(demos))
    template = jax.eval_shape(nets.init, jax.random.PRNGKey(0))
    loaded = policies.load_pretrained(out / "policy.npz", SMOKE_MODEL, env_config, template)
    saved = dict(np.load(out / "policy.npz"))
    fresh = nets.init(jax.random.PRNGKey(0))
    flat = jax.tree_util.tree_flatten_with_path(loaded)[0]
    assert len(flat) == len([k for k in saved if k != "__meta__"])
    for path, leaf in flat:
        name = "/".join(str(getattr(k, "key", k)) for k in path)
        np.testing.assert_array_equal(leaf, saved[name])
    assert not np.allclose(loaded["actor"]["mean"]["kernel"], fresh["actor"]["mean"]["kernel"])
    with pytest.raises(GTRLError, match="another model or camera"):
        other = dataclass_flags.replace(SMOKE_MODEL, dim=16)
        policies.load_pretrained(out / "policy.npz", other, env_config, jax.eval_shape(
            make_networks(other, nets.image_shape).init, jax.random.PRNGKey(0)))


@pytest.mark.parametrize("kind", ["vit", "convnet"])
def test_other_encoders_pretrain_and_export(kind, demos, tmp_path):
    s = pt.pretrain(demos, tiny_model(kind), FAST, tmp_path / kind, kind=kind, log=lambda *_: None)
    assert s["best_val_rmse"] < s["untrained_val_rmse"]
    meta = json.loads(np.load(tmp_path / kind / "policy.npz")["__meta__"].tobytes())
    assert meta["model"]["encoder"] == kind


def test_cil_baseline_trains_and_is_evaluated_as_a_policy(demos, tmp_path):
    s = pt.pretrain(demos, tiny_model("cil"), dataclass_flags.replace(FAST, epochs=6), tmp_path / "cil",
                    kind="cil", log=lambda *_: None)
    assert s["best_val_rmse"] < s["untrained_val_rmse"] and s["policy"].endswith("cil.npz")
    res = evaluate_imitation(tmp_path / "cil", "open_room", pt.env_config_of(demos), num_seeds=1,
                             episodes=3, jit_options=FAST_COMPILE)
    assert res["unfinished_episodes"] == 0 and len(res["per_seed"]) == 1
    rates = res["per_seed"][0]
    assert rates["success"] + rates["collision"] + rates["timeout"] == pytest.approx(1.0)


def test_bad_inputs_are_clear_errors(demos, tmp_path):
    from cli.main import main

    assert main(["pretrain", "--demos", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["pretrain", "--demos", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    with pytest.raises(GTRLError, match="conflicts"):
        pt.model_for_demos(demos, "got", {"encoder": "vit"})
    with pytest.raises(GTRLError, match="not divisible"):
        pt.model_for_demos(demos, "got", {"grid": (5, 4)})        # 12 x 16 frames
    with pytest.raises(GTRLError, match="policy kind"):
        pt.model_for_demos(demos, "resnet")
    with pytest.raises(GTRLError, match="does not exist"):
        policies.load_imitation_policy(tmp_path / "nope.npz")
    with pytest.raises(GTRLError, match="val_fraction"):
        pt.PretrainConfig(val_fraction=1.0)
    cil = pt.model_for_demos(demos, "cil", {"dim": 8, "grid": (4, 4), "conv_channels": (4, 8),
                                            "conv_kernel": 3})
    assert (pt.image_shape_of(demos)[1], cil.encoder, cil.dim) == (16, "convnet", 8)
