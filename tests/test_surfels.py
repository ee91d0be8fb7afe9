"""Planes of level points fitted to the dense image (``lidarreg.layers.surfels.block_planes``)
and the refiner that projects its matches onto them (``PWCPoseRefiner(planes="input")``)."""

from __future__ import annotations

import math

import pytest
import torch

import lidarreg
from lidarreg.geometry import se3_from_qt, se3_inverse, transform_points
from lidarreg.layers.pyramid import PyramidLevel
from lidarreg.layers.refinement import PWCPoseRefiner
from lidarreg.layers.surfels import block_planes
from lidarreg.sensors import Sensor

H, W = 32, 256
SENSOR = Sensor(H, W, 2.0, -24.8, 120.0, rows="elevation", name="test32")


def box_points(n: int, seed: int) -> torch.Tensor:
    """(n, 3) random points on the floor (z = -1.7) and the walls (x = +-14, y = +-9) of a box."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 3, generator=g, dtype=torch.float64)
    face = torch.randint(0, 5, (n,), generator=g)
    x = -14 + 28 * u[:, 0]
    y = -9 + 18 * u[:, 1]
    z = -1.7 + 5 * u[:, 2]
    pts = torch.stack([x, y, torch.full_like(x, -1.7)], -1)
    walls = [torch.stack([torch.full_like(x, 14.0), y, z], -1), torch.stack([torch.full_like(x, -14.0), y, z], -1),
             torch.stack([x, torch.full_like(x, 9.0), z], -1), torch.stack([x, torch.full_like(x, -9.0), z], -1)]
    for i, wall in enumerate(walls):
        pts = torch.where((face == i + 1)[:, None], wall, pts)
    return pts


def project(cloud: torch.Tensor):
    img = lidarreg.RangeProjection(SENSOR)([cloud])
    return img.xyz.double(), img.mask, img.row_elevation.double()


def level(xyz, mask, row_elev, step, channels, seed):
    sh, sw = step
    x, m = xyz[:, ::sh, ::sw], mask[:, ::sh, ::sw]
    f = torch.randn(*x.shape[:3], channels, generator=torch.Generator().manual_seed(seed), dtype=x.dtype)
    return PyramidLevel(x, f * m[..., None], m, row_elev[:, ::sh])


def test_block_planes_of_a_box_are_its_faces():
    """Every level point of the floor or a wall gets that face's normal and a planarity near 1."""
    xyz, mask, elev = project(box_points(200_000, 0))
    lv = level(xyz, mask, elev, (4, 8), 4, 1)
    normal, planarity = block_planes(xyz, mask, lv.xyz, lv.mask, radius=1.0)
    p = lv.xyz[lv.mask]
    n = normal[lv.mask].abs()
    floor = (p[:, 2] + 1.7).abs() < 1e-3
    xwall = ((p[:, 0].abs() - 14).abs() < 1e-3) & ~floor
    ywall = ((p[:, 1].abs() - 9).abs() < 1e-3) & ~floor & ~xwall
    assert int(floor.sum()) > 50 and int(xwall.sum()) > 20 and int(ywall.sum()) > 20
    has = planarity[lv.mask] > 0  # a window on one ring has no plane (min_rows)
    inner = floor & (p[:, 0].abs() < 12.5) & (p[:, 1].abs() < 7.5)
    assert float(has[inner].double().mean()) > 0.9
    assert float(n[inner & has][:, 2].min()) > 0.999
    assert float(n[xwall & has & (p[:, 1].abs() < 7.5) & (p[:, 2] > -0.6)][:, 0].min()) > 0.999
    assert float(n[ywall & has & (p[:, 0].abs() < 12.5) & (p[:, 2] > -0.6)][:, 1].min()) > 0.999
    assert float(planarity[lv.mask][inner & has].min()) > 0.9
    assert float(normal[~lv.mask].abs().max()) == 0.0 and float(planarity[~lv.mask].abs().max()) == 0.0


