"""Attention analysis of the GoT / ViT encoders: readout attention, Gini and Shannon indices,
attention rollout and flow (Abnar & Zuidema 2020), the paper's figures and its perturbation rule.

Input: `nets.encode(params, obs, return_attention=True)[1]`, a tuple with one array per
transformer block of shape (B, heads, T, T): softmax over the last (key) axis, query on axis 2.
Token 0 is the readout (GoT's goal token, the class-token ViT's class token), tokens 1..P the
image patches, P = rows*cols numbered row-major (patch r*cols + c). The mean-pool ViT has no
token 0 (T = P), so functions that need a readout refuse it when told `patches=P`.

numpy and matplotlib only (networkx inside `attention_flow`). `perturb_attention` is
re-exported from gtrl_jax.attention_perturbation (its one definition, which the encoders apply
in their forward pass); it runs on numpy or, with `xp=jax.numpy`, inside a jitted function.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import networkx as nx
from networkx.algorithms.flow import build_residual_network, preflow_push
import numpy as np

from eval.figures import save_figure
from gtrl_jax.attention_perturbation import perturb_attention

__all__ = ["readout_attention", "gini", "shannon", "tv_distance", "concentration", "rollout",
           "attention_flow", "patch_map", "attention_figure", "save_attention_grid",
           "perturb_attention"]

GOAL_DISTANCE_SCALE = 15.0   # metres per unit of d_hat (the env's lambda_goal)


def _check_readout(tokens: int, patches: int | None) -> None:
    """Raise unless token 0 is a readout token: T must be patches + 1 when `patches` is given."""
    if patches is None:
        return
    if tokens == patches:
        raise ValueError(f"T = {tokens} tokens = {patches} patches: this is a mean-pool ViT, which "
                         "has no readout token at index 0 (use encoder 'got' or vit_pool='cls')")
    if tokens != patches + 1:
        raise ValueError(f"expected T = patches + 1 = {patches + 1} tokens (readout + patches), "
                         f"got T = {tokens}")


def readout_attention(attn_block, renormalise: bool = True, *,
                      patches: int | None = None) -> np.ndarray:
    """The readout token's attention over the image patches: (..., heads, T, T) -> (..., heads, P).

    Row 0 of each head's attention matrix (the readout token as query, softmax over all T keys)
    with key 0 (the readout's attention to itself) dropped, so P = T - 1. With `renormalise`
    each row is divided by its sum, giving a distribution over the P patches; without it the
    rows sum to 1 - A[0, 0]. `patches` (cfg.num_patches), when given, checks that T = P + 1 and
    raises ValueError for a mean-pool ViT (T = P), whose token 0 is a patch, not a readout.
    """
    attn = np.asarray(attn_block, dtype=np.float64)
    if attn.ndim < 2 or attn.shape[-1] != attn.shape[-2] or attn.shape[-1] < 2:
        raise ValueError(f"attention must be (..., T, T) with T >= 2, got shape {attn.shape}")
    _check_readout(attn.shape[-1], patches)
    row = attn[..., 0, 1:]
    return row / row.sum(axis=-1, keepdims=True) if renormalise else row


def _distribution_last(p, axis: int) -> np.ndarray:
    """float64 copy of `p` with `axis` moved last; ValueError on negative or non-finite entries."""
    p = np.moveaxis(np.asarray(p, dtype=np.float64), axis, -1)
    if p.shape[-1] == 0 or not np.all(np.isfinite(p)) or np.any(p < 0):
        raise ValueError("need a non-empty, finite, non-negative distribution along the axis")
    return p


def gini(p, axis: int = -1) -> np.ndarray:
    """Gini coefficient of non-negative weights along `axis` (vectorised over the other axes).

    G = sum_i sum_j |p_i - p_j| / (2 n sum_i p_i), the mean-absolute-difference form, computed
    in O(n log n) from the ascending sorted values p_(1) <= ... <= p_(n) with 1-based ranks:
    G = 2 sum_i i p_(i) / (n sum p) - (n + 1) / n. Scale-free (p need not sum to 1); uniform
    -> 0, one-hot -> (n - 1) / n; NaN for an all-zero row. High G = attention concentrated
    on few patches.
    """
    s = np.sort(_distribution_last(p, axis), axis=-1)
    n = s.shape[-1]
    ranks = np.arange(1, n + 1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 2.0 * (s * ranks).sum(axis=-1) / (n * s.sum(axis=-1)) - (n + 1) / n


def shannon(p, axis: int = -1) -> np.ndarray:
    """Shannon–Wiener index H = -sum_i p_i ln p_i (natural log, 0 ln 0 = 0) along `axis`.

    p is first normalised to sum 1 along the axis. Uniform over n -> ln n, one-hot -> 0;
    NaN for an all-zero row. Low H = attention concentrated on few patches.
    """
    p = _distribution_last(p, axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = p / p.sum(axis=-1, keepdims=True)
        return -np.where(q > 0, q * np.log(np.where(q > 0, q, 1.0)), 0.0).sum(axis=-1)


def tv_distance(p, q, axis: int = -1) -> np.ndarray:
    """Total-variation distance 0.5 * sum_i |p_i - q_i| of two distributions along `axis`
    (each normalised to sum 1 first; vectorised over the other axes): 0 for identical maps,
    1 for maps with disjoint supports. How far the readout attention moves when the goal
    changes and the image does not (eval/goal_attention.py)."""
    p, q = _distribution_last(p, axis), _distribution_last(q, axis)
    if p.shape != q.shape:
        raise ValueError(f"tv_distance needs two arrays of one shape, got {p.shape} and {q.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        return 0.5 * np.abs(p / p.sum(-1, keepdims=True) - q / q.sum(-1, keepdims=True)).sum(-1)


def concentration(readout) -> dict:
    """Gini and Shannon-Wiener indices of readout attention (..., heads, P) (key 0 already
    dropped, e.g. `readout_attention(..., renormalise=False)`), three ways:
    "map": of the head-averaged map (one map per frame, as the paper's figures show it);
    "per_head": of each head's own map, (..., heads);
    "head_mean": the mean over heads of the per-head values (not the same as "map": averaging
    maps that peak on different patches spreads the mass, which lowers the map's Gini).
    Returns {"gini": {map, per_head, head_mean}, "shannon": {...}} of float64 arrays."""
    r = np.asarray(readout, np.float64)
    if r.ndim < 2:
        raise ValueError(f"readout attention must be (..., heads, P), got shape {r.shape}")
    out = {}
    for name, index in (("gini", gini), ("shannon", shannon)):
        heads = index(r)
        out[name] = {"map": index(r.mean(axis=-2)), "per_head": heads,
                     "head_mean": heads.mean(axis=-1)}
    return out


def _block_matrices(attentions, residual: bool) -> tuple[np.ndarray, bool]:
    """Per block A' = rownorm(0.5 A_mean + 0.5 I) (or rownorm(A_mean)), A_mean the head mean.

    Returns (L, B, T, T) float64 and whether the input had a batch axis."""
    if isinstance(attentions, np.ndarray) or not isinstance(attentions, Sequence) or not attentions:
        raise ValueError("attentions must be a non-empty tuple/list with one (B, heads, T, T) "
                         "or (heads, T, T) array per block")
    blocks = [np.asarray(a, dtype=np.float64) for a in attentions]
    shape = blocks[0].shape
    if (any(b.shape != shape for b in blocks) or len(shape) not in (3, 4)
            or shape[-1] != shape[-2]):
        raise ValueError(f"every block must be (B, heads, T, T) or (heads, T, T) of one shape, got "
                         f"{[b.shape for b in blocks]}")
    batched = len(shape) == 4
    a = np.stack([b if batched else b[None] for b in blocks]).mean(axis=2)   # (L, B, T, T)
    if residual:
        a = 0.5 * a + 0.5 * np.eye(shape[-1])
    return a / a.sum(axis=-1, keepdims=True), batched


def rollout(attentions, residual: bool = True) -> np.ndarray:
    """Attention rollout (Abnar & Zuidema 2020): R = A'_L ... A'_1, (B, T, T) or (T, T).

    A'_l is block l's attention averaged over heads, with the residual connection modelled as
    0.5 A + 0.5 I when `residual`, rows re-normalised to sum 1. R[i, j] is how much output token
    i (after the last block) draws from input token j (the embeddings before the first block);
    each row of R sums to 1. R[0, 1:] is the readout's rolled-out attention over the patches.
    """
    a, batched = _block_matrices(attentions, residual)
    r = a[0]
    for block in a[1:]:
        r = block @ r
    return r if batched else r[0]


def _flow_network(a: np.ndarray, output_token: int):
    """One frame's layer graph pruned to the output token, and its networkx residual network.

    Node (l, t) is token t after block l; the edge (l, j) -> (l+1, i) has capacity A'_l[i, j].
    Only nodes on some input -> (L, output_token) path are kept: layers 1..L-1 whole and, of
    layer L, the sink alone. Layer 0 is one source node 'in' whose edge capacities
    `_input_flow` sets to input token j's before each solve, so the residual network (the
    costly part of a networkx call) is built once per frame."""
    layers, tokens = a.shape[0], a.shape[-1]
    graph = nx.DiGraph()
    graph.add_node((layers, output_token))
    for l in range(layers):
        targets = [output_token] if l + 1 == layers else range(tokens)
        sources = ["in"] if l == 0 else [(l, j) for j in range(tokens)]
        # Source edges get a placeholder 1: the residual network drops zero capacities.
        graph.add_edges_from((u, (l + 1, i), {"capacity": 1.0 if l == 0 else a[l, i, j]})
                             for i in targets for j, u in enumerate(sources))
    return graph, build_residual_network(graph, "capacity")


def _input_flow(network, a: np.ndarray, j: int, output_token: int) -> float:
    """Max flow from input node (0, j) to (L, output_token) on `_flow_network`'s network."""
    graph, residual = network
    for target, edge in residual.succ["in"].items():
        edge["capacity"] = a[0, target[1], j]
    sink = (a.shape[0], output_token)
    return preflow_push(graph, "in", sink, residual=residual, value_only=True).graph["flow_value"]


def attention_flow(attentions, max_tokens: int = 200, output_token: int = 0,
                   residual: bool = True, *, patches: int | None = None) -> np.ndarray:
    """Attention flow (Abnar & Zuidema 2020) into one output token: (B, T) or (T,).

    Layer graph: node (l, t) is token t at layer l = 0..L (0: embeddings, l: after block l);
    an edge (l, j) -> (l+1, i) has capacity A'_l[i, j], the head-averaged, residual-augmented,
    row-normalised matrix of `rollout`. flows[b, j] is the exact maximum flow from input node
    (0, j) to output node (L, output_token) (networkx preflow-push on the graph pruned to
    nodes on input -> output paths, which leaves the value unchanged). Each flow is <= 1, the
    output's total in-capacity; flows over j do not sum to 1 (the reference code divides by
    their sum). `patches`, when given, raises ValueError for a mean-pool ViT if the
    output is the readout token 0.

    Cost: T max-flow problems per frame, each with ~T^2 (L-2) + 2T edges, sharing one residual
    network. Measured on a loaded 2-core CPU (networkx 3.6, preflow-push; shortest-augmenting-
    path is as fast, Edmonds-Karp 3x slower): T = 65 tokens x 2 blocks (8x8 grid) 0.05-0.11 s
    per frame (a freshly initialised GoT's attention: median 0.06 s); 65 x 3 blocks ~2 s;
    65 x 4 blocks ~4 s.
    Raises ValueError when T > max_tokens: grids with rows*cols + 1 <= max_tokens work (the
    default 200 allows up to 14x14 patches), for larger models use `rollout`.
    """
    a, batched = _block_matrices(attentions, residual)
    tokens = a.shape[-1]
    if tokens > max_tokens:
        raise ValueError(f"attention_flow: T = {tokens} tokens > max_tokens = {max_tokens}, too "
                         f"large for exact max flow; models with rows*cols + 1 <= {max_tokens} "
                         "tokens work (the default 8x8 grid has T = 65); use rollout() instead")
    if not 0 <= output_token < tokens:
        raise ValueError(f"output_token must be in 0..{tokens - 1}, got {output_token}")
    if output_token == 0:
        _check_readout(tokens, patches)
    flows = np.empty(a.shape[1:3])
    for b in range(a.shape[1]):
        frame = a[:, b]
        network = _flow_network(frame, output_token)
        flows[b] = [_input_flow(network, frame, j, output_token) for j in range(tokens)]
    return flows if batched else flows[0]


def patch_map(values, grid: tuple[int, int]) -> np.ndarray:
    """(P,) per-patch values -> (rows, cols) image, patch r*cols + c at [r, c] (row-major)."""
    rows, cols = grid
    values = np.asarray(values)
    if values.shape != (rows * cols,):
        raise ValueError(f"need {rows * cols} = {rows}x{cols} patch values, got shape "
                         f"{values.shape}")
    return values.reshape(rows, cols)


def _draw_goal(ax, goal) -> None:
    """Goal panel: robot heading up, an arrow towards dphi (counter-clockwise = left), d in m."""
    d_hat, dphi_hat = (float(g) for g in np.asarray(goal).reshape(-1)[:2])
    dphi = dphi_hat * math.pi
    ax.set_xlim(-1.3, 1.3)
    ax.set_ylim(-1.6, 1.3)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.plot([0, 0], [0, 1.0], ls=":", color="0.6", lw=1)
    ax.plot([0], [0], marker="^", color="k", ms=7)
    ax.annotate("", xy=(-math.sin(dphi), math.cos(dphi)), xytext=(0, 0),
                arrowprops={"arrowstyle": "-|>", "color": "red", "lw": 2})
    ax.text(0, -0.35, f"d = {d_hat * GOAL_DISTANCE_SCALE:.1f} m\n"
            f"Δφ = {math.degrees(dphi):+.0f}°", ha="center", va="top", fontsize=8)
    ax.set_title("goal", fontsize=9)


def _outline_patch(ax, query_patch: int, grid: tuple[int, int], shape: tuple[int, int]) -> None:
    """Red square around patch `query_patch` (row-major) on an image of (H, W) pixels."""
    from matplotlib.patches import Rectangle  # start-up: matplotlib only when plotting

    rows, cols = grid
    if not 0 <= query_patch < rows * cols:
        raise ValueError(f"query_patch must be in 0..{rows * cols - 1}, got {query_patch}")
    ph, pw = shape[0] / rows, shape[1] / cols
    r, c = divmod(query_patch, cols)
    ax.add_patch(Rectangle((c * pw - 0.5, r * ph - 0.5), pw, ph, fill=False, ec="red", lw=2))


def attention_figure(image_rgb, goal, patch_values, grid: tuple[int, int],
                     query_patch: int | None = None, title: str | None = None,
                     ax: Sequence[Any] | None = None, interpolation: str = "nearest"):
    """The paper's attention figure: camera image | goal panel | image masked by attention.

    image_rgb: (H, W, 3) uint8 or float in [0, 1] (the newest frame, obs["image"][b, ..., -3:]).
    goal: (d_hat, dphi_hat), drawn as an arrow at dphi = dphi_hat * pi (0 = straight ahead,
    positive = left) with d = d_hat * 15 m written. patch_values: (P,) per-patch weights,
    e.g. `readout_attention(...)[b].mean(0)`, upsampled to the image (`interpolation`:
    'nearest' or 'bilinear') and blended over it with the 'jet' colormap scaled from the map's
    minimum (blue) to its maximum (red). query_patch: outlined by a red square on both
    image panels. title: written to the left of the camera image. ax: three Axes
    to draw into (one row of `save_attention_grid`); None makes a new Figure (no pyplot).
    Returns the matplotlib Figure.
    """
    from matplotlib.figure import Figure  # start-up: matplotlib only when plotting

    image = np.asarray(image_rgb)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image_rgb must be (H, W, 3), got shape {image.shape}")
    values = patch_map(patch_values, grid).astype(np.float64)
    if ax is None:
        fig = Figure(figsize=(7.2, 2.6), layout="constrained")
        ax = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 0.5, 1]})
    ax_image, ax_goal, ax_attn = ax
    h, w = image.shape[:2]
    for axis, name in ((ax_image, "camera"), (ax_attn, "attention")):
        axis.imshow(image)
        axis.set_title(name, fontsize=9)
        axis.set_xticks([])
        axis.set_yticks([])
    ax_attn.imshow(values, cmap="jet", alpha=0.5, interpolation=interpolation,
                   extent=(-0.5, w - 0.5, h - 0.5, -0.5), vmin=values.min(), vmax=values.max())
    if query_patch is not None:
        for axis in (ax_image, ax_attn):
            _outline_patch(axis, query_patch, grid, (h, w))
    _draw_goal(ax_goal, goal)
    if title is not None:
        ax_image.set_ylabel(title, fontsize=9)
    return ax_image.figure


def save_attention_grid(rows: Sequence[dict], path) -> Path:
    """Write a PNG with one `attention_figure` row per scene; atomic (temp file + os.replace).

    rows: dicts with keys image, goal, values, grid and optional query_patch, title (the
    arguments of `attention_figure`). Returns the path written."""
    from matplotlib.figure import Figure  # start-up: matplotlib only when plotting

    if not rows:
        raise ValueError("save_attention_grid needs at least one row")
    path = Path(path)
    fig = Figure(figsize=(7.2, 2.6 * len(rows)), layout="constrained")
    axes = fig.subplots(len(rows), 3, squeeze=False, gridspec_kw={"width_ratios": [1, 0.5, 1]})
    for row, ax in zip(rows, axes):
        attention_figure(row["image"], row["goal"], row["values"], row["grid"],
                         query_patch=row.get("query_patch"), title=row.get("title"), ax=ax)
    save_figure(fig, path)
    return path
