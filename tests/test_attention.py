"""eval.attention: inequality indices, readout attention, rollout, flow, figures, perturbation,
each against hand-computed values or brute-force references written here."""
import itertools
import math

import numpy as np
import pytest
from PIL import Image

from eval.attention import (attention_figure, attention_flow, gini, patch_map, perturb_attention,
                            readout_attention, rollout, save_attention_grid, shannon)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Two blocks over 3 tokens, worked by hand. Block 1's heads average to M1, block 2's to M2:
M1_HEADS = np.array([np.eye(3), [[0, 1, 0], [0, 1, 0], [0, 1, 0]]])
M2 = np.array([[0, 0, 1], [1 / 3, 1 / 3, 1 / 3], [0, 1, 0]])
# A' = 0.5 M + 0.5 I (rows already sum to 1):
A1 = np.array([[0.75, 0.25, 0], [0, 1, 0], [0, 0.25, 0.75]])
A2 = np.array([[0.5, 0, 0.5], [1 / 6, 2 / 3, 1 / 6], [0, 0.5, 0.5]])
# R = A2 @ A1, row by row: 0.5 A1[0] + 0.5 A1[2]; A1[0]/6 + 2 A1[1]/3 + A1[2]/6;
# 0.5 A1[1] + 0.5 A1[2]
ROLLOUT = np.array([[0.375, 0.25, 0.375], [0.125, 0.75, 0.125], [0, 0.625, 0.375]])


def random_attention(rng, blocks, tokens, batch=None, heads=2):
    shape = (blocks,) + (() if batch is None else (batch,)) + (heads, tokens, tokens)
    x = np.exp(2 * rng.normal(size=shape))
    return tuple(x / x.sum(-1, keepdims=True))


def gini_double_sum(p):
    p = np.asarray(p, np.float64)
    return np.abs(p[:, None] - p[None, :]).sum() / (2 * p.size * p.sum())


# ---------- gini / shannon ----------

def test_gini_shannon_hand_values():
    n = 64
    assert gini(np.full(n, 1 / n)) == pytest.approx(0, abs=1e-12)
    assert shannon(np.full(n, 1 / n)) == pytest.approx(math.log(n))
    one_hot = np.eye(n)[5]
    assert gini(one_hot) == pytest.approx((n - 1) / n)
    assert shannon(one_hot) == 0
    assert gini([0.25, 0.75]) == pytest.approx(0.25)        # |0.25 - 0.75| * 2 / (2 * 2 * 1)
    # -(0.25 ln 0.25 + 0.75 ln 0.75) = 0.25 * 1.3862944 + 0.75 * 0.2876821
    assert shannon([0.25, 0.75]) == pytest.approx(0.5623351, abs=1e-7)
    assert shannon([1.0, 3.0]) == pytest.approx(0.5623351, abs=1e-7)   # normalised first


def test_gini_matches_double_sum_and_vectorises():
    rng = np.random.default_rng(0)
    p = rng.exponential(size=(3, 4, 17))
    want = np.array([[gini_double_sum(row) for row in rows] for rows in p])
    np.testing.assert_allclose(gini(p), want, rtol=1e-12)
    np.testing.assert_allclose(gini(np.moveaxis(p, -1, 0), axis=0), want, rtol=1e-12)
    with pytest.raises(ValueError, match="non-negative"):
        gini([0.5, -0.1])


