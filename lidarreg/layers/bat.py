"""Bijective Association Transformer of RegFormer++ (Sec. 3.5, Eq. 7-11).

On the coarsest level, ``depth`` layers of window self attention (per frame) and window
cross attention (both directions) condition the source and target features on each
other (Eq. 7, Table 1), then **all-to-all point gathering** correlates every source token
with every valid target token (Eq. 8-11) into the initial motion embedding ``FE``.

Deliberate differences from the public RegFormer code: the gathering really is
all-to-all (the reference code took a global top-16 into the other cloud); the attention
blocks mask keys in every window and use stochastic depth (see ``docs/association.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as _checkpoint

from lidarreg_ops import gather_points, knn_points

from .checks import Size2, check_image, check_image_mask, check_tensor, valid_mask
from .helpers import SharedMLP, add_thin_linear_, flatten_image, masked_knn, masked_softmax, zero_invalid
from .swin import PointSwinBlock, drop_path_rates

__all__ = ["AllToAllGathering", "BATOutput", "BijectiveAssociation", "neighbor_mean_features"]

#: default memory budget (bytes) of the per-chunk pair temporaries of AllToAllGathering
DEFAULT_MEMORY_BUDGET = 256 * 2**20


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def neighbor_mean_features(xyz: Tensor, feat: Tensor, mask: Tensor, k: int, *, backend: str | None = None) -> Tensor:
    """Mean feature of each point's ``k`` spatial nearest valid neighbours (itself included).

    The neighbourhood descriptor behind the neighbour similarity of
    :class:`AllToAllGathering`. Neighbours are searched with
    :func:`lidarreg_ops.knn_points` among the valid points of the same batch element
    (fewer than ``k`` valid points: all of them).

    Args:
        xyz: ``(B, n, 3)`` coordinates.
        feat: ``(B, n, C)`` features.
        mask: ``(B, n)`` bool validity.
        k: neighbours (>= 1).

    Returns:
        ``(B, n, C)``, zero at invalid points.
    """
    B, n, _ = xyz.shape
    # valid points first (stable), so that knn_points' ragged lengths select them
    order = torch.argsort((~mask).to(torch.uint8), dim=1, stable=True)  # (B, n)
    lengths = mask.sum(dim=1)
    search = xyz.detach() if xyz.dtype in (torch.float32, torch.float64) else xyz.detach().float()  # autocast
    compact = torch.gather(search, 1, order[..., None].expand(B, n, 3)).contiguous()
    idx, _ = knn_points(compact, compact, k, ref_lengths=lengths, query_lengths=lengths, backend=backend)
    valid = idx >= 0  # (B, n, k) in compact order
    orig = torch.where(valid, torch.gather(order, 1, idx.clamp_min(0).reshape(B, -1)).reshape(idx.shape), -1)
    nb = gather_points(feat, orig)  # (B, n, k, C)
    mean = nb.sum(dim=2) / valid.sum(dim=2, keepdim=True).clamp_min(1).to(nb.dtype)
    inverse = torch.argsort(order, dim=1)
    mean = torch.gather(mean, 1, inverse[..., None].expand(B, n, mean.shape[-1]))
    return zero_invalid(mean, mask)


def _mlp(widths: Sequence[int], c_in: int, last_act: bool) -> SharedMLP:
    layers: list[nn.Module] = []
    for i, c_out in enumerate(widths):
        layers.append(nn.Linear(c_in, c_out))
        if i < len(widths) - 1 or last_act:
            layers.append(nn.ReLU(inplace=True))
        c_in = c_out
    return SharedMLP(*layers)


# --------------------------------------------------------------------------- #
# all-to-all gathering
# --------------------------------------------------------------------------- #
class AllToAllGathering(nn.Module):
    """All-to-all point gathering (Sec. 3.5, Eq. 8-11; Table 2).

    Every source token ``(x_i, cf_i)`` is paired with **every** valid target token
    ``(y_j, cf_j)`` (Table 2's ``K = 112`` is the number of tokens of the level, i.e.
    all of them). Per pair:

    * ``r_ij = x_i ⊕ y_j ⊕ (x_i - y_j) ⊕ ‖x_i - y_j‖`` (Eq. 8, 10 channels);
    * ``s_ij = cos(cf_i, cf_j)`` (Eq. 9);
    * ``n_ij = cos(nf_i, nf_j)``, the neighbour similarity "as in HRegNet": ``nf_i`` is
      the mean of ``cf`` over the ``neighbor_k`` spatial nearest valid neighbours of
      ``x_i`` in the source set (itself included), ``nf_j`` likewise in the target set
      (:func:`neighbor_mean_features`). HRegNet weights the neighbours with a learned
      attention; the plain mean is our parameter-free reading of the paper's one line;
    * ``L_ij = MLP1(cf_i ⊕ cf_j ⊕ r_ij ⊕ n_ij ⊕ s_ij)`` (Eq. 10), widths ``mlp``
      (Linear + ReLU per layer);
    * ``w_ij = softmax_j(MLP2(L_ij))`` per channel over the valid targets, widths
      ``attn_mlp`` (Linear + ReLU, the last Linear without activation: logits);
    * ``fe_i = Σ_j L_ij ⊙ w_ij`` (Eq. 11).

    Eq. 11 writes ``softmax(L)``; Table 2 lists two MLPs, ``[128, 64, 64], [128, 64]``,
    for this layer, so we read the softmax's argument as ``MLP2(L)`` (the attentive
    encoding of PointPWC / HALFlow cost volumes). ``attn_mlp[-1]`` must equal
    ``mlp[-1]`` (one weight per channel). ``attn_mlp=()`` gives Eq. 11 literally
    (``softmax(L)``).

    Memory: source tokens are processed in chunks of ``chunk_size`` rows (automatic by
    default: as many as keep the pair temporaries within ``memory_budget`` bytes), so
    the peak grows with ``chunk * m``, not ``n * m``. Chunking does not change the result.
    With ``checkpoint=True`` each chunk is recomputed in the backward pass, which bounds
    the training memory too (at the cost of a second forward). The first Linear of
    ``MLP1`` is evaluated by parts (source terms + target terms + pair terms), which
    equals the Linear on the concatenation without materialising it.

    A source token with no valid target gets ``fe = 0``; invalid sources get 0.

    ``k`` (the Table 11 (b) ablation "w/o all-to-all point gathering", and what the public
    RegFormer code actually does): with an int, each source token is paired only with its
    ``k`` nearest valid target tokens in 3D (:func:`lidarreg_ops.knn_points`, ties to the
    lower index) and the softmax of Eq. 11 runs over those; everything else is unchanged.
    ``k >= m`` (all valid targets) gives the all-to-all result. ``None`` (default) is the
    paper's all-to-all.

    Args:
        in_dim: feature channels ``C`` of ``cf``.
        mlp: widths of MLP1; ``mlp[-1]`` is the output width (64).
        attn_mlp: widths of MLP2.
        neighbor_k: neighbours of the neighbour similarity (reference code of HRegNet
            uses 8).
        chunk_size: source rows per chunk; ``None`` = automatic.
        memory_budget: bytes for the per-chunk temporaries (automatic chunking).
        checkpoint: activation checkpointing per chunk when gradients are needed.
        knn_backend: ``lidarreg_ops.knn_points`` backend of the neighbour search
            (``None`` = best available).
        k: ``None`` = every valid target (Eq. 8-11); an int = only the ``k`` nearest
            valid targets in 3D (Table 11 (b), the reference code's global top-k).

    Forward:
        ``src_xyz`` ``(B, n, 3)``, ``src_feat`` ``(B, n, C)``, ``src_mask`` ``(B, n)``
        bool | None, ``tgt_xyz`` ``(B, m, 3)``, ``tgt_feat`` ``(B, m, C)``,
        ``tgt_mask`` ``(B, m)`` bool | None -> ``fe`` ``(B, n, mlp[-1])``.
    """

    def __init__(
        self,
        in_dim: int = 64,
        mlp: Sequence[int] = (128, 64, 64),
        attn_mlp: Sequence[int] = (128, 64),
        neighbor_k: int = 8,
        chunk_size: int | None = None,
        memory_budget: int = DEFAULT_MEMORY_BUDGET,
        checkpoint: bool = False,
        knn_backend: str | None = None,
        k: int | None = None,
    ) -> None:
        super().__init__()
        mlp = tuple(int(c) for c in mlp)
        attn_mlp = tuple(int(c) for c in attn_mlp)
        if not isinstance(in_dim, int) or in_dim < 1:
            raise ValueError(f"in_dim must be a positive int, got {in_dim!r}")
        if not mlp or any(c < 1 for c in mlp):
            raise ValueError(f"mlp must be a non-empty sequence of positive widths, got {mlp!r}")
        if any(c < 1 for c in attn_mlp) or (attn_mlp and attn_mlp[-1] != mlp[-1]):
            raise ValueError(
                f"attn_mlp must end with mlp[-1]={mlp[-1]} channels (one softmax weight per channel), got {attn_mlp!r}"
            )
        if not isinstance(neighbor_k, int) or neighbor_k < 1:
            raise ValueError(f"neighbor_k must be a positive int, got {neighbor_k!r}")
        if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
            raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
        if memory_budget < 1:
            raise ValueError(f"memory_budget must be positive, got {memory_budget!r}")
        if k is not None and (not isinstance(k, int) or isinstance(k, bool) or k < 1):
            raise ValueError(f"k must be a positive int (k nearest targets) or None (all targets), got {k!r}")
        self.k = k
        self.in_dim = in_dim
        self.out_dim = mlp[-1]
        self.widths = mlp
        self.attn_widths = attn_mlp
        self.neighbor_k = neighbor_k
        self.chunk_size = chunk_size
        self.memory_budget = int(memory_budget)
        self.checkpoint = bool(checkpoint)
        self.knn_backend = knn_backend
        #: input channels of MLP1: cf_i, cf_j (2C), r (10), n (1), s (1)
        self.pair_dim = 2 * in_dim + 12
        self.mlp1 = _mlp(mlp, self.pair_dim, last_act=True)
        self.mlp2 = _mlp(attn_mlp, mlp[-1], last_act=False) if attn_mlp else nn.Identity()

    def extra_repr(self) -> str:
        return (
            f"in_dim={self.in_dim}, mlp={self.widths}, attn_mlp={self.attn_widths}, "
            f"neighbor_k={self.neighbor_k}, chunk_size={self.chunk_size}, k={self.k}"
        )

    # the concatenation order of MLP1's input, i.e. of the columns of mlp1[0].weight
    def _split_first_layer(self) -> dict[str, Tensor]:
        Wt = self.mlp1[0].weight  # (c1, 2C + 12)
        C = self.in_dim
        cols = {"cf_i": (0, C), "cf_j": (C, 2 * C), "x": (2 * C, 2 * C + 3), "y": (2 * C + 3, 2 * C + 6),
                "d": (2 * C + 6, 2 * C + 9), "dist": (2 * C + 9, 2 * C + 10), "n": (2 * C + 10, 2 * C + 11),
                "s": (2 * C + 11, 2 * C + 12)}
        return {k: Wt[:, a:b] for k, (a, b) in cols.items()}

    def auto_chunk_size(self, B: int, m: int, itemsize: int) -> int:
        """Source rows per chunk that keep ``B * chunk * m`` pair temporaries within budget."""
        # live per pair at the peak (measured on CPU): the hidden layers, L, logits, exp, w, L*w
        per_pair = (sum(self.widths) + sum(self.attn_widths) + max(self.widths) + 4 * self.out_dim + 16) * itemsize
        return max(1, self.memory_budget // max(1, B * m * per_pair))

    def forward(
        self,
        src_xyz: Tensor,
        src_feat: Tensor,
        src_mask: Tensor | None,
        tgt_xyz: Tensor,
        tgt_feat: Tensor,
        tgt_mask: Tensor | None,
    ) -> Tensor:
        check_tensor(src_xyz, "src_xyz", "(B, n, 3)", ndim=3, last=3, floating=True)
        check_tensor(src_feat, "src_feat", f"(B, n, {self.in_dim})", ndim=3, last=self.in_dim, floating=True)
        check_tensor(tgt_xyz, "tgt_xyz", "(B, m, 3)", ndim=3, last=3, floating=True)
        check_tensor(tgt_feat, "tgt_feat", f"(B, m, {self.in_dim})", ndim=3, last=self.in_dim, floating=True)
        B, n, _ = src_xyz.shape
        m = tgt_xyz.shape[1]
        if src_feat.shape[:2] != (B, n):
            raise ValueError(f"src_feat must have shape (B, n, C) = {(B, n, self.in_dim)}, got {tuple(src_feat.shape)}")
        if tgt_xyz.shape[0] != B:
            raise ValueError(f"tgt_xyz must have batch size B={B}, got shape {tuple(tgt_xyz.shape)}")
        if tgt_feat.shape[:2] != (B, m):
            raise ValueError(f"tgt_feat must have shape (B, m, C) = {(B, m, self.in_dim)}, got {tuple(tgt_feat.shape)}")
        src_mask = valid_mask(src_mask, "src_mask", (B, n), src_xyz.device, dims="(B, n)")
        tgt_mask = valid_mask(tgt_mask, "tgt_mask", (B, m), src_xyz.device, dims="(B, n)")
        dtype = src_feat.dtype
        xs, fs = zero_invalid(src_xyz.to(dtype), src_mask), zero_invalid(src_feat, src_mask)
        yt, ft = zero_invalid(tgt_xyz.to(dtype), tgt_mask), zero_invalid(tgt_feat, tgt_mask)

        # neighbour descriptors and the normalised vectors of the two cosine similarities
        k, kb = self.neighbor_k, self.knn_backend
        ns = F.normalize(neighbor_mean_features(xs, fs, src_mask, k, backend=kb), dim=-1, eps=1e-8)
        nt = F.normalize(neighbor_mean_features(yt, ft, tgt_mask, k, backend=kb), dim=-1, eps=1e-8)
        fs_hat = F.normalize(fs, dim=-1, eps=1e-8)
        ft_hat = F.normalize(ft, dim=-1, eps=1e-8)

        # first Linear of MLP1 by parts: W [cf_i, cf_j, x, y, x - y, |x - y|, n, s] + b
        Wp = self._split_first_layer()
        bias = self.mlp1[0].bias
        src_part = F.linear(fs, Wp["cf_i"]) + F.linear(xs, Wp["x"] + Wp["d"]) + bias  # (B, n, c1)
        tgt_part = F.linear(ft, Wp["cf_j"]) + F.linear(yt, Wp["y"] - Wp["d"])  # (B, m, c1)
        w_pair = torch.cat([Wp["dist"], Wp["n"], Wp["s"]], dim=1)  # (c1, 3)

        if self.k is None:
            fn, cols, extra = self._pairs, m, (tgt_mask,)
            knn_idx = None
        else:  # Table 11 (b): only the k nearest valid targets of each source (-1 padded)
            cols = max(1, min(self.k, m))
            knn_idx = masked_knn(xs, src_mask, yt, tgt_mask, cols, backend=kb)  # (B, n, cols)
            fn, extra = self._pairs_knn, ()
        chunk = self.chunk_size or self.auto_chunk_size(B, cols, torch.finfo(dtype).bits // 8)
        outs = []
        for a in range(0, n, chunk):
            sl = slice(a, min(n, a + chunk))
            args = (xs[:, sl], fs_hat[:, sl], ns[:, sl], src_part[:, sl], yt, ft_hat, nt, tgt_part, w_pair)
            args = args + (extra if knn_idx is None else (knn_idx[:, sl],))
            if self.checkpoint and torch.is_grad_enabled():
                outs.append(_checkpoint(fn, *args, use_reentrant=False))
            else:
                outs.append(fn(*args))
        fe = torch.cat(outs, dim=1) if outs else src_feat.new_zeros(B, 0, self.out_dim)
        return zero_invalid(fe, src_mask)

    def _pairs(
        self,
        xs: Tensor,
        fs_hat: Tensor,
        ns: Tensor,
        src_part: Tensor,
        yt: Tensor,
        ft_hat: Tensor,
        nt: Tensor,
        tgt_part: Tensor,
        w_pair: Tensor,
        tgt_mask: Tensor,
    ) -> Tensor:
        """``fe`` of a chunk of ``c`` sources against all ``m`` targets: ``(B, c, out)``."""
        dist = torch.linalg.vector_norm(xs.unsqueeze(2) - yt.unsqueeze(1), dim=-1)  # (B, c, m)
        s = fs_hat @ ft_hat.transpose(1, 2)  # (B, c, m)  Eq. 9
        nsim = ns @ nt.transpose(1, 2)  # (B, c, m)  neighbour similarity
        pair = torch.stack([dist, nsim, s], dim=-1)  # (B, c, m, 3)
        h = add_thin_linear_(src_part.unsqueeze(2) + tgt_part.unsqueeze(1), pair, w_pair)  # (B, c, m, c1)
        L = self.mlp1.forward_from(self.mlp1[1](h), 2)  # (B, c, m, out)  Eq. 10 (ReLU in place on h)
        logits = self.mlp2(L)
        w = masked_softmax(logits, tgt_mask[:, None, :, None], dim=2)  # all-zero where no valid target
        return (L * w).sum(dim=2)  # Eq. 11

    def _pairs_knn(
        self,
        xs: Tensor,
        fs_hat: Tensor,
        ns: Tensor,
        src_part: Tensor,
        yt: Tensor,
        ft_hat: Tensor,
        nt: Tensor,
        tgt_part: Tensor,
        w_pair: Tensor,
        idx: Tensor,
    ) -> Tensor:
        """``fe`` of a chunk of ``c`` sources against their ``k`` nearest targets ``idx`` (B, c, k)."""
        yj = gather_points(yt, idx)  # (B, c, k, 3)
        dist = torch.linalg.vector_norm(xs.unsqueeze(2) - yj, dim=-1)  # (B, c, k)
        s = (fs_hat.unsqueeze(2) * gather_points(ft_hat, idx)).sum(-1)  # Eq. 9
        nsim = (ns.unsqueeze(2) * gather_points(nt, idx)).sum(-1)
        pair = torch.stack([dist, nsim, s], dim=-1)  # (B, c, k, 3)
        h = add_thin_linear_(src_part.unsqueeze(2) + gather_points(tgt_part, idx), pair, w_pair)
        L = self.mlp1.forward_from(self.mlp1[1](h), 2)  # (B, c, k, out)  Eq. 10 (ReLU in place on h)
        logits = self.mlp2(L)
        w = masked_softmax(logits, (idx >= 0).unsqueeze(-1), dim=2)  # 0 at padding
        return (L * w).sum(dim=2)  # Eq. 11 over the k nearest


# --------------------------------------------------------------------------- #
# Bijective Association Transformer
# --------------------------------------------------------------------------- #
@dataclass
class BATOutput:
    """Output of :class:`BijectiveAssociation`.

    Attributes:
        fe: ``(B, n, D)`` initial motion embedding ``FE`` (Eq. 11), one row per source
            token, ``n = h * w`` in row-major order; zero at invalid sources.
        src: ``(B, h, w, C)`` conditioned source features ``F~_S`` (zero where invalid).
        tgt: ``(B, h, w, C)`` conditioned target features ``F~_T``.
        src_mask: ``(B, h, w)`` bool.
        tgt_mask: ``(B, h, w)`` bool.
        src_xyz: ``(B, h, w, 3)`` source token coordinates (zero where invalid).
        tgt_xyz: ``(B, h, w, 3)`` target token coordinates.
    """

    fe: Tensor
    src: Tensor
    tgt: Tensor
    src_mask: Tensor
    tgt_mask: Tensor
    src_xyz: Tensor
    tgt_xyz: Tensor

    @property
    def fe_mask(self) -> Tensor:
        """``(B, n)`` validity of the rows of ``fe`` (the source mask, flattened row-major)."""
        return rearrange(self.src_mask, "b h w -> b (h w)")

    @property
    def src_points(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(xyz (B, n, 3), feat (B, n, C), mask (B, n))``: the source tokens as a point set."""
        return flatten_image(self.src_xyz, self.src, self.src_mask)

    @property
    def tgt_points(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(xyz (B, m, 3), feat (B, m, C), mask (B, m))``: the target tokens as a point set."""
        return flatten_image(self.tgt_xyz, self.tgt, self.tgt_mask)


class BijectiveAssociation(nn.Module):
    """Bijective Association Transformer, BAT (Sec. 3.5, Eq. 7-11; Table 1).

    ``depth`` layers; layer ``l`` (regular windows for even ``l``, shifted for odd ``l``):

    1. self window attention per frame: ``S = Self(S)``, ``T = Self(T)``
       (a :class:`~lidarreg.layers.swin.PointSwinBlock`);
    2. cross window attention in both directions from the same pre-cross features
       (Eq. 7): ``S' = Cross(S | T)``, ``T' = Cross(T | S)`` (a ``PointSwinBlock`` with
       ``cross=True``: queries from one frame, keys / values from the other, keys
       masked by the other frame's projection mask).

    The weights of each block are shared by the two frames and the two directions (a
    Siamese layer): swapping source and target swaps ``src`` and ``tgt``. Then
    :class:`AllToAllGathering` turns the conditioned features and the coordinates into
    the motion embedding ``fe``. ``use_cross_attention=False`` is the Table 10
    ablation (self attention only).

    Args:
        dim: channels (Table 1: 64).
        num_heads: heads (Table 1: 8).
        depth: layers (Table 1: 6 self + 6 cross).
        window_size: window (Sec. 4.1: 4).
        mlp_ratio: MLP width / dim (Table 1: [64, 256, 64] -> 4).
        drop_path: stochastic depth rate of every block (Table 1 "Dropout 0.1", read
            as in :class:`~lidarreg.layers.swin.PointSwinStage`), or a sequence of ``depth``.
        gather: the gathering module; ``None`` builds ``AllToAllGathering(in_dim=dim)``.
        use_cross_attention: ``False`` drops the cross-attention blocks.
        qkv_bias, proj_drop, attn_drop, norm_layer, act_layer, wrap_columns, use_mask:
            passed to every block.

    Forward:
        ``src_feat`` ``(B, h, w, C)``, ``src_xyz`` ``(B, h, w, 3)``, ``src_mask``
        ``(B, h, w)`` bool, ``tgt_feat``, ``tgt_xyz``, ``tgt_mask`` likewise (the same
        ``h x w``) -> :class:`BATOutput`.
    """

    def __init__(
        self,
        dim: int = 64,
        num_heads: int = 8,
        depth: int = 6,
        window_size: Size2 = 4,
        mlp_ratio: float = 4.0,
        drop_path: float | Sequence[float] = 0.1,
        gather: nn.Module | None = None,
        use_cross_attention: bool = True,
        qkv_bias: bool = True,
        proj_drop: float = 0.0,
        attn_drop: float = 0.0,
        norm_layer: Callable[[int], nn.Module] = nn.LayerNorm,
        act_layer: type[nn.Module] = nn.GELU,
        wrap_columns: bool = True,
        use_mask: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth must be a positive int, got {depth!r}")
        rates = drop_path_rates(drop_path, depth)
        self.dim = dim
        self.depth = depth
        self.use_cross_attention = bool(use_cross_attention)

        def block(i: int, cross: bool) -> PointSwinBlock:
            return PointSwinBlock(
                dim, num_heads, window_size, shift=i % 2 == 1, mlp_ratio=mlp_ratio, qkv_bias=qkv_bias,
                proj_drop=proj_drop, attn_drop=attn_drop, drop_path=rates[i], norm_layer=norm_layer,
                act_layer=act_layer, wrap_columns=wrap_columns, use_mask=use_mask, cross=cross,
            )

        self.self_blocks = nn.ModuleList(block(i, False) for i in range(depth))
        self.cross_blocks = (
            nn.ModuleList(block(i, True) for i in range(depth)) if self.use_cross_attention else None
        )
        self.gather = AllToAllGathering(in_dim=dim) if gather is None else gather

    def forward(
        self,
        src_feat: Tensor,
        src_xyz: Tensor,
        src_mask: Tensor | None,
        tgt_feat: Tensor,
        tgt_xyz: Tensor,
        tgt_mask: Tensor | None,
    ) -> BATOutput:
        """Associate the coarsest levels of the two frames into the motion embedding ``FE``.

        Args:
            src_feat: ``(B, h, w, C)`` source features, ``C = dim``.
            src_xyz: ``(B, h, w, 3)`` source token coordinates.
            src_mask: ``(B, h, w)`` bool, True at valid source tokens (None: all valid).
            tgt_feat: ``(B, h, w, C)`` target features (the source's ``h x w``).
            tgt_xyz: ``(B, h, w, 3)`` target token coordinates.
            tgt_mask: ``(B, h, w)`` bool (None: all valid).

        Returns:
            :class:`BATOutput`: ``fe`` ``(B, h * w, D)`` (zero at invalid sources), the
            conditioned features ``src`` / ``tgt`` ``(B, h, w, C)``, the masks and coordinates.
        """
        check_image(src_feat, "src_feat", self.dim)
        check_image(tgt_feat, "tgt_feat", self.dim)
        if tgt_feat.shape != src_feat.shape:
            raise ValueError(
                f"tgt_feat must have the shape of src_feat (B, h, w, C) = {tuple(src_feat.shape)} (window cross "
                f"attention needs one layout), got {tuple(tgt_feat.shape)}"
            )
        for name, p in (("src_xyz", src_xyz), ("tgt_xyz", tgt_xyz)):
            check_image(p, name, 3)
            if p.shape[:3] != src_feat.shape[:3]:
                raise ValueError(f"{name} must have shape (B, h, w, 3) = {(*src_feat.shape[:3], 3)}, got {tuple(p.shape)}")
        src_mask = check_image_mask(src_mask, "src_mask", src_feat)
        tgt_mask = check_image_mask(tgt_mask, "tgt_mask", tgt_feat)

        # both frames go through each (shared) block as one batch: (2B, h, w, C), source first
        B = src_feat.shape[0]
        x, mask = torch.cat([src_feat, tgt_feat]), torch.cat([src_mask, tgt_mask])
        other_mask = torch.cat([tgt_mask, src_mask])
        for i in range(self.depth):
            x = self.self_blocks[i](x, mask)
            if self.cross_blocks is not None:  # the source attends to the target and vice versa
                x = self.cross_blocks[i](x, mask, torch.cat([x[B:], x[:B]]), other_mask)
        s, t = x[:B], x[B:]

        src_xyz, tgt_xyz = zero_invalid(src_xyz, src_mask), zero_invalid(tgt_xyz, tgt_mask)
        fe = self.gather(*flatten_image(src_xyz, s, src_mask), *flatten_image(tgt_xyz, t, tgt_mask))
        return BATOutput(fe=fe, src=s, tgt=t, src_mask=src_mask, tgt_mask=tgt_mask, src_xyz=src_xyz, tgt_xyz=tgt_xyz)
