"""Coarse pose by correlating bird's-eye-view structure maps (yaw and translation search).

A vehicle-mounted scanner moves mostly in the ground plane, and the upright structure it
sees (walls, poles, trunks, parked cars) looks the same from above in both scans. This layer
turns each scan into a bird's-eye-view *structure map* -- a grid cell is 1 where the points
in it span more than ``min_height`` vertically, so that the ground (and with it the sensor's
mounting height and the road's slope) drops out -- and finds the yaw ``psi`` and the shift
``s`` that best lay the source's map onto the target's:

    score(psi, s) = sum_cells  S_psi(u) * T(u + s),     (psi*, s*) = argmax score

where ``S_psi`` is the source map rotated by ``psi``; the shift and the yaw get a parabolic
refinement through the peak's neighbours (below a cell, below a yaw step).

Before the maps are drawn, both scans are levelled (``tilt="ground"``, the default): each by
the rotation that makes its ground plane horizontal (:func:`lidarreg.layers.ground.ground_plane`),
so that the relative roll and pitch, and the height, come from the two ground planes, and
the search in the levelled frames gives the rest. A pair in which a scan has no ground to fit
(too few cells), and every pair with ``tilt="given"``, keeps the roll and pitch of a given
rotation (the pose head's) instead. The yaw is searched around the given rotation's yaw:
within ``yaw_range_deg`` of it, or over the whole circle (``yaw_range_deg >= 180``, the
default), where the given yaw only sets where the grid of yaws falls (its candidates are the
given yaw plus whole steps) and a scan pair is registered whatever its
relative heading (a turn, a loop, scans taken in opposite directions). The
result is a coarse pose (within about a cell and a yaw step) for a learned refiner; the layer
has no parameters and no gradient flows through the search (with the given tilt, the rotation
keeps the gradient of the rotation it was given).

This is not in the paper: RegFormer++ regresses the coarse translation from pooled features
(Sec. 3.7). ``docs/bev_search.md`` says why the toolkit offers this instead, and what it costs.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import torch
from torch import Tensor, nn

from lidarreg_ops import cell_height_span, rotate_cells, shift_overlap

from ..geometry import matrix_to_quat, quat_mul, quat_to_matrix
from .checks import check_cloud_pair, check_mask, check_tensor
from .ground import ground_plane, level_rotation

__all__ = ["BEVPoseSearch", "BEVSearchOutput", "bev_structure_map", "moved_structure_maps", "pad_clouds",
           "rotate_structure_map", "seen_free_map"]


def pad_clouds(clouds, device=None) -> tuple[Tensor, Tensor]:
    """A batch of clouds as one padded tensor, for the search to read every point of a scan.

    Args:
        clouds: a list of B (N_i, 3+) point arrays or tensors (x, y, z first).
        device: of the result (None: the first cloud's, the CPU for arrays).

    Returns:
        ``(xyz (B, N, 3) float32, mask (B, N) bool)`` with ``N = max N_i``; ``mask`` marks the
        points given whose coordinates are finite.
    """
    pts = [torch.as_tensor(c)[:, :3] for c in clouds]
    if not pts:
        raise ValueError("pad_clouds: no clouds")
    device = pts[0].device if device is None else device
    if len(pts) == 1:  # one cloud: no copy into a padded batch
        p = pts[0].to(device=device, dtype=torch.float32)
        mask = torch.isfinite(p).all(-1)
        return (p if bool(mask.all()) else p.nan_to_num(0.0, 0.0, 0.0))[None], mask[None]
    n = max(p.shape[0] for p in pts)
    xyz = torch.empty(len(pts), n, 3, device=device)
    mask = torch.zeros(len(pts), n, dtype=torch.bool, device=device)
    for b, p in enumerate(pts):
        m = p.shape[0]
        xyz[b, :m] = p  # (a copy into float32)
        xyz[b, m:] = 0.0
        ok = torch.isfinite(xyz[b, :m]).all(-1)
        mask[b, :m] = ok
        if not bool(ok.all()):
            xyz[b, :m].nan_to_num_(0.0, 0.0, 0.0)
    return xyz, mask


def bev_structure_map(xyz: Tensor, mask: Tensor, *, cell: float = 1.0, extent: float = 40.0,
                      min_height: float = 0.3) -> Tensor:
    """Bird's-eye-view structure maps of a batch of clouds.

    Args:
        xyz: (B, N, 3) points (x, y in the ground plane, z up).
        mask: (B, N) bool, the valid points.
        cell: side of a grid cell (m).
        extent: the grid covers ``[-extent, extent)`` in x and y (m).
        min_height: a cell is structure where its points span more than this vertically (m).

    Returns:
        (B, G, G) float maps, ``G = round(2 * extent / cell)``; ``map[b, i, j]`` is the cell
        ``x in [-extent + i * cell, ...)``, ``y in [-extent + j * cell, ...)``; 1 for structure,
        else 0.
    """
    check_tensor(xyz, "xyz", "(B, N, 3)", ndim=3, last=3, floating=True)
    check_mask(mask, "mask", xyz.shape[:2], dims="(B, N)")
    if cell <= 0 or extent <= 0:
        raise ValueError(f"cell and extent must be positive, got cell={cell}, extent={extent}")
    return (cell_height_span(xyz.detach().float(), mask, cell, extent) > min_height).float()


def moved_structure_maps(src_xyz: Tensor, src_mask: Tensor, transforms: Tensor, *, cell: float = 1.0,
                         extent: float = 40.0, min_height: float = 0.3) -> tuple[Tensor, Tensor]:
    """The structure maps of each source moved by each of its K candidate poses, for scores of
    poses (:class:`lidarreg.layers.confidence.PoseConfidence`,
    :class:`lidarreg.layers.free_space.FreeSpaceCheck`).

    Args:
        src_xyz: (B, N, 3) points; src_mask: (B, N) bool.
        transforms: (B, K, 4, 4) source -> target poses (a non-finite pose moves nothing: the
            identity stands in for it).
        cell, extent, min_height: of :func:`bev_structure_map`.

    Returns:
        ``(maps (B * K, G, G) float, finite (B * K,) bool)``, candidate-major within each pair.
    """
    B, K = transforms.shape[:2]
    T = transforms.detach().float().reshape(B * K, 4, 4)
    finite = torch.isfinite(T).flatten(1).all(1)
    T = torch.where(finite[:, None, None], T, torch.eye(4, device=T.device).expand_as(T))
    src = src_xyz.detach().float().repeat_interleave(K, 0) if K > 1 else src_xyz.detach().float()
    moved = torch.baddbmm(T[:, None, :3, 3], src, T[:, :3, :3].transpose(1, 2))  # R p + t, in one pass
    maps = bev_structure_map(moved, src_mask.repeat_interleave(K, 0) if K > 1 else src_mask, cell=cell,
                             extent=extent, min_height=min_height)
    return maps, finite


def seen_free_map(xyz: Tensor, mask: Tensor, *, cell: float = 1.0, extent: float = 40.0, bins: int = 720,
                  margin: float = 2.0) -> Tensor:
    """Where each cloud's sensor saw free space, on the grid of :func:`bev_structure_map`.

    A cell is seen free where its centre lies nearer the sensor (the origin) than the cloud's
    farthest return in its azimuth, less ``margin``: the lasers passed through it.

    Args:
        xyz: (B, N, 3) points in the sensor's frame (x, y in the ground plane); mask: (B, N) bool.
        cell, extent: of the grid (m); bins: azimuth bins of the farthest returns; margin: (m).

    Returns:
        (B, G, G) bool, ``G = round(2 * extent / cell)``.
    """
    check_tensor(xyz, "xyz", "(B, N, 3)", ndim=3, last=3, floating=True)
    check_mask(mask, "mask", xyz.shape[:2], dims="(B, N)")
    if cell <= 0 or extent <= 0 or bins < 1 or margin < 0:
        raise ValueError(f"seen_free_map: cell, extent and bins must be positive and margin >= 0, got cell={cell}, "
                         f"extent={extent}, bins={bins}, margin={margin}")
    x = xyz.detach().double()
    r = torch.hypot(x[..., 0], x[..., 1])
    r = torch.where(mask & torch.isfinite(r), r, 0.0)
    az_bin = lambda az: torch.floor((az + math.pi) / (2 * math.pi) * bins).long().remainder(bins)  # noqa: E731
    b = az_bin(torch.atan2(x[..., 1], x[..., 0]).nan_to_num(0.0))
    far = torch.zeros(x.shape[0], bins, dtype=torch.float64, device=x.device).scatter_reduce_(1, b, r, "amax").float()
    G = int(round(2 * extent / cell))
    centre = (torch.arange(G, dtype=torch.float64, device=x.device) + 0.5) * cell - extent  # cell centres (m)
    cx, cy = centre[:, None].expand(G, G), centre[None, :].expand(G, G)
    cell_range, cell_bin = torch.hypot(cx, cy).float(), az_bin(torch.atan2(cy, cx))
    return cell_range < far[:, cell_bin.flatten()].view(-1, G, G) - margin


def rotate_structure_map(smap: Tensor, psi: Tensor, centre: Tensor | None = None) -> Tensor:
    """(B, G, G) structure maps turned about their centre by (B, Y) yaws (radians) -> (B, Y, G, G) bool.

    :func:`lidarreg_ops.rotate_cells` of the set cells, with the yaws' cosines and sines in
    float32. Nearest-cell resampling of the set cells' centres (a cell lands on the cell its rotated
    centre falls in; what falls outside the map is dropped). ``centre``: optional (B, 2) whole
    cells added to every rotated cell's (row, column), a shift of the turned map.
    """
    psi = psi.float()
    return rotate_cells(smap > 0, torch.cos(psi), torch.sin(psi), centre)

class BEVSearchOutput(NamedTuple):
    """``(q, t, score)``: the searched pose and the best score of each pair."""

    q: Tensor
    """(B, 4) rotation (w, x, y, z): from the ground planes and the searched yaw, or (given tilt)
    the given rotation with its yaw corrected."""
    t: Tensor
    """(B, 3) translation, no gradient (given tilt: z = 0)."""
    score: Tensor
    """(B,) overlap of the best placement (structure cells)."""


class _Placement(NamedTuple):
    """The best levelled motion ``p_t = Rz(psi) p_s + (s, 0)`` of a correlation."""

    psi: Tensor  # (B,) yaw (radians)
    shift: Tensor  # (B, 2) metres
    best: Tensor  # (B,) overlap (cells)
    normalised: Tensor  # (B,) overlap / the smaller map's structure cells


class BEVPoseSearch(nn.Module):
    """Yaw and translation of a source cloud onto a target by structure-map correlation.

    Args:
        cell: grid cell (m); the translation is found to about a tenth of it.
        extent: half side of the maps (m); points farther out in x or y are not used.
        max_shift: the translation is searched in ``[-max_shift, max_shift]`` in x and y (m).
        yaw_range_deg: the yaw is searched within this many degrees of the given rotation's yaw
            (0: the given yaw is kept; 180 or more: every yaw of the circle, once).
        yaw_step_deg: spacing of the yaw candidates (degrees).
        min_height: vertical span that makes a cell structure (m), see :func:`bev_structure_map`.
        tilt: ``"ground"`` (level both scans by their ground planes) or ``"given"`` (keep the
            roll and pitch of the given rotation).
        far_shift: a second, far search over ``[-far_shift, far_shift]`` (m) for the pairs whose
            first search is unsure (0: none): every yaw of the circle on coarse maps
            (``far_cell``, ``far_extent``), then the fine maps around the coarse peak; it
            replaces the first result where it lays more of the structure onto itself.
        far_cell: cell of the far search's coarse maps (m), a whole number of ``cell`` (rounded, at
            least one); ``cell``: the maps themselves, correlated over every yaw and every far shift.
        far_extent: half side of the far search's coarse maps (m).
        retry_below: the far search runs for the pairs whose first search's overlap, divided
            by the smaller map's structure cells, is below this.
        retry_confidence: with a ``judge``, the far search also runs for the pairs whose first
            search's pose the judge scores below this (0: by the overlap alone). A street seen
            turned by 180 degrees can lay much of its structure onto itself; the judge sees
            the rival placement and scores it low.
        far_candidates: the far search refines the peaks of this many of the best coarse yaws
            (a street seen from far looks alike turned by 90 or 180 degrees on coarse maps).
        judge: how the far search chooses among its candidates and the first search's result:
            None, the placement that lays the most structure onto itself (overlap per structure
            cell of the smaller map); or a module that scores candidate source -> target poses,
            ``judge(src_xyz, src_mask, tgt_xyz, tgt_mask, transforms (B, K, 4, 4)) -> (B, K)``
            (e.g. :class:`lidarreg.layers.confidence.PoseConfidence`: the placement without a
            rival), and the best-scored is taken.
        pick: a module of the judge's signature that chooses among the candidates instead of the
            judge where the judge is unsure (its best candidate scores below ``pick_below``), e.g.
            :class:`lidarreg.layers.free_space.FreeSpaceCheck`; None: the judge chooses. Without a
            judge, the pick chooses among every pair's candidates.
        pick_below: with a judge and a pick, the pick chooses among the candidates of the pairs
            whose best candidate the judge scores below this (1: every pair; 0: none).
        far_free_candidates: the far search also refines the peaks of this many best coarse yaws
            of a second correlation, the overlap less ``far_free_weight`` times the source
            structure it lays where the target's sensor saw free space (:func:`seen_free_map`,
            on the levelled target): from far the right placement often lays less structure
            onto the target than a wrong one a street off, but little into its free space
            (0: none).
        far_free_weight: the weight of the free-space cells in that correlation.
        yaw_origin: with the whole circle, where its grid of yaws starts: ``"given"`` (the given
            rotation's yaw plus whole steps) or ``"zero"`` (whole steps from zero, so that the
            searched pose of a levelled pair does not depend on the given rotation at all).

    ``forward(src_xyz (B, N, 3), src_mask (B, N), tgt_xyz (B, M, 3), tgt_mask (B, M), q (B, 4))``
    returns a :class:`BEVSearchOutput` ``(q (B, 4), t (B, 3), score (B,))`` such that
    ``R(q) @ source + t ~ target``. With the ground tilt ``R = L_t^T Rz(psi) L_s`` and
    ``t = L_t^T (s_x, s_y, h_t - h_s)``, ``L`` the levelling rotations and ``h`` the ground
    heights (a constant); with the given tilt ``q = q_yaw * q_given`` with the searched yaw
    correction ``q_yaw`` (a constant), so the gradient reaches the given rotation.
    """

    def __init__(self, cell: float = 1.0, extent: float = 40.0, max_shift: float = 16.0,
                 yaw_range_deg: float = 180.0, yaw_step_deg: float = 1.5, min_height: float = 0.3,
                 tilt: str = "ground", far_shift: float = 0.0, far_cell: float = 2.0, far_extent: float = 60.0,
                 retry_below: float = 0.5, far_candidates: int = 6, judge: nn.Module | None = None,
                 retry_confidence: float = 0.0, pick: nn.Module | None = None, pick_below: float = 1.0,
                 yaw_origin: str = "given", far_free_candidates: int = 0, far_free_weight: float = 0.25) -> None:
        super().__init__()
        if int(far_free_candidates) < 0 or far_free_weight < 0:
            raise ValueError(f"BEVPoseSearch: far_free_candidates and far_free_weight must be non-negative, got "
                             f"far_free_candidates={far_free_candidates}, far_free_weight={far_free_weight}")
        self.far_free_candidates, self.far_free_weight = int(far_free_candidates), float(far_free_weight)
        if yaw_origin not in ("given", "zero"):
            raise ValueError(f"BEVPoseSearch: yaw_origin must be 'given' or 'zero', got {yaw_origin!r}")
        if yaw_origin == "zero" and yaw_range_deg < 180.0:
            raise ValueError(f"BEVPoseSearch: yaw_origin='zero' needs the whole circle (yaw_range_deg >= 180), "
                             f"got yaw_range_deg={yaw_range_deg}")
        self.yaw_origin = yaw_origin
        if not 0.0 <= pick_below <= 1.0:
            raise ValueError(f"BEVPoseSearch: pick_below must be in [0, 1], got {pick_below}")
        self.pick_below = float(pick_below)
        for name, m in (("judge", judge), ("pick", pick)):
            if m is not None and not callable(m):
                raise TypeError(f"BEVPoseSearch: {name} must be None or a module scoring poses, got {type(m).__name__}")
        self.judge = judge
        self.pick = pick
        if not 0.0 <= retry_confidence <= 1.0:
            raise ValueError(f"BEVPoseSearch: retry_confidence must be in [0, 1], got {retry_confidence}")
        if retry_confidence > 0 and judge is None:
            raise ValueError("BEVPoseSearch: retry_confidence needs a judge to score the first search's poses")
        self.retry_confidence = float(retry_confidence)
        if tilt not in ("ground", "given"):
            raise ValueError(f"BEVPoseSearch: tilt must be 'ground' or 'given', got {tilt!r}")
        self.tilt = tilt
        if cell <= 0 or extent <= 0 or max_shift < 0 or yaw_range_deg < 0 or yaw_step_deg <= 0:
            raise ValueError(f"BEVPoseSearch: cell, extent, yaw_step_deg must be positive and max_shift, "
                             f"yaw_range_deg non-negative, got cell={cell}, extent={extent}, "
                             f"max_shift={max_shift}, yaw_range_deg={yaw_range_deg}, yaw_step_deg={yaw_step_deg}")
        if far_shift < 0 or far_cell <= 0 or far_extent <= 0 or int(far_candidates) < 1:
            raise ValueError(f"BEVPoseSearch: far_shift must be non-negative, far_cell and far_extent positive, got "
                             f"far_shift={far_shift}, far_cell={far_cell}, far_extent={far_extent}, far_candidates={far_candidates}")
        self.cell, self.extent, self.min_height = float(cell), float(extent), float(min_height)
        self.shift_cells = int(math.ceil(max_shift / cell))
        self.full_circle = yaw_range_deg >= 180.0
        self.far_pool = max(int(round(far_cell / cell)), 1)  # fine cells per coarse cell
        self.far_cell = self.far_pool * self.cell
        self.retry_below, self.far_candidates = float(retry_below), int(far_candidates)
        self.far_shift_cells = int(math.ceil(far_shift / self.far_cell)) if far_shift > max_shift else 0
        # the far maps reach ``far_extent``: that many whole cells around the first search's maps
        self.far_margin = max(int(math.ceil((far_extent - extent) / cell)), 0) if self.far_shift_cells else 0
        self.far_extent = self.extent + self.far_margin * self.cell
        n_full = max(int(math.ceil(360.0 / yaw_step_deg - 1e-9)), 1)  # every yaw once, [-180, 180) in equal steps
        circle = (torch.arange(n_full, dtype=torch.float64) * (2 * math.pi / n_full) - math.pi).float()
        if self.full_circle:
            offsets = circle
        else:
            n = int(math.floor(yaw_range_deg / yaw_step_deg + 1e-9))
            offsets = torch.arange(-n, n + 1, dtype=torch.float32) * math.radians(yaw_step_deg)
        self.register_buffer("yaw_offsets", offsets, persistent=False)
        self.register_buffer("far_yaw_offsets", circle, persistent=False)
        # the far search's fine stage: two coarse yaw steps and cells around the coarse peak
        fine = torch.arange(-2, 3, dtype=torch.float32) * (2 * math.pi / n_full)
        self.register_buffer("fine_yaw_offsets", fine, persistent=False)

    def extra_repr(self) -> str:
        far = (f", far_shift={self.far_shift_cells * self.far_cell}, far_cell={self.far_cell}, "
               f"far_extent={self.far_extent}, retry_below={self.retry_below}, far_candidates={self.far_candidates}"
               + (f", far_free_candidates={self.far_free_candidates}, far_free_weight={self.far_free_weight}"
                  if self.far_free_candidates else "")
               if self.far_shift_cells else "")
        return (f"cell={self.cell}, extent={self.extent}, max_shift={self.shift_cells * self.cell}, "
                f"yaw_candidates={self.yaw_offsets.numel()}, yaw_origin={self.yaw_origin}, min_height={self.min_height}, "
                f"tilt={self.tilt}{far}")

    def _correlate(self, smap: Tensor, tmap: Tensor, yaw: Tensor, offsets: Tensor, *, cell: float, shift_cells: int,
                   circular: bool, centre: Tensor | None = None, top: int | None = None,
                   free: Tensor | None = None) -> _Placement:
        """The best levelled motions of (B, G, G) structure maps of ``cell``-sized cells: yaws
        ``yaw + offsets``, shifts within ``shift_cells`` cells of ``centre`` ((B, 2) whole cells,
        None: zero): the best placement, (B,) fields. ``top``: the best placement of each of the
        ``top`` best yaws (at least three steps apart), (B, top) fields. ``free`` ((B, G, G) bool, the target's seen free
        cells): the placements are ranked by the overlap less ``far_free_weight`` times the
        source cells laid on them (``best`` and ``normalised`` stay the overlap's)."""
        B, G = smap.shape[0], smap.shape[-1]
        c, S = cell, shift_cells
        psi = yaw[:, None] + offsets[None]  # (B, Y)
        Y = psi.shape[1]
        # count, for every yaw and shift, the rotated source cells that land on target structure
        # (exact integer counts: the sparse kernel visits the ~10 % set cells only)
        moved = rotate_structure_map(smap, psi, centre)
        overlap = shift_overlap(tmap > 0, moved, S).float()  # (B, Y, 2S+1, 2S+1)
        score = overlap if free is None else overlap - self.far_free_weight * shift_overlap(free, moved, S).float()
        per_yaw, arg = score.flatten(2).max(2)  # (B, Y)
        if top is None or top == 1:
            best, yi = per_yaw.max(1)
            yi = yi[:, None]
        else:  # the best yaws, each suppressing its neighbours (within two steps, circularly)
            ranked = per_yaw.clone()
            picks = []
            near = torch.arange(-2, 3, device=score.device)
            for _ in range(min(top, Y)):
                yk = ranked.argmax(1)
                picks.append(yk)
                ranked.scatter_(1, (yk[:, None] + near[None]) % Y, -1.0)
            yi = torch.stack(picks, 1)  # (B, K)
        K = yi.shape[1]
        b = torch.arange(B, device=score.device)[:, None].expand(B, K)
        rem = arg.gather(1, yi)
        si, sj = rem // (2 * S + 1), rem % (2 * S + 1)
        bf, yf, sif, sjf = b.reshape(-1), yi.reshape(-1), si.reshape(-1), sj.reshape(-1)
        sub = score[bf, yf]  # (B K, 2S + 1, 2S + 1)
        di = _parabolic(sub, sif, sjf, 1).view(B, K)
        dj = _parabolic(sub, sif, sjf, 2).view(B, K)
        dy = _parabolic(score[bf, :, sif, sjf][:, :, None], yf, torch.zeros_like(yf), 1,
                        circular=circular).view(B, K)  # yaw, in steps
        off = torch.zeros(B, 2, device=score.device, dtype=torch.long) if centre is None else centre
        shift = torch.stack([(si - S + off[:, :1]).float() + di, (sj - S + off[:, 1:]).float() + dj], -1) * c
        step = offsets[1] - offsets[0] if Y > 1 else offsets.new_zeros(())
        best = overlap[bf, yf, sif, sjf].view(B, K)
        smaller = torch.minimum(smap.flatten(1).sum(1), tmap.flatten(1).sum(1)).clamp_min(1.0)[:, None]
        out = _Placement(yaw[:, None] + offsets[yi] + dy * step, shift, best, best / smaller)
        return out if top is not None else _Placement(*(v[:, 0] for v in out))

    def _far(self, smap: Tensor, tmap: Tensor, yaw: Tensor, free: Tensor | None = None) -> _Placement:
        """The far search on (B, G, G) fine maps over ``[-far_extent, far_extent)``: the whole
        circle on the coarse maps (``far_cell``, max-pooled), then the fine maps around each of
        the best coarse yaws' peaks: the fine placement of each, (B, K) fields. ``free`` ((B, G, G)
        bool, the target's seen free cells, with ``far_free_candidates``): the peaks of the
        best yaws of the correlation that counts them against a placement follow."""
        f = self.far_pool
        coarse_s = torch.nn.functional.max_pool2d(smap[:, None], f)[:, 0]
        coarse_t = torch.nn.functional.max_pool2d(tmap[:, None], f)[:, 0]
        K = self.far_candidates
        coarse = self._correlate(coarse_s, coarse_t, yaw, self.far_yaw_offsets, cell=self.cell * f,
                                 shift_cells=self.far_shift_cells, circular=True, top=K)  # (B, K)
        if free is not None and self.far_free_candidates:  # a coarse cell is free where all its cells are
            coarse_free = -torch.nn.functional.max_pool2d(-free[:, None].float(), f)[:, 0] > 0
            more = self._correlate(coarse_s, coarse_t, yaw, self.far_yaw_offsets, cell=self.cell * f,
                                   shift_cells=self.far_shift_cells, circular=True, top=self.far_free_candidates,
                                   free=coarse_free)
            coarse = _Placement(*(torch.cat([a, b], 1) for a, b in zip(coarse, more)))
        B = smap.shape[0]
        K = coarse.psi.shape[1]
        rep = lambda x: x.repeat_interleave(K, 0)  # noqa: E731
        centre = torch.round(coarse.shift.reshape(B * K, 2) / self.cell).long()
        fine = self._correlate(rep(smap), rep(tmap), coarse.psi.reshape(-1), self.fine_yaw_offsets, cell=self.cell,
                               shift_cells=f + 1, circular=False, centre=centre)
        return _Placement(*(v.view(B, K, *v.shape[1:]) for v in fine))

    @torch.no_grad()
    def _search(self, src_xyz: Tensor, src_mask: Tensor, tgt_xyz: Tensor, tgt_mask: Tensor,
                R: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(yaw correction (B,), rotation (B, 3, 3), translation (B, 3), score (B,), levelled (B,) bool)."""
        B = src_xyz.shape[0]
        # the source's structure cells, levelled (by its ground, or by the given roll / pitch), as 2-D centres
        R = R.float()
        yaw = torch.atan2(R[:, 1, 0], R[:, 0, 0])
        tilt = _rot_z(-yaw) @ R  # R = Rz(yaw) @ tilt
        src_level, tgt_level = tilt, torch.eye(3, device=R.device).expand_as(R)
        levelled = torch.zeros(B, dtype=torch.bool, device=R.device)
        height = torch.zeros(B, device=R.device)
        if self.tilt == "ground":
            gs, gt = _for_both(ground_plane, src_xyz, src_mask, tgt_xyz, tgt_mask)
            levelled = gs.valid & gt.valid
            src_level = torch.where(levelled[:, None, None], level_rotation(gs.normal), src_level)
            tgt_level = torch.where(levelled[:, None, None], level_rotation(gt.normal), tgt_level)
            height = torch.where(levelled, gt.height - gs.height, height)
        src = src_xyz.detach().float() @ src_level.transpose(1, 2)
        tgt = tgt_xyz.detach().float() @ tgt_level.transpose(1, 2)
        # the maps once, over the far search's extent where there is one (the first search's is its centre)
        extent = self.extent + self.far_margin * self.cell
        smap, tmap = _for_both(partial(bev_structure_map, cell=self.cell, extent=extent, min_height=self.min_height),
                               src, src_mask, tgt, tgt_mask)
        m = self.far_margin
        inner = (slice(None), slice(m, smap.shape[1] - m), slice(m, smap.shape[2] - m))
        grid = torch.zeros_like(yaw) if self.yaw_origin == "zero" else yaw  # where the yaw candidates start
        found = self._correlate(smap[inner], tmap[inner], grid, self.yaw_offsets, cell=self.cell,
                                shift_cells=self.shift_cells, circular=self.full_circle)
        psi, shift, best = found.psi, found.shift, found.best
        if self.far_shift_cells:

            def poses(idx: Tensor, psi: Tensor, shift: Tensor) -> Tensor:
                """The (n, K, 4, 4) source -> target poses of (n, K) placements of the pairs ``idx`` (n,)."""
                n, K = psi.shape
                rep = lambda x: x[idx].repeat_interleave(K, 0)  # noqa: E731
                T = _transform(*_levelled_pose(psi.reshape(-1), shift.reshape(-1, 2), rep(src_level), rep(tgt_level),
                                               rep(height)))
                return T.view(n, K, 4, 4)

            def judged(idx: Tensor, T: Tensor, judge: nn.Module) -> Tensor:
                """A judge's (n, K) scores of the (n, K, 4, 4) poses ``T`` of the pairs ``idx`` (n,)."""
                return judge(src_xyz[idx].float(), src_mask[idx], tgt_xyz[idx].float(), tgt_mask[idx], T)

            unsure = found.normalised < self.retry_below
            if self.retry_confidence > 0 and not bool(unsure.all()):
                sure = (~unsure).nonzero().squeeze(1)
                first = poses(sure, psi[sure, None], shift[sure, None])
                unsure[sure] = judged(sure, first, self.judge)[:, 0] < self.retry_confidence
            unsure = unsure.nonzero().squeeze(1)
            if unsure.numel():
                free = None
                if self.far_free_candidates:  # the target's seen free space, on the far maps' grid
                    free = seen_free_map(tgt[unsure], tgt_mask[unsure], cell=self.cell,
                                         extent=extent) & ~(tmap[unsure] > 0)
                far = self._far(smap[unsure], tmap[unsure], grid[unsure], free)  # (U, K)
                # the candidates: the first search's placement, then the far search's
                cand = _Placement(*(torch.cat([a[unsure, None], b], 1) for a, b in zip(found, far)))  # (U, K + 1)
                if self.judge is None and self.pick is None:  # the most structure laid onto itself (the first on a tie)
                    pick = cand.normalised.argmax(1)
                else:
                    T = poses(unsure, cand.psi, cand.shift)  # (U, K + 1, 4, 4), for the judge and the pick
                    scores = judged(unsure, T, self.judge if self.judge is not None else self.pick)
                    pick = scores.argmax(1)
                    if self.pick is not None and self.judge is not None:  # the pick where the judge is unsure
                        doubt = (scores.max(1).values < self.pick_below).nonzero().squeeze(1)
                        if doubt.numel():
                            pick[doubt] = judged(unsure[doubt], T[doubt], self.pick).argmax(1)
                u = torch.arange(unsure.numel(), device=pick.device)
                psi, shift, best = psi.clone(), shift.clone(), best.clone()
                psi[unsure], shift[unsure], best[unsure] = cand.psi[u, pick], cand.shift[u, pick], cand.best[u, pick]
        rot, t = _levelled_pose(psi, shift, src_level, tgt_level, height)
        return psi - yaw, rot, t, best, levelled

    def forward(self, src_xyz: Tensor, src_mask: Tensor, tgt_xyz: Tensor, tgt_mask: Tensor,
                q: Tensor) -> BEVSearchOutput:
        """See the class docstring."""
        check_cloud_pair(src_xyz, src_mask, tgt_xyz, tgt_mask)
        if q.shape != (src_xyz.shape[0], 4) or tgt_xyz.shape[0] != src_xyz.shape[0]:
            raise ValueError(f"q must be (B, 4) with B = {src_xyz.shape[0]} and the clouds one batch, got q "
                             f"{tuple(q.shape)}, source {tuple(src_xyz.shape)}, target {tuple(tgt_xyz.shape)}")
        dyaw, rot, t, score, levelled = self._search(src_xyz, src_mask, tgt_xyz, tgt_mask, quat_to_matrix(q.detach()))
        half = 0.5 * dyaw.to(q.dtype)
        q_yaw = torch.stack([torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)], -1)
        q_out = quat_mul(q_yaw, q)
        if bool(levelled.any()):
            q_ground = matrix_to_quat(rot.to(q.dtype))
            q_ground = q_ground * torch.where((q_ground * q_out).sum(-1, keepdim=True) < 0, -1.0, 1.0)  # q's hemisphere
            q_out = torch.where(levelled[:, None], q_ground, q_out)
        return BEVSearchOutput(q_out, t.to(q.dtype), score)


def _for_both(fn, src: Tensor, src_mask: Tensor, tgt: Tensor, tgt_mask: Tensor):
    """``(fn(src, src_mask), fn(tgt, tgt_mask))`` of a per-cloud batch function, as one call on
    both batches when their shapes agree (the same results, half the operations). ``fn``
    returns a tensor or a named tuple of tensors, batch first."""
    if src.shape != tgt.shape:
        return fn(src, src_mask), fn(tgt, tgt_mask)
    out = fn(_joined(src, tgt), _joined(src_mask, tgt_mask))
    B = src.shape[0]
    if isinstance(out, tuple):
        return type(out)(*(v[:B] for v in out)), type(out)(*(v[B:] for v in out))
    return out[:B], out[B:]


def _joined(a: Tensor, b: Tensor) -> Tensor:
    """``torch.cat([a, b])`` of two batches of one shape; a view, without a copy, where ``b``
    follows ``a`` in memory (the halves of one padded batch, as ``pad_clouds`` gives them)."""
    if (a.is_contiguous() and b.is_contiguous() and a.dtype == b.dtype and a.device == b.device
            and a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr()
            and b.storage_offset() == a.storage_offset() + a.numel()):
        return a.as_strided((a.shape[0] + b.shape[0], *a.shape[1:]), a.stride())
    return torch.cat([a, b])


def _levelled_pose(psi: Tensor, shift: Tensor, src_level: Tensor, tgt_level: Tensor,
                   height: Tensor) -> tuple[Tensor, Tensor]:
    """The source -> target pose of a levelled placement: yaws (B,), shifts (B, 2), levelling
    rotations (B, 3, 3) of both scans, ground height differences (B,) -> rotations (B, 3, 3)
    and translations (B, 3) (the target's levelling undone after the levelled motion)."""
    t = torch.cat([shift, height[:, None]], -1)
    rot = tgt_level.transpose(1, 2) @ _rot_z(psi) @ src_level
    return rot, (tgt_level.transpose(1, 2) @ t[..., None])[..., 0]


def _transform(rot: Tensor, t: Tensor) -> Tensor:
    """(B, 4, 4) rigid transforms of (B, 3, 3) rotations and (B, 3) translations."""
    T = torch.zeros(rot.shape[0], 4, 4, dtype=rot.dtype, device=rot.device)
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = rot, t, 1.0
    return T


def _rot_z(yaw: Tensor) -> Tensor:
    """(B, 3, 3) rotations about z by (B,) angles (radians)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    R = torch.zeros(yaw.shape[0], 3, 3, dtype=yaw.dtype, device=yaw.device)
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _parabolic(score: Tensor, si: Tensor, sj: Tensor, dim: int, circular: bool = False) -> Tensor:
    """Sub-cell offset (in [-0.5, 0.5]) of the peak at (si, sj) of (B, n1, n2) scores along dim 1 or 2
    (``circular``: the first and the last entry of that dimension are neighbours)."""
    n = score.shape[dim]
    b = torch.arange(score.shape[0], device=score.device)
    centre = si if dim == 1 else sj
    if circular:
        lo, hi = (centre - 1) % n, (centre + 1) % n
    else:
        lo, hi = (centre - 1).clamp(0, n - 1), (centre + 1).clamp(0, n - 1)
    if dim == 1:
        f0, fm, fp = score[b, si, sj], score[b, lo, sj], score[b, hi, sj]
    else:
        f0, fm, fp = score[b, si, sj], score[b, si, lo], score[b, si, hi]
    den = fm - 2 * f0 + fp
    off = torch.where(den < 0, 0.5 * (fm - fp) / den.where(den < 0, torch.ones_like(den)), torch.zeros_like(den))
    edge = torch.zeros_like(centre, dtype=torch.bool) if circular and n > 2 else (centre == 0) | (centre == n - 1)
    return off.clamp(-0.5, 0.5).masked_fill(edge, 0.0)

