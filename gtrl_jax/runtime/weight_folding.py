"""Fold once: an exported actor's weights multiplied out, in float64, into the arrays that the
fast numpy runtime (gtrl_jax/runtime/inference.py) runs on. numpy + standard library only.

Every rewrite is exact algebra (the same function up to float rounding; the plain forward
pass in gtrl_jax/runtime/reference_forward.py is the function as written, and the tests hold the two
together):
- 1/255 is folded into the first layer's weights (patch embedding / first conv);
- every LayerNorm's scale and bias are folded into the layer after it (a trailing 1 column of
  its normalised input carries the bias);
- the residual stream is kept centred (each token's mean over D is 0: the weights writing into
  it have their mean over D removed), so a LayerNorm is x / sqrt(mean(x²) + eps);
- attention is multiplied out per head: logits n A_h nᵀ with A_h = Q_h K_hᵀ/√head_dim and output
  Σ_h softmax(·) n M_h with M_h = V_h O_h — (D+1)-wide products, no q/k/v and no output
  projection; the softmax may skip its max shift when a bound computed here shows every logit
  within ±60;
- GELU(h) = ½h + ½|h|·tanh(R(|h|)): the linear half of the MLP becomes one small product
  n (½ W_in W_out), the odd half's scale α (R monic) rides on W_in / W_out;
- ln_out's scale and bias go into the actor's first layer.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

# GELU(x) = ½(x + |x|·tanh(|x|·P(|x|))), tanh being odd. Exact (erf) GELU: P of degree 6, a
# weighted minimax fit of atanh(erf(x/√2))/x, evaluated in float32: |error| < 1e-6 against the
# float64 erf GELU (tests/test_export.py); atanh∘erf grows like x·|x|, so a polynomial in |x|
# (not x²) converges fast. tanh GELU (jax.nn.gelu(approximate=True)):
# P(u) = √(2/π)(1 + 0.044715 u²). Coefficients from the constant term up.
GELU_P = {
    True: (7.977850322e-01, 5.285837335e-04, 3.541264583e-02, 5.538990444e-04,
           7.663658122e-05, -2.585458901e-04, 3.380419703e-05),
    False: (math.sqrt(2.0 / math.pi), 0.0, 0.044715 * math.sqrt(2.0 / math.pi)),
}


def gelu_odd_part(exact: bool):
    """(α, r) with |x|·tanh(|x|·P(|x|)) = (1/α)·|y|·tanh(R(|y|)) for y = αx, where
    R(u) = u^(m+1) + r[0]·u^m + … + r[-1]·u is monic: α = c_m^(1/(m+1)) scales the input
    (folded into the layer before), so Horner's first step is an add, not a multiply."""
    c = GELU_P[exact]
    m = len(c) - 1
    alpha = c[m] ** (1.0 / (m + 1))
    r = tuple(np.float32(c[k] / alpha ** (k + 1)) for k in range(m - 1, -1, -1))
    return alpha, r


def fold_norm(scale, bias, kernel, kernel_bias=None):
    """Weights acting on normalize(x) with a trailing 1 column: LayerNorm(x) @ kernel + b
    = [normalize(x), 1] @ [[scale ⊙ kernel], [bias @ kernel + b]] (exact algebra)."""
    scale, bias, kernel = (np.asarray(a, np.float64) for a in (scale, bias, kernel))
    b = bias @ kernel + (0.0 if kernel_bias is None else np.asarray(kernel_bias, np.float64))
    return np.concatenate([scale[:, None] * kernel, b[None]])  # float64: callers fold on


def centre(w, axis=-1):
    """w minus its mean over `axis` (the D outputs of a layer writing into the residual
    stream), computed in float64, stored float32."""
    w = np.asarray(w, np.float64)
    return np.ascontiguousarray(w - w.mean(axis=axis, keepdims=True), np.float32)


