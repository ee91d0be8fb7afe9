"""recipes: every registered model trains on a small sensor, real-pair forward, checkpoints, compile."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

import lidarreg
import recipes
from lidarreg.geometry import se3_from_qt, transform_points

from .conftest import kitti_scan

SMALL = lidarreg.Sensor(16, 256, 15.0, -15.0, 60.0, name="small")


def synthetic_scene(n: int = 12_000, seed: int = 0) -> torch.Tensor:
    """(n, 3) points on a ground plane, two facades and a few boxes around the origin."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    k = n // 4
    r = 3 + 37 * torch.rand(k, generator=g)
    a = 2 * math.pi * torch.rand(k, generator=g)
    parts.append(torch.stack([r * torch.cos(a), r * torch.sin(a), torch.full_like(r, -1.7)], 1))
    for side in (-1.0, 1.0):
        x = -30 + 60 * torch.rand(k, generator=g)
        z = -1.7 + 8 * torch.rand(k, generator=g)
        parts.append(torch.stack([x, torch.full_like(x, 9.0 * side), z], 1))
    c = torch.tensor([[12.0, 3.0], [-8.0, -4.0], [20.0, -5.0]])
    idx = torch.randint(0, 3, (k,), generator=g)
    box = c[idx] + 2 * (torch.rand(k, 2, generator=g) - 0.5)
    parts.append(torch.cat([box, (-1.7 + 1.5 * torch.rand(k, 1, generator=g))], 1))
    return torch.cat(parts)


def synthetic_pair(seed: int = 0, yaw_deg: float = 5.0, shift: float = 1.0):
    """(source, target, T) with target = T(source) + noise: T maps source into target."""
    src = synthetic_scene(seed=seed)
    half = math.radians(yaw_deg) / 2
    q = torch.tensor([[math.cos(half), 0.0, 0.0, math.sin(half)]])
    t = torch.tensor([[shift, 0.2, 0.0]])
    T = se3_from_qt(q, t)[0]
    tgt = transform_points(T, src) + 0.01 * torch.randn(src.shape, generator=torch.Generator().manual_seed(seed + 1))
    return src, tgt, T


def small(name: str, **extra):
    return recipes.create_model(name, sensor=SMALL, rows="elevation", **extra)


# ------------------------------------------------------------------- registry
def test_required_models_are_registered():
    names = set(recipes.list_models())
    for required in ("regformer_kitti", "regformer_pp_kitti", "regformer_nuscenes", "regformer_pp_nuscenes",
                     "regformer_pp_argoverse"):
        assert required in names
    assert recipes.get_config("regformer_pp_nuscenes").sensor_model.height == 32
    assert recipes.get_config("regformer_kitti").feature_ot is False
    # every ablation of Tables 9-12 is a recipe that differs from the base in the documented fields
    base = recipes.get_config("regformer_pp_kitti")
    for name, ref, _, changes in recipes.ABLATIONS:
        cfg = recipes.get_config(name)
        assert ref.startswith("Table")
        for k, v in changes.items():
            assert getattr(cfg, k) == v and getattr(base, k) != v, (name, k)


def test_overrides_are_checked():
    cfg = recipes.get_config("regformer_pp_kitti", sensor="hdl32", window_size=2, ot_iters=20)
    assert (cfg.sensor, cfg.window_size, cfg.ot_iters) == ("hdl32", 2, 20)
    assert recipes.get_config("regformer_pp_kitti", sensor=SMALL).sensor_model == SMALL
    with pytest.raises(TypeError, match="unknown config key.*windw_size.*valid keys: sensor, rows"):
        recipes.get_config("regformer_pp_kitti", windw_size=2)
    with pytest.raises(TypeError, match="'ot_iters' must be int"):
        recipes.get_config("regformer_pp_kitti", ot_iters="20")
    with pytest.raises(ValueError, match="unknown sensor"):
        recipes.get_config("regformer_pp_kitti", sensor="hdl128")
    with pytest.raises(ValueError, match="unknown model 'regformer_ppp'"):
        recipes.create_model("regformer_ppp")
    # lists from JSON / users become tuples
    assert recipes.get_config("regformer_pp_kitti", depths=[1, 1, 2]).depths == (1, 1, 2)


# -------------------------------------------------- every model: train step
@pytest.mark.parametrize("name", recipes.list_models())
def test_every_model_forward_backward_on_a_small_sensor(name, record_property):
    torch.manual_seed(0)
    model = small(name)
    src, tgt, T = synthetic_pair()
    out = model([src, src], [tgt, tgt])
    assert out.transform.shape == (2, 4, 4) and len(out.poses) == 4
    loss = model.loss(out, T.expand(2, 4, 4))
    assert torch.isfinite(loss.total)
    loss.total.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"parameters without a gradient (unused modules): {missing[:8]}"
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    count = model.num_parameters()
    record_property("parameters", count)
    print(f"{name}: {count:,} parameters")


def test_recipe_loss_is_sign_invariant_so_a_flipped_level_is_not_stuck():
    """A level whose quaternion crossed to w < 0 (the same rotation) costs nothing extra;
    with Eq. 20 as written it sits at the loss's maximum (docs/loss.md)."""
    q_gt = torch.tensor([[0.999, 0.01, -0.02, 0.04]])
    q_gt = q_gt / q_gt.norm()
    t_gt = torch.tensor([[-7.0, 0.2, 0.05]])
    T_gt = se3_from_qt(q_gt, t_gt)
    for invariant in (True, False):
        model = small("regformer_pp_kitti", loss_sign_invariant=invariant)
        assert model.criterion.sign_invariant is invariant
        near = torch.tensor([[0.998, 0.02, -0.02, 0.05]])
        good = [(near, t_gt)] * 4
        flipped = [(near, t_gt), (-near, t_gt), (near, t_gt), (near, t_gt)]
        out = lambda poses: recipes.RegistrationOutput(  # noqa: E731
            transform=T_gt, poses=poses, transforms=[se3_from_qt(q, t) for q, t in poses])
        l_good, l_flip = model.loss(out(good), T_gt), model.loss(out(flipped), T_gt)
        if invariant:
            assert torch.allclose(l_flip.total, l_good.total, atol=1e-6)
        else:  # level 1 pays ~2 alpha_1 exp(-k_r): the trap
            assert float((l_flip.level[1] - l_good.level[1]).detach()) > 1.9 * math.exp(2.5)
    assert recipes.get_config("regformer_pp_kitti").loss_sign_invariant is True


