"""Attention for the glue matchers: dense masked attention, DINOv2 top-k guidance with gathered
keys/values, and the message-passing blocks that OmniGlue and SuperGlue share
(:class:`AttentionalPropagation`, :class:`GNNBlock`).

Shapes: descriptors are B x N x C; heads split C as ``C = H * Dh`` (head-major). A *selection*
``(idx, valid)`` says which keys each query may see: ``idx`` B x N x k indices into the keys,
``valid`` B x N x k bool (False entries are ignored). Two equivalent ways to apply it:

* :func:`gathered_attention`: gathers the k selected keys/values per query (B x N x k x C) so the
  cost is O(N k C) instead of O(N M C), in query chunks under activation checkpointing so memory
  stays bounded in training too;
* :func:`selection_to_mask` + :func:`dense_attention`: the same result as a B x N x M mask on
  full attention; measured faster than gathering at every size tried on CPU (matrix products
  beat memory-bound gathers), hence the models' default.

Where a selection is accepted, its precomputed B x N x M mask may be passed instead (the models
build it once per forward for the dense path).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from adapt.models.base import MLP

Selection = tuple[Tensor, Tensor]

#: Elements of a gathered key (or value) block per query chunk: bounds the memory of the
#: gathered path (16M elements = 64 MiB in float32).
GATHER_CHUNK_ELEMENTS = 1 << 24


def topk_selection(guide_q: Tensor, guide_k: Tensor, mask_k: Tensor, ratio: float) -> Selection:
    """Per query, the ``ratio`` most similar real keys by cosine similarity of guidance features.

    ``k_b = clamp(round(ratio * M_b), 1, M_b)`` keys per query where ``M_b`` is the number of real
    keys of pair ``b``; padded keys are never selected. The tensors are sized for the largest
    ``k_b`` of the batch and the surplus of the other pairs is marked invalid, so a padded pair
    selects the same keys as on its own.

    Args:
        guide_q: B x N x C guidance (DINOv2) features of the queries.
        guide_k: B x M x C guidance features of the keys.
        mask_k: B x M bool, True for real keys.
        ratio: kept fraction of the keys, in (0, 1].

    Returns:
        ``idx`` B x N x k long (sorted by decreasing similarity) and ``valid`` B x N x k bool.
    """
    with torch.autocast(guide_q.device.type, enabled=False), torch.no_grad():
        gq = F.normalize(guide_q.float(), dim=-1)
        gk = F.normalize(guide_k.float(), dim=-1)
        sim = torch.einsum("bnc,bmc->bnm", gq, gk).masked_fill(~mask_k[:, None, :], -math.inf)
        m_real = mask_k.sum(-1)  # B
        k_b = torch.floor(ratio * m_real.double() + 0.5).long().clamp(min=1)
        k_b = torch.minimum(k_b, m_real.clamp(min=1))
        k = min(int(k_b.max()), guide_k.shape[1]) if guide_k.shape[1] else 0
        idx = sim.topk(k, dim=-1, sorted=True).indices
        valid = torch.arange(k, device=idx.device)[None, None, :] < k_b[:, None, None]
        valid = valid.expand(idx.shape).contiguous()
    return idx, valid


def selection_to_mask(sel: Selection, num_keys: int) -> Tensor:
    """B x N x M bool attention mask equivalent to a selection ``(idx, valid)``."""
    idx, valid = sel
    mask = torch.zeros(*idx.shape[:2], num_keys, dtype=torch.bool, device=idx.device)
    return mask.scatter_(2, idx, valid)


def key_mask(mask_k: Tensor) -> Tensor:
    """B x 1 x M attention mask from key validity; a pair without real keys sees all its keys.

    This keeps every row of the attention non-empty (no NaN, no NaN gradients); such a pair has
    nothing to match anyway.
    """
    return (mask_k | ~mask_k.any(-1, keepdim=True))[:, None, :]


def dense_attention(q: Tensor, k: Tensor, v: Tensor, heads: int, mask: Tensor | None) -> Tensor:
    """Multi-head scaled dot-product attention.

    Args:
        q: B x N x C queries, k: B x M x C keys, v: B x M x C values.
        heads: number of heads H (C = H * Dh).
        mask: None or a bool mask broadcastable to B x N x M (True = attend).

    Returns:
        B x N x C attention output (heads concatenated).
    """
    q, k, v = (t.unflatten(-1, (heads, -1)).transpose(1, 2) for t in (q, k, v))
    if mask is not None:
        mask = mask[:, None]  # B x 1 x N x M, broadcast over heads
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return out.transpose(1, 2).flatten(-2)


def _gathered_chunk(q: Tensor, kh: Tensor, vh: Tensor, idx: Tensor, valid: Tensor, m: int):
    """B x n queries over their own k gathered keys (see :func:`gathered_attention`).

    ``kh``/``vh`` are the keys/values as head-major rows (B*H*M x Dh), so one ``index_select``
    gathers B x H x n x k x Dh blocks whose last two dims feed a batched matmul without copies.
    """
    b, n, width = idx.shape
    heads = kh.shape[0] // (b * m)
    offset = (torch.arange(b * heads, device=idx.device) * m).view(b, heads, 1, 1)
    flat = (idx[:, None] + offset).reshape(-1)
    kg = kh.index_select(0, flat).view(b, heads, n, width, -1)
    vg = vh.index_select(0, flat).view(b, heads, n, width, -1)
    qh = q.unflatten(-1, (heads, -1)).transpose(1, 2)[..., None, :]  # B x H x n x 1 x Dh
    sim = (qh @ kg.transpose(-1, -2)) / math.sqrt(qh.shape[-1])  # B x H x n x 1 x k
    sim = sim.masked_fill(~valid[:, None, :, None, :], -math.inf)
    out = sim.softmax(-1).to(vg.dtype) @ vg  # B x H x n x 1 x Dh
    return out.squeeze(-2).transpose(1, 2).flatten(-2)


def gathered_attention(q: Tensor, k: Tensor, v: Tensor, heads: int, sel: Selection) -> Tensor:
    """Multi-head attention of each query over its own selected keys only.

    Gathers the B x N x k x C selected keys and values (k = selection width; stored head-major,
    B x H x N x k x Dh) per chunk of queries; with gradients on and several chunks, each chunk
    is checkpointed (recomputed in backward) so the gathered blocks are never all alive at once.
    Equals ``dense_attention(q, k, v, heads, selection_to_mask(sel, M))``.

    Cost: O(N k C) multiply-adds instead of O(N M C), but each gathered element is moved through
    memory while dense attention runs as matrix products; measured on CPU the dense-with-mask
    path is much faster at every size tried (see ``bench/matchers.py``).

    Args:
        q: B x N x C, k: B x M x C, v: B x M x C.
        heads: number of heads.
        sel: ``(idx, valid)``, B x N x k each (see :func:`topk_selection`); every query row must
            have at least one valid entry.

    Returns:
        B x N x C.
    """
    idx, valid = sel
    b, n, c = q.shape
    m = k.shape[1]
    kh, vh = (
        t.unflatten(-1, (heads, -1)).transpose(1, 2).reshape(b * heads * m, -1) for t in (k, v)
    )
    step = max(1, GATHER_CHUNK_ELEMENTS // (b * max(idx.shape[-1], 1) * c))
    train = torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v))
    outs = []
    for s in range(0, n, step):
        args = (q[:, s : s + step], kh, vh, idx[:, s : s + step], valid[:, s : s + step], m)
        if train and n > step:
            outs.append(checkpoint(_gathered_chunk, *args, use_reentrant=False))
        else:
            outs.append(_gathered_chunk(*args))
    return torch.cat(outs, 1) if len(outs) != 1 else outs[0]


def attend(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    heads: int,
    mask_k: Tensor,
    sel: Selection | Tensor | None,
    impl: str = "dense",
) -> Tensor:
    """Attention restricted by key validity and optionally by a guidance selection.

    Args:
        q: B x N x C, k/v: B x M x C, mask_k: B x M bool key validity.
        sel: None for full attention over the real keys, else a selection (which already
            excludes padded keys) or its B x N x M mask.
        impl: for a selection, ``"dense"`` (full attention with the equivalent mask) or
            ``"gather"`` (attention over the gathered selected keys only).
    """
    if sel is None:
        return dense_attention(q, k, v, heads, key_mask(mask_k))
    if isinstance(sel, Tensor):
        return dense_attention(q, k, v, heads, sel)
    if impl == "dense":
        return dense_attention(q, k, v, heads, selection_to_mask(sel, k.shape[1]))
    return gathered_attention(q, k, v, heads, sel)


def prepare_selection(sel: Selection | None, num_keys: int, impl: str) -> Selection | Tensor | None:
    """The form :func:`attend` uses: the selection for ``"gather"``, its mask for ``"dense"``."""
    if sel is None or impl == "gather":
        return sel
    return selection_to_mask(sel, num_keys)


class RotaryPositions(nn.Module):
    """LightGlue's learnable Fourier features of keypoint positions, applied as a rotary
    encoding (RoFormer, Su et al. 2021) to queries and keys: ``q . k`` then depends on the
    *relative* position of the two keypoints, and the values (the descriptors) never see it.

    Args:
        head_dim: width of one attention head (the encoding is the same in every head).
        gamma: the frequencies are drawn from N(0, gamma^-2) (LightGlue's initialisation).
    """

    def __init__(self, head_dim: int, gamma: float = 1.0) -> None:
        super().__init__()
        if head_dim % 2:
            raise ValueError(f"rotary positions need an even head width, got {head_dim}")
        self.Wr = nn.Linear(2, head_dim // 2, bias=False)
        nn.init.normal_(self.Wr.weight, mean=0.0, std=gamma**-2)

    def forward(self, kpts: Tensor) -> Tensor:
        """B x N x 2 normalised keypoints -> 2 x B x N x Dh: the cosines and sines."""
        angles = self.Wr(kpts)
        return torch.stack([angles.cos(), angles.sin()], 0).repeat_interleave(2, dim=-1)


def rotate_half(x: Tensor) -> Tensor:
    """``(x1, x2, x3, x4, ...) -> (-x2, x1, -x4, x3, ...)`` over the last dimension."""
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)
    return torch.stack((-x2, x1), -1).flatten(-2)


def apply_rotary(x: Tensor, rotary: Tensor, heads: int) -> Tensor:
    """Rotate each head of ``x`` (B x N x C, head-major) by ``rotary`` (2 x B x N x Dh)."""
    xh = x.unflatten(-1, (heads, -1))  # B x N x H x Dh
    cos, sin = rotary[0][:, :, None], rotary[1][:, :, None]
    return (xh * cos + rotate_half(xh) * sin).flatten(-2)


class AttentionalPropagation(nn.Module):
    """One message-passing step: multi-head attention then ``x <- x + MLP([x | message])``.

    With positions given (OmniGlue's position-guided attention) they shape the attention weights
    but never the values: ``q = Wq(x + p_x)``, ``k = Wk(s + p_s)``, ``v = Wv s``, or, as a
    rotary encoding (``rotary``, self-attention: ``x`` and ``s`` are one image),
    ``q = R(p_x) Wq x``, ``k = R(p_s) Wk s``. Without them it is SuperGlue's attention
    (``q = Wq x``, ``k = Wk s``, ``v = Wv s``).

    Args:
        dim: descriptor width C.
        heads: attention heads.
        activation: of the update MLP, ``"relu"`` (SuperGlue) or ``"gelu"`` (LightGlue).
    """

    def __init__(self, dim: int, heads: int, activation: str = "relu") -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)
        self.mlp = MLP([2 * dim, 2 * dim, dim], activation)

    def forward(
        self,
        x: Tensor,
        source: Tensor,
        mask_source: Tensor,
        pos_x: Tensor | None = None,
        pos_source: Tensor | None = None,
        sel: Selection | Tensor | None = None,
        impl: str = "dense",
        rotary: Tensor | None = None,
    ) -> Tensor:
        """Update ``x`` (B x N x C) with messages from ``source`` (B x M x C).

        Args:
            mask_source: B x M key validity.
            pos_x, pos_source: B x N x C / B x M x C positional features, or None.
            sel: optional guidance selection of source keys per query (or its mask).
            impl: ``"gather"`` or ``"dense"``, see :func:`attend`.
            rotary: 2 x B x N x Dh rotary encoding of the positions (:class:`RotaryPositions`)
                for self-attention (``source`` is ``x``), or None.

        Returns:
            The updated B x N x C descriptors.
        """
        qx = x if pos_x is None else x + pos_x
        ks = source if pos_source is None else source + pos_source
        q, k = self.q(qx), self.k(ks)
        if rotary is not None:
            q, k = apply_rotary(q, rotary, self.heads), apply_rotary(k, rotary, self.heads)
        message = attend(q, k, self.v(source), self.heads, mask_source, sel, impl)
        message = self.merge(message)
        return x + self.mlp(torch.cat([x, message], -1))


SelectionPair = tuple[Selection | Tensor | None, Selection | Tensor | None]


class GNNBlock(nn.Module):
    """Self-attention within each image, then cross-attention between them (own weights).

    Both images are updated from the descriptors at the start of each step (SuperGlue's order).
    """

    def __init__(self, dim: int, heads: int, activation: str = "relu") -> None:
        super().__init__()
        self.self_attn = AttentionalPropagation(dim, heads, activation)
        self.cross_attn = AttentionalPropagation(dim, heads, activation)

    def forward(
        self,
        d0: Tensor,
        d1: Tensor,
        mask0: Tensor,
        mask1: Tensor,
        pos_self: tuple[Tensor | None, Tensor | None],
        pos_cross: tuple[Tensor | None, Tensor | None],
        sel_self: SelectionPair,
        sel_cross: SelectionPair,
        impl: str,
        rotary: tuple[Tensor | None, Tensor | None] = (None, None),
    ) -> tuple[Tensor, Tensor]:
        """B x N x C, B x M x C descriptors -> updated descriptors.

        ``pos_*`` are the positional features used in self/cross attention (or None);
        ``sel_self`` the intra-image selections of images 0 and 1, ``sel_cross`` the
        selections of image-1 keys for image-0 queries and vice versa (or None); ``rotary``
        the rotary encodings of images 0 and 1 for self-attention (or None).
        """
        p0, p1 = pos_self
        d0, d1 = (
            self.self_attn(d0, d0, mask0, p0, p0, sel_self[0], impl, rotary[0]),
            self.self_attn(d1, d1, mask1, p1, p1, sel_self[1], impl, rotary[1]),
        )
        p0, p1 = pos_cross
        return (
            self.cross_attn(d0, d1, mask1, p0, p1, sel_cross[0], impl),
            self.cross_attn(d1, d0, mask0, p1, p0, sel_cross[1], impl),
        )
