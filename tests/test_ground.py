"""lidarreg.layers.ground: the ground plane of a scan and the rotation that levels it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lidarreg import ground_plane, level_rotation


def _scene(seed: int, normal: np.ndarray, height: float, clutter: int = 40) -> torch.Tensor:
    """(N, 3) points: a bumpy ground plane {n . p = height} seen from the origin, with boxes on it."""
    rng = np.random.default_rng(seed)
    n = normal / np.linalg.norm(normal)
    xy = rng.uniform(-30, 30, (30000, 2))
    z = (height - n[0] * xy[:, 0] - n[1] * xy[:, 1]) / n[2] + rng.normal(0, 0.02, len(xy))
    pts = [np.c_[xy, z]]
    for _ in range(clutter):  # boxes standing on the ground: walls up to 6 m
        c = rng.uniform(-25, 25, 2)
        u = rng.uniform(-1.5, 1.5, (400, 2))
        base = (height - n[0] * (c[0] + u[:, 0]) - n[1] * (c[1] + u[:, 1])) / n[2]
        pts.append(np.c_[c + u, base + rng.uniform(0.0, 6.0, 400)])
    pts.append(rng.normal(0, 0.3, (200, 3)) + [0.0, 0.0, height - 0.8])  # a few returns below the road
    return torch.from_numpy(np.concatenate(pts)).float()


def _angle(a: torch.Tensor, b: torch.Tensor) -> float:
    return math.degrees(math.acos(min(float((a / a.norm()) @ (b / b.norm())), 1.0)))


@pytest.mark.parametrize("normal,height", [((0.0, 0.0, 1.0), -1.73), ((0.03, -0.02, 1.0), -1.9), ((-0.06, 0.01, 1.0), -1.2)])
def test_the_plane_is_found_under_clutter(normal, height):
    pts = _scene(1, np.array(normal), height)
    g = ground_plane(pts[None], torch.ones(1, pts.shape[0], dtype=torch.bool))
    assert bool(g.valid[0])
    assert _angle(g.normal[0], torch.tensor(normal)) < 0.05
    assert abs(float(g.height[0]) - height / np.linalg.norm(normal)) < 0.02
    assert g.normal[0, 2] > 0 and torch.allclose(g.normal.norm(dim=-1), torch.ones(1))


def test_masked_points_change_nothing_and_a_batch_is_its_scans():
    a, b = _scene(2, np.array([0.02, 0.0, 1.0]), -1.7), _scene(3, np.array([0.0, 0.04, 1.0]), -1.5)
    n = min(len(a), len(b))
    both = torch.stack([a[:n], b[:n]])
    mask = torch.ones(2, n, dtype=torch.bool)
    g = ground_plane(both, mask)
    for i in range(2):
        gi = ground_plane(both[i:i + 1], mask[i:i + 1])
        assert torch.allclose(g.normal[i], gi.normal[0], atol=1e-6) and torch.allclose(g.height[i], gi.height[0], atol=1e-6)
    junk = torch.cat([both, torch.tensor([[[3.0, 3.0, -9.0], [float("nan"), 0.0, 0.0]]] * 2)], 1)
    jmask = torch.cat([mask, torch.zeros(2, 2, dtype=torch.bool)], 1)
    gj = ground_plane(junk, jmask)
    assert torch.equal(gj.normal, g.normal) and torch.equal(gj.height, g.height)


def test_no_ground_within_range_is_not_valid():
    pts = _scene(4, np.array([0.0, 0.0, 1.0]), -1.7)
    far = pts[pts[:, :2].norm(dim=1) > 25.0]
    g = ground_plane(far[None], torch.ones(1, far.shape[0], dtype=torch.bool))
    assert not bool(g.valid[0]) and torch.equal(g.normal[0], torch.tensor([0.0, 0.0, 1.0])) and g.height[0] == 0


def test_level_rotation_turns_the_normal_up():
    n = torch.tensor([[0.0, 0.0, 1.0], [0.05, -0.03, 1.0], [-0.3, 0.2, 0.9]])
    n = n / n.norm(dim=-1, keepdim=True)
    L = level_rotation(n)
    assert torch.allclose(L @ n[..., None], torch.tensor([0.0, 0.0, 1.0]).expand(3, 3)[..., None], atol=1e-6)
    assert torch.allclose(L @ L.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-6)
    assert torch.allclose(torch.linalg.det(L), torch.ones(3), atol=1e-6)
    assert torch.allclose(L[0], torch.eye(3))
    # the smallest rotation: no turn about the vertical (its axis is horizontal)
    axis = torch.stack([L[:, 2, 1] - L[:, 1, 2], L[:, 0, 2] - L[:, 2, 0], L[:, 1, 0] - L[:, 0, 1]], -1)
    assert torch.allclose(axis[:, 2], torch.zeros(3), atol=1e-6)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="xyz"):
        ground_plane(torch.zeros(1, 10, 2), torch.ones(1, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="r_min"):
        ground_plane(torch.zeros(1, 10, 3), torch.ones(1, 10, dtype=torch.bool), r_min=30.0)
    with pytest.raises(ValueError, match="normal"):
        level_rotation(torch.zeros(3))
