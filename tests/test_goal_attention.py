"""Goal-guided attention and the perturbation's firing counts on hand-built attention patterns
with known answers: concentration per head / map (eval.attention.concentration), the TV
distance, the goal edits, episode metrics (eval/goal_attention.py), the rows that reach the
latent and how often each rule fires there (eval/perturbation.py)."""
import math
import types

import jax.numpy as jnp
import numpy as np
import pytest

from eval import goal_attention as ga
from eval.attention import concentration, tv_distance
from eval.perturbation import attention_stats, firing_stats, latent_rows, perturbation_for

N = 16


def test_tv_distance_known_answers():
    u = np.full(N, 1 / N)
    assert tv_distance(u, u) == pytest.approx(0.0)
    assert tv_distance(np.eye(N)[0], np.eye(N)[1]) == pytest.approx(1.0)      # disjoint
    assert tv_distance([0.5, 0.5, 0, 0], [0, 0.5, 0.5, 0]) == pytest.approx(0.5)
    assert tv_distance([2.0, 2.0], [1.0, 3.0]) == pytest.approx(0.25)           # normalised first
    batched = tv_distance(np.stack([u, np.eye(N)[0]]), np.stack([u, np.eye(N)[3]]))
    np.testing.assert_allclose(batched, [0.0, 1.0])
    with pytest.raises(ValueError):
        tv_distance(u, u[:4])


def test_concentration_per_head_map_and_head_mean():
    one_hot = np.stack([np.eye(N)[2], np.eye(N)[9]])          # two heads, one-hot on two patches
    c = concentration(one_hot)
    np.testing.assert_allclose(c["gini"]["per_head"], [(N - 1) / N] * 2)
    np.testing.assert_allclose(c["shannon"]["per_head"], [0.0, 0.0], atol=1e-12)
    assert c["gini"]["head_mean"] == pytest.approx((N - 1) / N)
    # the head-averaged map is 0.5 on two patches: Gini (N - 2) / N, Shannon ln 2
    assert c["gini"]["map"] == pytest.approx((N - 2) / N)
    assert c["shannon"]["map"] == pytest.approx(math.log(2))
    u = concentration(np.full((3, N), 1 / N))
    assert u["gini"]["map"] == pytest.approx(0.0, abs=1e-12)
    assert u["shannon"]["map"] == pytest.approx(math.log(N))
    np.testing.assert_allclose(u["shannon"]["per_head"], [math.log(N)] * 3)
    # frames x heads x P: vectorised over the frames
    assert concentration(np.stack([one_hot, one_hot]))["gini"]["per_head"].shape == (2, 2)


def test_goal_edits():
    g = np.array([[0.2, 0.5], [0.4, -0.25], [0.6, 1.0]], np.float32)
    np.testing.assert_allclose(ga.mirrored_goal(g), [[0.2, -0.5], [0.4, 0.25], [0.6, -1.0]])
    np.testing.assert_allclose(ga.swapped_goal(g), g[[2, 0, 1]])
    np.testing.assert_allclose(np.asarray(ga.mirrored_goal(jnp.asarray(g), jnp)), ga.mirrored_goal(g))


def hand_episode(frames=3, heads=2):
    """Readout attention whose mirrored goal leaves it unchanged and whose swapped goal moves
    head 0 to a disjoint patch and leaves head 1: known TVs."""
    own = np.zeros((frames, heads, N))
    own[:, 0, 0] = 1.0
    own[:, 1] = 1 / N
    swapped = own.copy()
    swapped[:, 0] = np.eye(N)[5]
    return {"readout": own, "readout_mirrored": own.copy(), "readout_swapped": swapped,
            "readout_blocks": own[:, None], "frames": np.zeros((frames, 8, 8, 3), np.uint8),
            "goal": np.tile([0.3, 0.5], (frames, 1)), "goal_swapped": np.tile([0.6, -0.5], (frames, 1))}


def test_episode_metrics_known_answers():
    m = ga.episode_metrics(hand_episode())
    assert m["tv_mirrored"] == pytest.approx(0.0)
    assert m["tv_mirrored_per_head"] == pytest.approx([0.0, 0.0])
    assert m["tv_swapped_per_head"] == pytest.approx([1.0, 0.0])
    # head-averaged maps: own = 0.5 one-hot(0) + 0.5 uniform, swapped = the same at patch 5:
    # they differ by 0.5 at patches 0 and 5 -> TV 0.5
    assert m["tv_swapped"] == pytest.approx(0.5)
    assert m["gini_per_head"] == pytest.approx([(N - 1) / N, 0.0], abs=1e-12)
    assert m["gini_head_mean"] == pytest.approx((N - 1) / (2 * N))
    assert m["shannon_per_head"] == pytest.approx([0.0, math.log(N)])
    a = ga.agent_metrics([hand_episode(), hand_episode(frames=5)])
    assert a["episodes"] == 2 and a["tv_swapped"] == pytest.approx(0.5)
    assert len(a["gini_per_episode"]) == 2