def sincos_posemb(rows: int, cols: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """SimpleViT's fixed 2-D position embedding (rows*cols, dim) — the Flax ViT's too."""
    y, x = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    quarter = dim // 4
    omega = 1.0 / temperature ** (np.arange(quarter) / (quarter - 1))
    y = y.reshape(-1)[:, None] * omega[None, :]
    x = x.reshape(-1)[:, None] * omega[None, :]
    return np.concatenate([np.sin(x), np.cos(x), np.sin(y), np.cos(y)], axis=1).astype(np.float32)


@dataclasses.dataclass
class Folded:
    """What the fast runtime runs on (float32 arrays; transformer or convnet fields filled)."""
    kind: str                     # got | vit | convnet
    pool: str                     # goal | cls | mean (transformers), "" (convnet)
    eps: float
    height: int
    width: int
    in_channels: int
    rows: int
    cols: int
    actor_hidden: list            # [(kernel, bias)], ln_out folded into the first
    mean_w: np.ndarray
    mean_b: np.ndarray
    gelu_r: tuple = ()
    heads: int = 0
    prefix: int = 0               # 1 with a goal/class token at index 0
    patch_w: np.ndarray | None = None
    goal_w: np.ndarray | None = None
    goal_b: np.ndarray | None = None
    token_add: np.ndarray | None = None
    blocks: list = dataclasses.field(default_factory=list)
    convs: list = dataclasses.field(default_factory=list)   # [(kernel (k·k·in, out), bias, k)]
    conv_stride: int = 0


def fold(meta: dict, arrays: dict) -> Folded:
    """The folded arrays of a policy file's (validated) metadata and weights."""
    p = lambda name: np.asarray(arrays[name], np.float32)  # noqa: E731
    model = meta["model"]
    kind = model["encoder"]
    rows, cols = model["grid"]
    hidden = [(p(f"actor/hidden_{i}/kernel"), p(f"actor/hidden_{i}/bias"))
              for i in range(len(model["actor_hidden"]))]
    folded = Folded(kind=kind, pool="", eps=float(model["ln_eps"]),
                    height=int(meta["image_height"]), width=int(meta["image_width"]),
                    in_channels=int(meta["channels"]) * int(meta["frames"]), rows=rows, cols=cols,
                    actor_hidden=hidden, mean_w=p("actor/mean/kernel"), mean_b=p("actor/mean/bias"))
    if kind == "convnet":
        _fold_convnet(folded, p, model)
    else:
        _fold_transformer(folded, p, model)
    return folded


def _fold_transformer(f: Folded, p, model) -> None:
    alpha, f.gelu_r = gelu_odd_part(bool(model["gelu_exact"]))
    f.heads = model["heads"]
    f.pool = "goal" if f.kind == "got" else model["vit_pool"]
    # The residual stream is kept centred (every token's mean over D is 0): LayerNorm ignores
    # a token's mean, so every weight that writes into the stream has its mean over the D
    # outputs removed (centre) and the LayerNorms skip their centring.
    f.patch_w = centre(p("encoder/patch_embed/kernel") / 255.0)
    dim = f.patch_w.shape[1]
    # Every additive term of the input tokens in one array (`add`): row 0 the goal token's
    # bias (GoT) or the class token (ViT), the patch rows the embedding bias (+ sin-cos), then
    # the learned position embedding over all rows.
    add = np.tile(p("encoder/patch_embed/bias"), (f.rows * f.cols, 1))
    if f.kind == "got":
        f.goal_w = centre(p("encoder/goal_token/kernel"))
        first, pos = p("encoder/goal_token/bias"), p("encoder/pos_embed")
    else:  # the ViT's goal embedding joins the latent, not the token stream
        f.goal_w, f.goal_b = p("encoder/goal_embed/kernel"), p("encoder/goal_embed/bias")
        first = p("encoder/cls_token") if f.pool == "cls" else None
        pos = p("encoder/pos_embed") if model["vit_posemb"] == "learned" else None
        if model["vit_posemb"] == "sincos":
            add += sincos_posemb(f.rows, f.cols, dim)
    f.prefix = int(first is not None)
    if first is not None:
        add = np.concatenate([first[None], add])
    if pos is not None:
        add += pos
    f.token_add = centre(add)
    f.blocks = [_fold_block(p, f"encoder/block_{i}/", dim, f.heads, model["head_dim"], alpha)
                for i in range(model["blocks"])]
    # ln_out's scale/bias into the actor's first layer (its first `dim` input rows).
    scale, bias = p("encoder/ln_out/scale"), p("encoder/ln_out/bias")
    w, b = f.actor_hidden[0]
    w_img = w[:dim]
    f.actor_hidden[0] = (np.concatenate([scale[:, None] * w_img, w[dim:]]).astype(np.float32),
                         (b + bias @ w_img).astype(np.float32))


def _fold_block(p, b: str, dim: int, heads: int, hd: int, alpha: float) -> dict:
    """One block's weights, multiplied out in float64 (exact algebra, float32 storage).

    Attention: with n = [normalize(x), 1] and per head h the folded query/key/value weights
    Q_h, K_h, V_h ((D+1) × head_dim) and output rows O_h (head_dim × D), the logits are
    n A_h nᵀ with A_h = Q_h K_hᵀ / √head_dim and the output is Σ_h softmax(…) n M_h with
    M_h = V_h O_h: (D+1)-wide products in place of head_dim-wide ones (D + 1 < head_dim in the
    default model) and no output projection.
    MLP: GELU(h) = ½(h + |h|·tanh(…)), so GELU(h) O + b = n (½ W O) + odd(αh) O/(2α) + b: the
    linear half is one small product, the scale α of gelu_odd_part rides on W."""
    inner = heads * hd
    f64 = lambda name: p(name).astype(np.float64)  # noqa: E731
    qkv = fold_norm(p(b + "ln1/scale"), p(b + "ln1/bias"), p(b + "qkv/kernel"))
    q, k, v = (qkv[:, j * inner:(j + 1) * inner].reshape(dim + 1, heads, hd) for j in range(3))
    out_w = f64(b + "out/kernel").reshape(heads, hd, dim)
    logits = np.einsum("ihc,jhc->hij", q, k) / math.sqrt(hd)   # A_h[i, j] at [h, i, j]
    values = np.einsum("ihc,hcd->ihd", v, out_w)                # M_h[i, d] at [i, h, d]
    w_in = fold_norm(p(b + "ln2/scale"), p(b + "ln2/bias"), p(b + "mlp_in/kernel"),
                     p(b + "mlp_in/bias"))
    w_out = f64(b + "mlp_out/kernel")
    # Biases ride on n's ones column: the output bias split over the heads (each head's
    # attention weights sum to 1), the MLP's output bias on its linear half.
    values[dim] += f64(b + "out/bias") / heads
    linear = 0.5 * w_in @ w_out
    linear[dim] += f64(b + "mlp_out/bias")
    # |logit| = |n A_h nᵀ| ≤ ‖n‖² ‖A_h‖₂ ≤ (D + 1) ‖A_h‖₂: the softmax may skip its max shift
    # when that bound is safe for exp in float32 (decided once per model).
    bound = (dim + 1) * max(np.linalg.norm(a, 2) for a in logits)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return dict(
        # n @ keys = [n A_hᵀ] at (token, head, ·); query_row: n_0 @ query_row = [n_0 A_h]
        keys=f32(logits.transpose(2, 0, 1).reshape(dim + 1, heads * (dim + 1))),
        query_row=f32(logits.transpose(1, 0, 2).reshape(dim + 1, heads * (dim + 1))),
        values=centre(values).reshape(dim + 1, heads * dim),   # n @ values = [n M_h]
        softmax_shift=bool(bound > 60.0),
        mlp_in=f32(w_in * alpha),
        mlp_linear=centre(linear),
        mlp_out=centre(w_out / (2.0 * alpha)))


def _fold_convnet(f: Folded, p, model) -> None:
    f.conv_stride, k = model["conv_stride"], model["conv_kernel"]
    for i in range(len(model["conv_channels"])):
        w = p(f"encoder/conv_{i}/kernel")  # (k, k, in, out)
        if i == 0:
            w = w / np.float32(255.0)
        f.convs.append((w.reshape(k * k * w.shape[2], w.shape[3]), p(f"encoder/conv_{i}/bias"), k))
    f.goal_w, f.goal_b = p("encoder/goal_embed/kernel"), p("encoder/goal_embed/bias")


__all__ = ["GELU_P", "gelu_odd_part", "fold_norm", "centre", "sincos_posemb", "Folded", "fold"]