@pytest.mark.parametrize("nan", [False, True])
def test_block_planes_ignore_invalid_image_pixels(nan):
    xyz, mask, elev = project(box_points(100_000, 2))
    lv = level(xyz, mask, elev, (4, 8), 4, 1)
    ref = block_planes(xyz, mask, lv.xyz, lv.mask, radius=1.0)
    junk = xyz.clone()
    junk[~mask] = torch.randn(int((~mask).sum()), 3, dtype=torch.float64) * 5
    if nan:
        junk[~mask] = float("nan")
    out = block_planes(junk, mask, lv.xyz, lv.mask, radius=1.0)
    assert bool((~mask).any())
    torch.testing.assert_close(out[0], ref[0], rtol=0, atol=0)
    torch.testing.assert_close(out[1], ref[1], rtol=0, atol=0)


def test_block_planes_radius_and_bad_input():
    xyz, mask, elev = project(box_points(50_000, 3))
    lv = level(xyz, mask, elev, (4, 8), 4, 1)
    normal, planarity = block_planes(xyz, mask, lv.xyz, lv.mask, radius=1e-4)  # no neighbour but itself
    assert float(planarity.abs().max()) == 0.0
    with pytest.raises(ValueError, match="radius"):
        block_planes(xyz, mask, lv.xyz, lv.mask, radius=0.0)
    with pytest.raises(ValueError, match="image_mask"):
        block_planes(xyz, mask[..., :-1], lv.xyz, lv.mask, radius=1.0)
    with pytest.raises(ValueError, match="larger"):
        block_planes(lv.xyz, lv.mask, xyz, mask, radius=1.0)


def _refine(planes: str, solver: str, robust, start_m: float, start_deg: float):
    """A small untrained refiner on two independent samplings of the box: (error m, error deg) of
    levels 2, 1, 0 started ``start_m`` / ``start_deg`` off the true pose."""
    yaw = math.radians(3.0)
    q = torch.tensor([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)], dtype=torch.float64)
    t = torch.tensor([0.8, -0.4, 0.02], dtype=torch.float64)
    T = se3_from_qt(q, t)
    tgt_cloud = box_points(120_000, 10)
    src_cloud = transform_points(se3_inverse(T), box_points(120_000, 11)[None])[0]
    xs, ms, es = project(src_cloud)
    xt, mt, et = project(tgt_cloud)
    steps = [(2, 2), (4, 4), (4, 8)]
    ch = (6, 8, 10, 12)
    src = [level(xs, ms, es, s, ch[i], i) for i, s in enumerate(steps)]
    tgt = [level(xt, mt, et, s, ch[i], 10 + i) for i, s in enumerate(steps)]
    x3, m3 = xs[:, ::8, ::16], ms[:, ::8, ::16]
    coarse = PyramidLevel(x3, torch.randn(*x3.shape[:3], 12, dtype=torch.float64) * m3[..., None], m3)
    torch.manual_seed(0)
    kw = dict(match_radius=(0.5, 1.0, 2.0), match_tangent=0.05) if planes == "input" else {}
    refiner = PWCPoseRefiner(ch, windows_target=(5, 11), cost_mlp1=(16, 8), cost_mlp2=(12, 8), upconv_window=(3, 5),
                             upconv_mlp=(16, 8), upconv_mlp2=(8,), embedding_mlp=(16, 8), head_mlp=(12, 8),
                             residual="procrustes", solver=solver, robust_scale=robust, planes=planes,
                             **kw).double()
    c, s = math.cos(math.radians(start_deg)), math.sin(math.radians(start_deg))
    D = torch.eye(4, dtype=torch.float64)
    D[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    D[:3, 3] = torch.tensor([0.8, 0.6, 0.0], dtype=torch.float64) * start_m
    from lidarreg.geometry import rre_deg, rte, se3_to_qt

    q0, t0 = se3_to_qt(D @ T)
    with torch.no_grad():
        poses, _ = refiner(src, tgt, coarse, q0[None], t0[None], target_image=(xt, mt) if planes == "input" else None)
    out = []
    for lv in (2, 1, 0):
        X = se3_from_qt(*poses[lv])
        out.append((float(rte(X[:, :3, 3], T[None, :3, 3])), float(rre_deg(X[:, :3, :3], T[None, :3, :3]))))
    return out


def test_point_to_plane_steps_on_input_planes_correct_a_start():
    """Untrained, on two independent samplings of the same box started 0.3 m / 1 degree off: the
    point-to-plane steps on the dense target's planes end within 1 cm / 0.03 degrees; the point
    matches of the level's own neighbours (Kabsch) stay much farther."""
    planes = _refine("input", "point_to_plane", (0.15, 0.3, 0.6), 0.3, 1.0)
    assert planes[-1][0] < 0.01 and planes[-1][1] < 0.03, planes
    points = _refine("neighbours", "kabsch", None, 0.3, 1.0)
    assert points[-1][0] > 3 * planes[-1][0], (points, planes)


def test_refiner_planes_need_the_target_image_and_a_procrustes_residual():
    with pytest.raises(ValueError, match="planes"):
        PWCPoseRefiner(planes="dense")
    with pytest.raises(ValueError, match="residual='procrustes'"):
        PWCPoseRefiner(planes="input")
    with pytest.raises(ValueError, match="solver"):
        PWCPoseRefiner(residual="procrustes", solver="icp")
    with pytest.raises(ValueError, match="target_image"):
        xyz, mask, elev = project(box_points(20_000, 4))
        lv = [level(xyz, mask, elev, s, c, 0) for s, c in zip([(2, 2), (4, 4), (4, 8)], (6, 8, 10))]
        coarse = PyramidLevel(xyz[:, ::8, ::16], torch.zeros(1, 4, 16, 12, dtype=torch.float64), mask[:, ::8, ::16])
        ref = PWCPoseRefiner((6, 8, 10, 12), residual="procrustes", planes="input").double()
        ref(lv, lv, coarse, torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64))