def test_goal_figure_writes_a_png(tmp_path):
    path = ga.goal_figure(hand_episode(), (4, 4), tmp_path / "goal.png", title="hand")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_goal_conditional_vit_ignores_the_goal_and_the_got_does_not():
    """The measure's two ends on real encoders: the ViT's goal joins after the encoder, so its
    readout cannot move (TV exactly 0); a GoT's goal token is the query, so it moves."""
    import jax

    from gtrl_jax.networks import make_networks
    from model_spec import spec

    tiny = dict(image_height=12, image_width=16, grid=(3, 4), channels=3, frames=1, dim=8,
                blocks=2, heads=2, head_dim=4, mlp_dim=16, goal_embed_dim=4,
                conv_channels=(4, 8), conv_kernel=3, actor_hidden=(16,), critic_hidden=(16, 8))
    rng = np.random.default_rng(0)
    for kind, moves in (("vit", False), ("got", True)):
        s = spec(**tiny, encoder=kind)
        nets = make_networks(s.model, s.image_shape)
        params = nets.init(jax.random.PRNGKey(0))
        obs = {"image": jnp.asarray(rng.integers(0, 256, (3, *s.image_shape), dtype=np.uint8)),
               "goal": jnp.asarray([[0.3, 0.6], [0.5, -0.4], [0.2, 0.9]], jnp.float32)}
        read = lambda o: np.asarray(nets.encode(params, o, return_attention=True)[1][-1][:, :, 0, 1:])
        own = read(obs)
        other = read({**obs, "goal": ga.mirrored_goal(obs["goal"], jnp)})
        tv = tv_distance(own.mean(1), other.mean(1))
        assert (tv.min() > 1e-4) if moves else np.all(tv == 0.0), (kind, tv)


# ---------- the perturbation's rows and firing counts ----------

def hand_attention():
    """Two blocks, 2 heads, T = 4 tokens, one frame. Uniform rows except: block 0 head 1 row 2
    (reaches the latent through block 1), block 1 head 0 row 0 (the readout: reaches it) and
    block 1 head 1 row 3 (never read) each 0.999 on one key."""
    t = 4
    peak = np.array([0.999, 0.0005, 0.0003, 0.0002])
    b0 = np.full((1, 2, t, t), 1 / t)
    b1 = np.full((1, 2, t, t), 1 / t)
    b0[0, 1, 2] = np.roll(peak, 1)
    b1[0, 0, 0] = np.roll(peak, 2)
    b1[0, 1, 3] = peak
    return [b0, b1]


def test_latent_rows_andattention_stats_by_hand():
    attn = hand_attention()
    rows = latent_rows(attn)
    assert [r.shape for r in rows] == [(1, 2, 4, 4), (1, 2, 1, 4)]
    s = {k: np.asarray(v) for k, v in attention_stats([jnp.asarray(a) for a in attn], 0.995).items()}
    assert s["rows_above"].tolist() == [3] and s["latent_rows_above"].tolist() == [2]
    assert s["max_weight"][0] == pytest.approx(0.999)
    # the readout row's largest weight per block and head: 0.25, 0.25 (block 0), 0.999, 0.25
    assert s["readout_top1"][0] == pytest.approx((0.25 * 3 + 0.999) / 4)
    none = {k: np.asarray(v) for k, v in attention_stats([jnp.asarray(a) for a in attn], 0.9999).items()}
    assert none["rows_above"].tolist() == [0] and none["latent_rows_above"].tolist() == [0]


def test_firing_stats_over_agents_and_acting_frames():
    cfg = types.SimpleNamespace(blocks=2, heads=2, encoder="got", tokens=lambda kind: 4)
    # per frame: 2 blocks x 2 heads x 4 rows = 16 rows; reaching the latent 1 x 2 x 4 + 2 = 10
    active = np.array([[True, True], [True, False]])            # (T steps, N episodes)
    out = lambda above, latent: {"active": active, "rows_above": np.full((2, 2), above),
                                 "latent_rows_above": np.full((2, 2), latent),
                                 "max_weight": np.array([[0.5, 0.7], [0.6, 0.99]]),
                                 "readout_top1": np.array([[0.2, 0.4], [0.6, 0.9]])}
    f = firing_stats([out(3, 2), out(0, 0)], cfg)
    assert f["frames"] == 6 and f["rows"] == 96 and f["latent_rows"] == 60
    assert f["rows_above"] == 9 and f["latent_rows_above"] == 6
    assert f["latent_fraction_above"] == pytest.approx(0.1)
    assert f["max_weight"] == pytest.approx(0.7)                 # 0.99 is an inactive frame
    assert f["readout_top1_mean"] == pytest.approx((0.2 + 0.4 + 0.6) / 3)


def test_the_relative_rule_cuts_the_readout_rows_top_weight_only():
    rule = perturbation_for("readout_top1_scale")
    assert rule.query == "readout" and rule.mode == "topk" and rule.k == 1 and rule.blocks is None
    attn = hand_attention()[1]                                   # (1, 2, 4, 4)
    out = np.asarray(rule(jnp.asarray(attn, jnp.float32)))
    want = attn.copy()
    want[0, 0, 0, 2] *= 0.1                                      # head 0: the 0.999 weight
    want[0, 1, 0, 0] *= 0.1                                      # head 1 (uniform): the first key
    np.testing.assert_allclose(out, want, rtol=1e-6)
    # the absolute rule cuts every row's weight above 0.995, read by the latent or not
    cut = np.asarray(perturbation_for("scale")(jnp.asarray(attn, jnp.float32)))
    assert (cut != attn.astype(np.float32)).sum() == 2
