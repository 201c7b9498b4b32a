"""bench/onnx_policy.py: the ONNX twin of a policy export matches the numpy runtime in onnxruntime."""
import importlib.util
import math
import pathlib

import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from gtrl_jax.runtime import inference  # noqa: E402
from gtrl_jax.export import export_policy  # noqa: E402
from gtrl_jax.networks import make_networks  # noqa: E402
from model_spec import spec  # noqa: E402  (tests/: a ModelConfig with the env's image geometry)

_SPEC = importlib.util.spec_from_file_location(
    "onnx_policy", pathlib.Path(__file__).resolve().parents[1] / "bench" / "onnx_policy.py")
onnx_policy = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(onnx_policy)

TINY = dict(image_height=12, image_width=16, channels=3, frames=2, grid=(3, 4), dim=8,
            blocks=2, heads=2, head_dim=4, mlp_dim=16, actor_hidden=(16, 16),
            critic_hidden=(8,), goal_embed_dim=4, conv_channels=(4, 6), conv_kernel=3)
TOL = 2e-5


def _export(tmp_path, cfg, name, noise=0.3):
    """Export random parameters of cfg's (a model_spec.Spec) shapes (jax.eval_shape: no init compiled): kernels
    N(0, 1/fan_in), LayerNorm scales 1 + N(0, noise²), biases N(0, noise²), position
    embeddings and class token N(0, 1), so the activations and actions are not trivial."""
    shapes = jax.eval_shape(make_networks(cfg.model, cfg.image_shape).init, jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)

    def fill(path, leaf):
        name, shape = path[-1].key, leaf.shape
        if name == "kernel":
            return rng.standard_normal(shape) / math.sqrt(math.prod(shape[:-1]))
        if name == "scale":
            return 1.0 + noise * rng.standard_normal(shape)
        return (noise if name == "bias" else 1.0) * rng.standard_normal(shape)

    params = jax.tree_util.tree_map_with_path(lambda p, x: fill(p, x).astype(np.float32), shapes)
    path = tmp_path / f"{name}.npz"
    export_policy(params, cfg.model, path, cfg.env_config, source="test")
    return path


def _session(model):
    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def _worst_diff(path, cfg, variant, gelu="erf", n=4):
    policy = inference.load(path)
    sess = _session(onnx_policy.build_onnx(path, variant, gelu))
    rng = np.random.default_rng(0)
    worst, moved = 0.0, 0.0
    for _ in range(n):
        image = rng.integers(0, 256, (cfg.image_height, cfg.image_width, cfg.in_channels), np.uint8)
        goal = np.array([rng.uniform(0, 1), rng.uniform(-1, 1)], np.float32)
        (a,) = sess.run(["action"], {"image": image, "goal": goal})
        ref = policy.act_normalized(image, goal)
        assert a.shape == (2,) and a.dtype == np.float32
        worst = max(worst, float(np.max(np.abs(a - ref))))
        moved = max(moved, float(np.max(np.abs(ref))))
    assert moved > 0.05  # the actions are not all ~0: the comparison means something
    return worst


CASES = {
    "got": (dict(encoder="got"), ("plain", "goal_row"), ("erf", "op")),
    "got_tanh_gelu_1block": (dict(encoder="got", blocks=1, gelu_exact=False),
                             ("plain", "goal_row"), ("erf", "op")),
    "vit_cls": (dict(encoder="vit"), ("plain", "goal_row"), ("erf",)),
    "vit_mean_sincos": (dict(encoder="vit", vit_pool="mean", vit_posemb="sincos"), ("plain",), ("erf",)),
    "convnet": (dict(encoder="convnet"), ("plain",), ("erf",)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_onnx_twin_matches_numpy_runtime(case, tmp_path):
    overrides, variants, gelus = CASES[case]
    cfg = spec(**{**TINY, **overrides})
    path = _export(tmp_path, cfg, case)
    for variant in variants:
        for gelu in gelus:
            worst = _worst_diff(path, cfg, variant, gelu)
            assert worst < TOL, (variant, gelu, worst)
    if "goal_row" not in variants:
        with pytest.raises(ValueError, match="goal_row"):
            onnx_policy.build_onnx(path, "goal_row")


def test_default_size_got_both_variants(tmp_path):
    cfg = spec()  # 160x120 RGB x4, D=32, 2 blocks, 4 heads x 64, MLP 2048
    path = _export(tmp_path, cfg, "default")
    for variant in onnx_policy.VARIANTS:
        worst = _worst_diff(path, cfg, variant, n=3)
        assert worst < TOL, (variant, worst)


def test_save_onnx_writes_a_checked_model(tmp_path):
    cfg = spec(**TINY)
    path = _export(tmp_path, cfg, "got")
    out = onnx_policy.save_onnx(path, tmp_path / "got.onnx", "goal_row")
    model = onnx.load(out)
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["image", "goal"]
    assert [o.name for o in model.graph.output] == ["action"]
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    image = np.zeros((cfg.image_height, cfg.image_width, cfg.in_channels), np.uint8)
    goal = np.array([0.5, 0.0], np.float32)
    np.testing.assert_allclose(sess.run(None, {"image": image, "goal": goal})[0],
                               inference.load(path).act_normalized(image, goal), atol=TOL)
    with pytest.raises(ValueError):
        onnx_policy.build_onnx(path, "no_such_variant")
