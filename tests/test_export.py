"""Export + numpy runtime: parity with the JAX actor, format checks, no jax import."""
import json
import math
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from gtrl_jax.runtime import inference, policy_file, reference_forward
from gtrl_common.errors import GTRLError
from gtrl_jax.export import JaxPolicy, export_policy
from gtrl_jax.networks import make_networks
from model_spec import spec

TINY = dict(image_height=12, image_width=16, channels=3, frames=2, grid=(3, 4), dim=8,
            blocks=2, heads=2, head_dim=4, mlp_dim=16, actor_hidden=(16, 16),
            critic_hidden=(8,), goal_embed_dim=4, conv_channels=(4, 6), conv_kernel=3)
VARIANTS = {
    "got": dict(encoder="got"),
    "got_tanh_gelu_1block": dict(encoder="got", blocks=1, gelu_exact=False),
    "vit_cls": dict(encoder="vit"),
    "vit_mean_sincos": dict(encoder="vit", vit_pool="mean", vit_posemb="sincos"),
    "convnet": dict(encoder="convnet"),
}
ACTION = dict(v_max=1.0, omega_max=math.pi / 2)


def tiny(variant="got"):
    """(spec, networks) of a tiny model of `variant` and the EnvConfig with its geometry."""
    cfg = spec(**{**TINY, **VARIANTS[variant]})
    return cfg, make_networks(cfg.model, cfg.image_shape)


def random_obs(cfg, rng):
    image = rng.integers(0, 256, (cfg.image_height, cfg.image_width, cfg.in_channels), np.uint8)
    goal = np.array([rng.uniform(0, 1), rng.uniform(-1, 1)], np.float32)
    return image, goal


@pytest.fixture(scope="module", params=sorted(VARIANTS))
def exported(request, tmp_path_factory):
    cfg, nets = tiny(request.param)
    params = nets.init(jax.random.PRNGKey(3))
    path = tmp_path_factory.mktemp("export") / f"{request.param}.npz"
    export_policy(params, cfg.model, path, cfg.env_config, source="test")
    return cfg, params, path


def test_numpy_runtime_matches_jax_actor(exported):
    cfg, params, path = exported
    policy = inference.load(path)
    twin = JaxPolicy(params, cfg.model, cfg.image_shape, **ACTION)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(8):
        image, goal = random_obs(cfg, rng)
        a_np, a_jax = policy.act_normalized(image, goal), twin.act_normalized(image, goal)
        assert a_np.shape == (2,) and a_np.dtype == np.float32
        worst = max(worst, float(np.max(np.abs(a_np - a_jax))))
        np.testing.assert_allclose(policy.act(image, goal), twin.act(image, goal), atol=1e-5)
    assert worst < 1e-5, worst


def test_fast_runtime_matches_the_plain_reference(exported):
    """The folded runtime against the forward pass written plainly (float64, no shortcut),
    both reading the same file: the fast path's rewrites are exact."""
    cfg, _, path = exported
    policy = inference.load(path)
    meta, params = reference_forward.read(path)
    rng = np.random.default_rng(2)
    for _ in range(4):
        image, goal = random_obs(cfg, rng)
        np.testing.assert_allclose(policy.act_normalized(image, goal),
                                   reference_forward.act_normalized(meta, params, image, goal),
                                   atol=2e-6)


def _perturbed(params, key, qkv_gain):
    """params + N(0, 0.3²) everywhere (LayerNorm scales/biases and all biases leave their
    init values), query/key/value kernels times qkv_gain (large logits)."""
    leaves, tree = jax.tree_util.tree_flatten_with_path(params)
    out = []
    for (path, a), k in zip(leaves, jax.random.split(key, len(leaves))):
        a = np.asarray(a) + 0.3 * np.asarray(jax.random.normal(k, a.shape))
        gain = qkv_gain if any(getattr(p, "key", None) == "qkv" for p in path) else 1.0
        out.append((a * gain).astype(np.float32))
    return jax.tree_util.tree_unflatten(tree, out)


@pytest.mark.parametrize("variant", [pytest.param("got", marks=pytest.mark.slow),   # ~9 s each
                                     "got_tanh_gelu_1block",
                                     pytest.param("vit_cls", marks=pytest.mark.slow),
                                     "vit_mean_sincos"])