def test_shannon_vectorises():
    p = np.array([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(shannon(p), [math.log(2), 0.0])
    np.testing.assert_allclose(shannon(p.T, axis=0), [math.log(2), 0.0])


# ---------- readout attention ----------

def test_readout_attention_hand_example():
    attn = np.zeros((1, 2, 3, 3))
    attn[0, 0, 0] = [0.5, 0.125, 0.375]
    attn[0, 1, 0] = [0.0, 0.75, 0.25]
    np.testing.assert_allclose(readout_attention(attn), [[[0.25, 0.75], [0.75, 0.25]]])
    np.testing.assert_allclose(readout_attention(attn, renormalise=False),
                               [[[0.125, 0.375], [0.75, 0.25]]])
    np.testing.assert_allclose(readout_attention(attn, patches=2), readout_attention(attn))


def test_readout_attention_refuses_mean_pool():
    with pytest.raises(ValueError, match="mean-pool"):
        readout_attention(np.full((1, 2, 4, 4), 0.25), patches=4)
    with pytest.raises(ValueError, match="mean-pool"):
        attention_flow(random_attention(np.random.default_rng(0), 2, 4), patches=4)


# ---------- rollout ----------

def test_rollout_hand_example():
    blocks = (M1_HEADS, np.array([M2, M2]))
    np.testing.assert_allclose(rollout(blocks), ROLLOUT, atol=1e-12)
    batched = tuple(np.stack([b, b]) for b in blocks)
    np.testing.assert_allclose(rollout(batched), np.stack([ROLLOUT, ROLLOUT]), atol=1e-12)
    # Without the residual term: M2 @ M1.
    np.testing.assert_allclose(rollout(blocks, residual=False), M2 @ M1_HEADS.mean(0), atol=1e-12)


def test_rollout_identity():
    eye = np.broadcast_to(np.eye(5), (2, 3, 5, 5))
    np.testing.assert_allclose(rollout([eye, eye, eye]), np.broadcast_to(np.eye(5), (2, 5, 5)))
    with pytest.raises(ValueError, match="one shape"):
        rollout([eye, eye[:, :, :4, :4]])


# ---------- attention flow ----------

def test_attention_flow_two_blocks_hand_example():
    # Sink (2, 0) has in-edges from (1, k) of capacity A2[0, k] = (0.5, 0, 0.5); source (0, j)
    # has edges to (1, k) of capacity A1[k, j]; the paths are disjoint, so the flow is
    # sum_k min(A1[k, j], A2[0, k]): j=0: 0.5; j=1: 0.25 + 0.25; j=2: 0.5.
    flows = attention_flow((M1_HEADS, np.array([M2, M2])))
    np.testing.assert_allclose(flows, [0.5, 0.5, 0.5], atol=1e-12)


def test_attention_flow_three_blocks_hand_example():
    # Row-stochastic A'_l given directly (residual=False), 2 tokens, output token 0.
    a0 = [[0.9, 0.1], [0.2, 0.8]]
    a1 = [[0.9, 0.1], [0.6, 0.4]]
    a2 = [[0.6, 0.4], [0.5, 0.5]]
    # From (0, 0): the sink's in-capacity 0.6 + 0.4 = 1 is reachable
    # ((1,0)->(2,0) 0.6, (1,0)->(2,1) 0.3, (1,1)->(2,1) 0.1), so 1.0.
    # From (0, 1): min cut {(0,1)->(1,0): 0.1, (1,1)->(2,0): 0.1, (1,1)->(2,1): 0.4} = 0.6.
    flows = attention_flow([np.array([a]) for a in (a0, a1, a2)], residual=False)
    np.testing.assert_allclose(flows, [1.0, 0.6], atol=1e-12)


def brute_force_min_cut(mats, j, out):
    """Min over all subsets S of the hidden nodes (layers 1..L-1) of the cut capacity of
    {source} + S, with edges (l, k) -> (l+1, i) of capacity mats[l][i, k]."""
    layers, tokens = len(mats), mats[0].shape[0]
    hidden = [(l, t) for l in range(1, layers) for t in range(tokens)]
    best = math.inf
    for picks in itertools.product([False, True], repeat=len(hidden)):
        side = {(0, j)} | {node for node, p in zip(hidden, picks) if p}
        cut = sum(mats[l][i, k] for (l, k) in side for i in range(tokens)
                  if (l + 1, i) not in side and (l + 1 < layers or i == out))
        best = min(best, cut)
    return best


def test_attention_flow_matches_brute_force_min_cut():
    rng = np.random.default_rng(1)
    attn = random_attention(rng, 3, 3)
    mats = [0.5 * a.mean(0) + 0.5 * np.eye(3) for a in attn]
    for out in (0, 2):
        want = [brute_force_min_cut(mats, j, out) for j in range(3)]
        np.testing.assert_allclose(attention_flow(attn, output_token=out), want, atol=1e-12)


def test_attention_flow_bounded_batched_and_limit():
    rng = np.random.default_rng(2)
    flows = attention_flow(random_attention(rng, 2, 9, batch=2))
    assert flows.shape == (2, 9)
    assert np.all(flows >= 0) and np.all(flows <= 1 + 1e-12)
    with pytest.raises(ValueError, match="max_tokens"):
        attention_flow(random_attention(rng, 2, 9), max_tokens=8)


# ---------- figures ----------

def scene(rng, grid=(3, 4)):
    return {"image": rng.integers(0, 256, (12, 16, 3), dtype=np.uint8),
            "goal": np.array([0.5, -0.25]), "values": rng.random(grid[0] * grid[1]),
            "grid": grid, "query_patch": 5, "title": "scene"}


def test_patch_map_row_major():
    np.testing.assert_array_equal(patch_map(np.arange(6), (2, 3)), [[0, 1, 2], [3, 4, 5]])
    with pytest.raises(ValueError, match="2x3"):
        patch_map(np.arange(5), (2, 3))


def test_attention_figure_and_grid_write_png(tmp_path):
    rng = np.random.default_rng(3)
    s = scene(rng)
    fig = attention_figure(s["image"], s["goal"], s["values"], s["grid"], query_patch=5,
                           title="t", interpolation="bilinear")
    single = tmp_path / "single.png"
    fig.savefig(single, format="png")
    path = save_attention_grid([s, scene(rng) | {"query_patch": None}], tmp_path / "grid.png")
    for png in (single, path):
        assert png.read_bytes()[:8] == PNG_SIGNATURE
        with Image.open(png) as im:
            im.verify()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.png", "single.png"]   # no temp left
    assert path.stat().st_mode & 0o777 == 0o644


# ---------- perturbation ----------

WEIGHTS = np.array([[0.996, 0.002, 0.001, 0.001],
                    [0.25, 0.25, 0.25, 0.25],
                    [0.001, 0.998, 0.0005, 0.0005]], np.float32)
ABOVE = WEIGHTS > 0.995


def expected_perturbed(mode):
    out = WEIGHTS.copy()
    if mode == "scale":
        out[0, 0], out[2, 1] = 0.0996, 0.0998
    elif mode == "average":
        out[0, 0] = out[2, 1] = 0.3
    else:                          # topk, k=1: each row's largest (the first on ties) scaled
        out[0, 0], out[1, 0], out[2, 1] = 0.0996, 0.025, 0.0998
    return out


@pytest.mark.parametrize("mode", ["scale", "average", "topk"])
def test_perturb_attention_numpy(mode):
    out = perturb_attention(WEIGHTS, mode=mode, average=np.full((1, 4), 0.3, np.float32))
    np.testing.assert_allclose(out, expected_perturbed(mode), rtol=1e-6)
    changed = out != WEIGHTS
    if mode == "topk":
        assert changed.sum(-1).tolist() == [1, 1, 1]
    else:
        np.testing.assert_array_equal(changed, ABOVE)
        low = WEIGHTS.clip(max=0.9)
        np.testing.assert_array_equal(perturb_attention(low, mode=mode, average=0.3), low)


def test_perturb_attention_jax_jit():
    import jax
    import jax.numpy as jnp

    for mode in ("scale", "average", "topk"):
        fn = jax.jit(lambda w, avg, mode=mode: perturb_attention(w, mode=mode, average=avg, xp=jnp))
        out = fn(jnp.asarray(WEIGHTS), jnp.full((1, 4), 0.3, jnp.float32))
        assert out.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(out), expected_perturbed(mode), rtol=1e-6)


def test_perturb_attention_topk_and_errors():
    out = perturb_attention(WEIGHTS[2], mode="topk", k=2)
    np.testing.assert_allclose(out, [0.0001, 0.0998, 0.0005, 0.0005], rtol=1e-6)
    with pytest.raises(ValueError, match="k must"):
        perturb_attention(WEIGHTS, mode="topk", k=5)
    with pytest.raises(ValueError, match="mode"):
        perturb_attention(WEIGHTS, mode="zero")


def test_perturb_attention_is_the_model_packages():
    # One definition: eval.attention re-exports the rule the encoders apply. Without an
    # explicit `average`, the stateless rule (tests/test_perturbation.py checks its values).
    from gtrl_jax import attention_perturbation

    assert perturb_attention is attention_perturbation.perturb_attention
    out = perturb_attention(WEIGHTS, mode="average")
    np.testing.assert_array_equal(out != WEIGHTS, ABOVE)
