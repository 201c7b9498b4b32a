"""Adding an encoder is one file plus its registration: tests/toy_encoder.py, registered on
import, builds networks, takes a SAC step, exports and runs in the numpy runtime."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import toy_encoder  # registers "toy_mean"
from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError
from gtrl_jax import encoders, sac
from gtrl_jax.export import JaxPolicy, export_policy
from gtrl_jax.model_config import ModelConfig
from gtrl_jax.networks import make_networks
from gtrl_jax.replay import Batch
from gtrl_jax.runtime import inference, policy_file
from train.train_config import preset


def _batch(key, shape, size, goal_dim=2):
    k = jax.random.split(key, 5)
    obs = lambda key: {"image": jax.random.randint(key, (size, *shape), 0, 256).astype(jnp.uint8),  # noqa: E731
                       "goal": jax.random.uniform(key, (size, goal_dim), minval=-1.0, maxval=1.0)}
    return Batch(obs=obs(k[0]), action=jax.random.uniform(k[1], (size, 2), minval=-1.0, maxval=1.0),
                 reward=jax.random.normal(k[2], (size,)), terminal=jnp.zeros((size,)),
                 next_obs=obs(k[3]))


def test_the_builtin_encoders_are_registered_and_unknown_kinds_refused():
    assert encoders.names()[:3] == ("got", "vit", "convnet")
    assert [encoders.get(n).attention for n in ("got", "vit", "convnet")] == [True, True, False]
    assert encoders.GoT is encoders.module_class("got") and encoders.ConvNet.__name__ == "ConvNet"
    with pytest.raises(GTRLError, match="choose one of"):
        encoders.get("resnet")
    with pytest.raises(GTRLError, match="encoder must be one of"):
        ModelConfig(encoder="resnet")
    with pytest.raises(ValueError, match="registered already"):
        encoders.register(encoders.Encoder(**{**vars(encoders.get("got")), "module_name": "X"}))


def test_a_toy_encoder_in_one_file_trains_exports_and_runs_in_the_numpy_runtime(tmp_path):
    cfg = preset("smoke")
    model = dataclass_flags.replace(cfg.model, encoder=toy_encoder.NAME)
    shape = cfg.image_shape
    nets = make_networks(model, shape)
    params = nets.init(jax.random.PRNGKey(0))
    assert {k: {n: a.shape for n, a in v.items()} for k, v in params["encoder"].items()} == {
        "embed": {"kernel": (shape[2], model.dim), "bias": (model.dim,)}}
    assert nets.latent_dim == model.dim + model.goal_dim

    h, layout = cfg.sac, model.critic_layout
    state, metrics = jax.jit(lambda s, b, k: sac.update(s, b, k, nets, h, layout))(
        sac.init_state(params, h, layout), _batch(jax.random.PRNGKey(1), shape, cfg.batch_size),
        jax.random.PRNGKey(2))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    trained = state.params
    assert not np.allclose(trained["encoder"]["embed"]["kernel"], params["encoder"]["embed"]["kernel"])

    path = tmp_path / "toy.npz"
    export_policy(trained, model, path, cfg.env, source="toy")     # -> write_policy_file
    policy = inference.load(path)
    assert policy.kind == toy_encoder.NAME and isinstance(policy.encoder, toy_encoder.FoldedToy)
    twin = JaxPolicy(trained, model, shape, v_max=cfg.env.v_max, omega_max=cfg.env.omega_max)
    rng = np.random.default_rng(0)
    for _ in range(5):
        image = rng.integers(0, 256, shape, np.uint8)
        goal = np.array([rng.uniform(0, 1), rng.uniform(-1, 1)], np.float32)
        np.testing.assert_allclose(policy.act_normalized(image, goal),
                                   twin.act_normalized(image, goal), atol=1e-5)


def test_the_policy_file_checks_a_registered_encoders_shapes_and_fields(tmp_path):
    cfg = preset("smoke")
    model = dataclass_flags.replace(cfg.model, encoder=toy_encoder.NAME)
    params = make_networks(model, cfg.image_shape).init(jax.random.PRNGKey(0))
    meta = export_policy(params, model, tmp_path / "toy.npz", cfg.env)
    assert policy_file.expected_shapes(meta)["encoder/embed/kernel"] == (cfg.image_shape[2], model.dim)
    with np.load(tmp_path / "toy.npz") as data:
        arrays = {k: data[k] for k in data.files if k != policy_file.META_KEY}
    with pytest.raises(policy_file.PolicyFileError, match="encoder/embed/kernel"):
        policy_file.validate(meta, {**arrays, "encoder/embed/kernel": np.zeros((1, 1), np.float32)})
    bad = json.loads(json.dumps(meta))
    bad["model"]["dim"] = 0
    with pytest.raises(policy_file.PolicyFileError, match="model.dim"):
        policy_file.validate(bad, arrays)