def _rings_on_a_floor(noise: float):
    """(1, 8, 512, 3) image of rings on the floor z = -1.7, 8, 10, ... 22 m out, the points moved
    along their rays by Gaussian range noise of ``noise`` metres; its (4, 8) level."""
    g = torch.Generator().manual_seed(5)
    az = torch.arange(512, dtype=torch.float64) * (2 * math.pi / 512)
    rng = 8.0 + 2.0 * torch.arange(8, dtype=torch.float64)
    xyz = torch.stack([rng[:, None] * az.cos(), rng[:, None] * az.sin(), torch.full((8, 512), -1.7, dtype=torch.float64)], -1)
    ray = xyz / xyz.norm(dim=-1, keepdim=True)
    xyz = (xyz + ray * noise * torch.randn(8, 512, 1, generator=g, dtype=torch.float64))[None]
    mask = torch.ones(1, 8, 512, dtype=torch.bool)
    return xyz, mask, xyz[:, ::4, ::8].contiguous(), mask[:, ::4, ::8].contiguous()


def test_block_planes_of_one_ring_are_no_planes():
    """A window whose points lie on one ring gives no plane: the range noise spreads the ring
    along the laser's rays, and the 'plane' of the ring and its rays is tilted by the rays'
    depression angle (12 degrees at 8 m). Over two rings the floor's normal comes out."""
    xyz, mask, lxyz, lmask = _rings_on_a_floor(0.03)
    n1, p1 = block_planes(xyz, mask, lxyz, lmask, radius=0.5, min_rows=1)
    tilt = torch.rad2deg(torch.acos(n1[..., 2].abs().clamp(max=1)))
    assert float(p1.min()) > 0.5 and float(tilt[0, 0].median()) > 8.0
    n2, p2 = block_planes(xyz, mask, lxyz, lmask, radius=0.5)  # default min_rows=2
    assert float(p2.abs().max()) == 0.0 and float(n2.abs().max()) == 0.0
    n3, p3 = block_planes(xyz, mask, lxyz, lmask, radius=3.0)
    tilt3 = torch.rad2deg(torch.acos(n3[..., 2].abs().clamp(max=1)))
    assert float(p3.min()) > 0.9 and float(tilt3.max()) < 1.5
    with pytest.raises(ValueError, match="min_rows"):
        block_planes(xyz, mask, lxyz, lmask, radius=0.5, min_rows=0)