def test_runtime_folds_hold_for_perturbed_weights(variant, tmp_path):
    """The runtime's weight folding (LayerNorm, centred residual stream, attention and MLP
    products) on weights far from init; gain 4 makes the logits large enough that the
    softmax must keep its max shift, gain 1 lets it skip the shift: both paths are checked."""
    cfg, nets = tiny(variant)
    params = nets.init(jax.random.PRNGKey(3))
    for gain, shift in ((1.0, False), (4.0, True)):
        noisy = _perturbed(params, jax.random.PRNGKey(5), gain)
        path = tmp_path / f"g{gain}.npz"
        export_policy(noisy, cfg.model, path, cfg.env_config, source="test")
        policy = inference.load(path)
        assert [b["softmax_shift"] for b in policy.encoder.blocks] == [shift] * cfg.blocks
        twin = JaxPolicy(noisy, cfg.model, cfg.image_shape, **ACTION)
        meta, plain = reference_forward.read(path)
        rng = np.random.default_rng(0)
        for _ in range(6):
            image, goal = random_obs(cfg, rng)
            fast = policy.act_normalized(image, goal)
            np.testing.assert_allclose(fast, twin.act_normalized(image, goal), atol=1e-5)
            np.testing.assert_allclose(fast, reference_forward.act_normalized(meta, plain, image, goal),
                                       atol=1e-5)


def test_meta_round_trip(exported):
    cfg, _, path = exported
    meta = inference.load(path).meta
    assert meta["format_version"] == policy_file.FORMAT_VERSION
    assert meta["model"]["encoder"] == cfg.encoder and meta["frames"] == cfg.frames
    assert meta["goal_lambda"] == 15.0 and meta["source"] == "test"


def test_bad_inputs_are_value_errors(exported, tmp_path):
    cfg, params, path = exported
    policy = inference.load(path)
    image, goal = random_obs(cfg, np.random.default_rng(1))
    for bad_image, bad_goal in [(image.astype(np.float32), goal), (image[:-1], goal),
                                (image, np.array([np.nan, 0.0])), (image, goal[:1])]:
        with pytest.raises(ValueError):
            policy.act(bad_image, bad_goal)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a gtrl policy"):
        inference.load(junk)
    with pytest.raises(ValueError, match="does not exist"):
        inference.load(tmp_path / "missing.npz")
    plain = tmp_path / "plain.npz"
    np.savez(plain, w=np.zeros(3))
    with pytest.raises(ValueError, match="__meta__"):
        inference.load(plain)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(arrays["__meta__"].tobytes())
    meta["format_version"] = 999
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    other = tmp_path / "v999.npz"
    np.savez(other, **arrays)
    with pytest.raises(ValueError, match="format version 999"):
        inference.load(other)


def test_export_refuses_bad_params_and_is_atomic(exported, tmp_path):
    cfg, params, path = exported
    with pytest.raises(GTRLError):
        export_policy({"actor": params["actor"]}, cfg.model, tmp_path / "x.npz", cfg.env_config)
    nan_params = jax.tree_util.tree_map(lambda a: a * np.nan, params)
    target = tmp_path / "good.npz"
    export_policy(params, cfg.model, target, cfg.env_config)
    before = target.read_bytes()
    with pytest.raises(GTRLError, match="non-finite"):
        export_policy(nan_params, cfg.model, target, cfg.env_config)
    assert target.read_bytes() == before  # a failed export never overwrites a good one
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp")] == []
    with pytest.raises(GTRLError, match="does not exist"):
        export_policy(params, cfg.model, tmp_path / "no" / "dir.npz", cfg.env_config)


def test_runtime_imports_without_jax(exported):
    _, _, path = exported
    code = ("import sys, numpy as np\n"
            "from gtrl_jax.runtime.inference import load\n"
            "from gtrl_jax.runtime.robot import FrameStacker, RobotLoop, goal_state\n"
            f"p = load({str(path)!r})\n"
            "m = p.meta\n"
            "img = np.zeros((m['image_height'], m['image_width'], m['channels'] * m['frames']), np.uint8)\n"
            "p.act(img, np.zeros(2, np.float32))\n"
            "bad = [n for n in ('jax', 'flax', 'mujoco', 'optax', 'orbax') if n in sys.modules]\n"
            "assert not bad, bad\n")
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


# --- from a trained run: `gtrl export` + parity on real env observations ---------------------

@pytest.fixture(scope="module")
def smoke_run(smoke_run_dir):
    return smoke_run_dir["dir"]              # the session's smoke run (tests/conftest.py)


