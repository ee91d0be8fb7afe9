"""Surface planes of a level image, fitted to the dense image it was sampled from.

A pyramid level keeps one point per block of its input image (16 x 224 pixels of a
64 x 1792 scan: one point per 4 x 8 block). The plane of a level point's neighbourhood,
fitted to the level's own points, is poor where the level is sparse: on the ground a block's
neighbours at the same level often lie on one ring, and the smallest eigenvector of a line
is any direction across it. :func:`block_planes` fits each level point's plane to the
points of the *input* image around its block instead (the block, grown by ``grow`` on each
axis, within ``radius`` of the level point): a few hundred points over several rings. A
window whose points within the radius lie on one ring gives no plane (``min_rows``).

The refiner's correspondences project onto these planes
(``PWCPoseRefiner(planes="input")``, ``docs/refinement.md``). Parameter-free and without
gradient.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lidarreg_ops import window_moments

from .checks import check_tensor

__all__ = ["block_planes", "block_windows"]

#: a window's pixels are strided down to at most this many rows and columns
_WINDOW_ROWS, _WINDOW_COLS = 16, 32


def _smallest_eigenvector(cov: Tensor) -> tuple[Tensor, Tensor]:
    """Eigenvalues (ascending) and the unit eigenvector of the smallest one of symmetric 3 x 3
    matrices given by their upper triangles ``(..., 6)`` = (xx, xy, xz, yy, yz, zz), in closed
    form (the trigonometric solution; the eigenvector as the largest cross product of two rows
    of ``A - l1 I``). Where the smallest eigenvalue is repeated (a line or a blob) the vector
    is some unit vector of its eigenspace."""
    a, b, c, d, e, f = cov.unbind(-1)
    q = (a + d + f) / 3
    p1 = b * b + c * c + e * e
    p2 = (a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2 * p1
    p = torch.sqrt(p2 / 6).clamp_min(1e-30)
    # B = (A - q I) / p; r = det(B) / 2
    ba, bd, bf, bb, bc, be = (a - q) / p, (d - q) / p, (f - q) / p, b / p, c / p, e / p
    r = (ba * (bd * bf - be * be) - bb * (bb * bf - be * bc) + bc * (bb * be - bd * bc)) / 2
    phi = torch.acos(r.clamp(-1, 1)) / 3
    l3 = q + 2 * p * torch.cos(phi)
    l1 = q + 2 * p * torch.cos(phi + 2 * torch.pi / 3)
    l2 = 3 * q - l1 - l3
    flat = p2 <= 1e-30 * (q * q).clamp_min(1e-300)  # a multiple of I
    l1, l2, l3 = (torch.where(flat, q, v) for v in (l1, l2, l3))
    r0 = torch.stack([a - l1, b, c], -1)
    r1 = torch.stack([b, d - l1, e], -1)
    r2 = torch.stack([c, e, f - l1], -1)
    cands = torch.stack([torch.cross(r0, r1, dim=-1), torch.cross(r0, r2, dim=-1), torch.cross(r1, r2, dim=-1)], -2)
    norms = cands.norm(dim=-1)
    best = norms.argmax(-1, keepdim=True)
    v = torch.gather(cands, -2, best.unsqueeze(-1).expand(*best.shape, 3)).squeeze(-2)
    n = torch.gather(norms, -1, best)
    fallback = torch.zeros_like(v)
    fallback[..., 2] = 1.0
    v = torch.where(n > 0, v / n.clamp_min(1e-300), fallback)
    return torch.stack([l1, l2, l3], -1).clamp_min(0), v.float()


def block_windows(image_hw: tuple[int, int], level_hw: tuple[int, int], grow: int = 2) -> dict:
    """The windows :func:`block_planes` fits a level's planes in, as the keyword arguments of
    :func:`lidarreg_ops.window_moments`: blocks of ``(sh, sw) = (ceil(H / h), ceil(W / w))``
    pixels, each point's window ``grow`` blocks wide and centred on its block, every ``dh``-th
    row and ``dw``-th column of it so that at most 16 x 32 pixels take part.

    Returns:
        ``dict(block=(sh, sw), window=(kr, kc), dilation=(dh, dw), offset=(ph, pw))``.
    """
    (H, W), (h, w) = image_hw, level_hw
    sh, sw = -(-H // h), -(-W // w)
    kh, kw = sh * grow, sw * grow
    dh, dw = max(1, kh // _WINDOW_ROWS), max(1, kw // _WINDOW_COLS)
    return dict(block=(sh, sw), window=(-(-kh // dh), -(-kw // dw)), dilation=(dh, dw),
                offset=((kh - sh) // 2, (kw - sw) // 2))


def block_planes(image_xyz: Tensor, image_mask: Tensor, level_xyz: Tensor, level_mask: Tensor, *,
                 radius: float, grow: int = 2, min_points: int = 5,
                 wrap: bool = True, min_rows: int = 2) -> tuple[Tensor, Tensor]:
    """The plane of every level point, fitted to the input-image points of its block.

    The level is a sampling of the image by blocks of ``(sh, sw) = (ceil(H / h), ceil(W /
    w))`` pixels. For level pixel ``(r, c)`` the points of the image window of ``(grow * sh,
    grow * sw)`` pixels centred on its block that are valid and within ``radius`` of the
    level point give the covariance whose smallest eigenvector is the normal.

    Args:
        image_xyz: (B, H, W, 3) the dense image; ignored where ``image_mask`` is False.
        image_mask: (B, H, W) bool.
        level_xyz: (B, h, w, 3) the level points (in the image's frame).
        level_mask: (B, h, w) bool.
        radius: metres; farther image points take no part in a point's plane.
        grow: window size in blocks (1: the block alone; 2: half a block on each side).
        min_points: fewer valid points in the window give no plane.
        min_rows: the points must lie on at least this many image rows (rings), or there is
            no plane. One ring's points are a line along the ring that the range noise spreads
            along the laser's rays; its smallest eigenvector is then tilted to contain the rays
            (on the ground: by the rays' depression angle), which biases every match that lands
            a little nearer or farther than the level point.
        wrap: the azimuth wraps around (360-degree scans).

    Returns:
        normal (B, h, w, 3) unit normals (sign arbitrary; 0 where there is no plane) and
        planarity (B, h, w) ``1 - l1 / l2`` of the covariance's ascending eigenvalues, in
        [0, 1]: 1 where the normal is well defined (a plane, however elongated: a strip of
        ground along a ring), 0 for a line or a blob (and where there is no plane or the
        level pixel is invalid).
    """
    check_tensor(image_xyz, "image_xyz", "(B, H, W, 3)", ndim=4, last=3)
    check_tensor(level_xyz, "level_xyz", "(B, h, w, 3)", ndim=4, last=3)
    B, H, W, _ = image_xyz.shape
    _, h, w, _ = level_xyz.shape
    if image_mask.shape != (B, H, W) or image_mask.dtype != torch.bool:
        raise ValueError(f"image_mask must be bool of shape ({B}, {H}, {W}), got {image_mask.dtype} "
                         f"{tuple(image_mask.shape)}")
    if level_mask.shape != (level_xyz.shape[0], h, w) or level_mask.dtype != torch.bool:
        raise ValueError(f"level_mask must be bool of shape {tuple(level_xyz.shape[:3])}, got {level_mask.dtype} "
                         f"{tuple(level_mask.shape)}")
    if level_xyz.shape[0] != B:
        raise ValueError(f"batch size mismatch: image has B={B}, level has B={level_xyz.shape[0]}")
    if h > H or w > W:
        raise ValueError(f"the level ({h} x {w}) must not be larger than the image ({H} x {W})")
    if not (isinstance(radius, (int, float)) and radius > 0):
        raise ValueError(f"radius must be a positive number (metres), got {radius!r}")
    if not (isinstance(grow, int) and grow >= 1):
        raise ValueError(f"grow must be an int >= 1, got {grow!r}")
    if not (isinstance(min_rows, int) and min_rows >= 1):
        raise ValueError(f"min_rows must be an int >= 1, got {min_rows!r}")
    with torch.no_grad():
        cnt, _, cov, rows = window_moments(image_xyz.detach().float(), image_mask, level_xyz.detach().float(),
                                           float(radius), wrap=wrap, **block_windows((H, W), (h, w), grow))
        cnt, rows = cnt.reshape(B, h * w), rows.reshape(B, h * w)
        evals, normal = _smallest_eigenvector(cov.reshape(B, h * w, 6))
        ok = (cnt >= min_points) & level_mask.reshape(B, h * w) & (evals[..., 2] > 0)
        if min_rows > 1:
            ok = ok & (rows >= min_rows)
        normal = torch.where(ok.unsqueeze(-1), normal, torch.zeros_like(normal))
        planarity = (1 - evals[..., 0] / evals[..., 1].clamp_min(1e-12)).clamp(0, 1)
        planarity = torch.where(ok, planarity, torch.zeros_like(planarity))
    dtype = level_xyz.dtype
    return normal.to(dtype).reshape(B, h, w, 3), planarity.to(dtype).reshape(B, h, w)