# ----------------------------------------------------------------- real pair
@pytest.mark.real_data
def test_regformer_pp_kitti_on_the_real_pair_gives_a_valid_se3():
    model = recipes.create_model("regformer_pp_kitti").eval()
    with torch.no_grad():
        out = model([kitti_scan(0)], [kitti_scan(5)])
    T = out.transform[0].double()
    R = T[:3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=R.dtype), atol=1e-5)
    assert abs(float(torch.det(R)) - 1.0) < 1e-5
    assert torch.equal(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype))
    assert all(torch.isfinite(t).all() for t in out.transforms)
    # register() is the same thing for one numpy pair
    T2 = model.register(kitti_scan(0), kitti_scan(5))
    assert isinstance(T2, np.ndarray) and T2.shape == (4, 4)
    assert np.allclose(T2, T.numpy(), atol=1e-6)


# --------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(1)
    model = small("regformer_pp_kitti", ot_iters=5).eval()
    with torch.no_grad():
        model.criterion.k_t.fill_(0.3)  # non-default values travel too
    src, tgt, _ = synthetic_pair(2)
    path = recipes.save_model(model, tmp_path / "m.safetensors")
    loaded = recipes.load_model(path).eval()
    assert loaded.config == model.config
    with torch.no_grad():
        a, b = model([src], [tgt]), loaded([src], [tgt])
    assert torch.equal(a.transform, b.transform)
    assert float(loaded.criterion.k_t.detach()) == pytest.approx(0.3)


def test_checkpoint_mismatch_fails_clearly(tmp_path):
    from safetensors.torch import load_file, save_file
    import json

    model = small("regformer_kitti", ot_iters=5)
    path = recipes.save_model(model, tmp_path / "m.safetensors")
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    tensors = load_file(path)
    tensors.pop(next(iter(tensors)))
    save_file(tensors, tmp_path / "bad.safetensors", metadata=meta)
    with pytest.raises(recipes.CheckpointError, match="missing"):
        recipes.load_model(tmp_path / "bad.safetensors")
    save_file({"x": torch.zeros(1)}, tmp_path / "foreign.safetensors")
    with pytest.raises(recipes.CheckpointError, match="not a lidarreg checkpoint"):
        recipes.load_model(tmp_path / "foreign.safetensors")
    (tmp_path / "trunc.safetensors").write_bytes(path.read_bytes()[:100])
    with pytest.raises(recipes.CheckpointError, match="not a readable"):
        recipes.load_model(tmp_path / "trunc.safetensors")
    with pytest.raises(FileNotFoundError):
        recipes.load_model(tmp_path / "none.safetensors")
    assert meta["model"] == "regformer_kitti" and json.loads(meta["kwargs"])["feature_ot"] is False


def test_attention_weights_per_pixel():
    model = small("regformer_pp_kitti", ot_iters=5).eval()
    src, tgt, _ = synthetic_pair(3)
    with torch.no_grad():
        out = model([src], [tgt], return_attention=True)
    att = out.attention
    assert att.shape == (1, 1, 4)  # level 3 of a 16 x 256 image
    assert torch.isfinite(att).all() and float(att.sum()) == pytest.approx(1.0, abs=1e-5)


# --------------------------------------------------------------- compile / export
def test_network_traces_without_graph_breaks():
    model = small("regformer_pp_kitti", ot_iters=5).eval()
    src, tgt, _ = synthetic_pair(4)
    si, ti = model.project([src]), model.project([tgt])
    args = (si.xyz, si.mask, ti.xyz, ti.mask, si.row_elevation, ti.row_elevation)
    with torch.no_grad():
        eager = model.network(*args).transform
        traced = torch.compile(model.network, backend="aot_eager", fullgraph=True)(*args).transform
    assert torch.allclose(eager, traced, atol=1e-6)


def test_torch_compile_gives_the_eager_outputs():
    """The default inductor backend (about 3 minutes of compilation on 2 CPU cores)."""
    torch._dynamo.reset()
    model = small("regformer_pp_kitti", ot_iters=5).eval()
    src, tgt, _ = synthetic_pair(5)
    with torch.no_grad():
        eager = model([src], [tgt])
        compiled = torch.compile(model)([src], [tgt])
    for a, b in zip(eager.transforms, compiled.transforms):
        assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()


def test_torch_export_for_inference():
    model = small("regformer_pp_kitti", ot_iters=5).eval()
    src, tgt, _ = synthetic_pair(6)
    program = model.export([src], [tgt])
    graph = str(program.graph)
    assert "lidarreg.window_select_k" in graph and "lidarreg.knn_search" in graph
    src2, tgt2, _ = synthetic_pair(7)  # new data, same image size
    si, ti = model.project([src2]), model.project([tgt2])
    with torch.no_grad():
        expected = model([src2], [tgt2]).transform
    got = program.module()(si.xyz, si.mask, ti.xyz, ti.mask, si.row_elevation, ti.row_elevation)
    assert torch.allclose(got, expected, atol=1e-6)