@pytest.mark.slow
def test_gtrl_export_of_a_run_matches_its_jax_twin_on_env_observations(smoke_run, tmp_path):
    from envs import make_env
    from cli import main as cli
    from train.policies import jax_policy, load_agent

    out = tmp_path / "policy.npz"
    assert cli.main(["export", "--run", str(smoke_run), "--out", str(out), "--seed", "1"]) == 0
    policy = inference.load(out)
    twin = jax_policy(smoke_run, agent=1)
    other = jax_policy(smoke_run, agent=0)
    _, cfg, _ = load_agent(smoke_run, None, 1)
    env = make_env(cfg.world, cfg.env)
    assert policy.meta["v_max"] == cfg.env.v_max and "agent 1" in policy.meta["source"]
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    reset, step = jax.jit(env.reset), jax.jit(env.step)      # eagerly each call costs ~10 s
    states = [reset(k) for k in keys]
    states.append(step(states[0], np.array([0.5, -0.3], np.float32)))
    differs = False
    for st in states:
        image, goal = np.asarray(st.obs["image"]), np.asarray(st.obs["goal"])
        a_np = policy.act_normalized(image, goal)
        np.testing.assert_allclose(a_np, twin.act_normalized(image, goal), atol=1e-5)
        differs |= bool(np.max(np.abs(a_np - other.act_normalized(image, goal))) > 1e-4)
    assert differs  # the file holds agent 1, not agent 0
    # the source names the run folder, never its absolute path (a shipped file would carry it)
    source = policy.meta["source"]
    assert source.startswith(f"{smoke_run.name}/checkpoints/") and str(smoke_run.parent) not in source
    # an existing file (a robot's) is replaced only with --force
    before = out.read_bytes()
    assert cli.main(["export", "--run", str(smoke_run), "--out", str(out)]) == 2
    assert out.read_bytes() == before
    assert cli.main(["export", "--run", str(smoke_run), "--out", str(out), "--force"]) == 0
    assert "agent 0" in inference.load(out).meta["source"]


def test_gtrl_export_refuses_to_replace_an_existing_file_without_force(tmp_path, capsys):
    from cli import main as cli

    out = tmp_path / "policy.npz"
    out.write_bytes(b"the robot's policy")
    assert cli.main(["export", "--run", str(tmp_path / "none"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "exists" in err and "--force" in err, err
    assert out.read_bytes() == b"the robot's policy"
    # with --force the file may be replaced: the next check (the run) is what fails here
    assert cli.main(["export", "--run", str(tmp_path / "none"), "--out", str(out), "--force"]) == 2
    assert "not a folder" in capsys.readouterr().err
    (tmp_path / "robot.npz").mkdir()
    assert cli.main(["export", "--run", str(tmp_path), "--out", str(tmp_path / "robot.npz"),
                     "--force"]) == 2
    assert "is a folder" in capsys.readouterr().err


@pytest.mark.slow
def test_gtrl_export_bad_input(smoke_run, tmp_path, capsys):
    from cli import main as cli

    cases = [(["--run", str(smoke_run), "--out", str(tmp_path / "p.npz"), "--seed", "5"],
              "out of range"),
             (["--run", str(smoke_run), "--out", str(tmp_path / "p.txt")], "must end in .npz"),
             (["--run", str(tmp_path / "none"), "--out", str(tmp_path / "p.npz")], "not a folder")]
    for argv, message in cases:
        assert cli.main(["export", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "p.npz").exists()


def test_gelu_matches_erf_definition():
    x = np.linspace(-12, 12, 40001, dtype=np.float32)
    ref = np.array([0.5 * v * (1 + math.erf(v / math.sqrt(2))) for v in x.astype(np.float64)])
    got = inference.gelu(x, exact=True)
    assert np.max(np.abs(got - ref) / np.maximum(1.0, np.abs(ref))) < 1e-6
    tanh_ref = 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x.astype(np.float64) ** 3)))
    assert np.max(np.abs(inference.gelu(x, exact=False) - tanh_ref)) < 1e-5
    huge = np.array([-3e38, -1e6, 1e6, 3e38], np.float32)  # R(|x|) overflows: tanh(inf) = 1
    for exact in (True, False):
        g = inference.gelu(huge, exact=exact)
        assert np.all(np.isfinite(g)) and np.all(np.abs(g - np.maximum(huge, 0)) <= 1e-7 * np.abs(huge))
