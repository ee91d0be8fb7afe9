"""A backbone of a user's own, from its own file to a trained checkpoint: registered with
``@lidarreg.register_backbone``, checked by ``lidarreg.testing.check_backbone``, built into a
recipe with ``backbone=`` / ``backbone_kwargs=``, registering two real KITTI scans, trained a
few steps by ``lidarreg train`` and loaded back (in a fresh process too) with ``load_model``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import yaml

import lidarreg
import recipes
from lidarreg.cli import main
from lidarreg.testing import check_backbone

from .realdata import ROOT, kitti_path

USER_FILE = '''
"""A backbone of my own: each level is the first valid point of its block through an MLP."""

import torch
from torch import nn

import lidarreg
from lidarreg.backbones import Backbone, DEFAULT_STRIDES
from lidarreg.backbones.set_abstraction import block_first_valid


class PointMLPBackbone(Backbone):
    def __init__(self, width=8, hidden=16):
        super().__init__()
        self.channels = (width, 2 * width, 4 * width, 4 * width)
        self.strides = DEFAULT_STRIDES
        self.mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(4, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, c))
            for c in self.channels)

    def forward(self, xyz, mask, row_elevation=None):
        xyzs, feats, masks = [], [], []
        for stride, mlp in zip(self.strides, self.mlps):
            pts, valid, _ = block_first_valid(xyz, mask, stride)
            f = mlp(torch.cat([pts, pts.norm(dim=-1, keepdim=True)], -1))
            xyzs.append(pts)
            feats.append(torch.where(valid[..., None], f, torch.zeros((), dtype=f.dtype)))
            masks.append(valid)
        return self.levels(xyzs, feats, masks, row_elevation)


@lidarreg.register_backbone
def my_point_mlp(width=8, hidden=16):
    """Point MLPs on the first valid point of every block (a user's backbone)."""
    return PointMLPBackbone(width, hidden)
'''


@pytest.fixture
def user_backbone(tmp_path):
    (tmp_path / "my_backbone.py").write_text(USER_FILE)
    lidarreg.models.import_models([str(tmp_path / "my_backbone.py")])
    yield tmp_path / "my_backbone.py"
    from lidarreg.backbones import BACKBONES

    BACKBONES._entries.pop("my_point_mlp", None)
    sys.modules.pop("my_backbone", None)
    if str(tmp_path) in sys.path:
        sys.path.remove(str(tmp_path))


@pytest.mark.real_data
def test_a_users_backbone_is_checked_built_registers_trains_and_loads(user_backbone, tmp_path):
    if not kitti_path(1).exists():
        pytest.skip("the KITTI scans of ../shared/data/kitti_hdl64_6frames are missing (beside the project root)")
    torch.set_num_threads(2)
    # registered, checked
    assert "my_point_mlp" in lidarreg.list_backbones("my_*")
    report = check_backbone("my_point_mlp", sensor="vlp16", width=4)
    assert report.channels == (4, 8, 16, 16) and report.checks[-1] == "gradients"
    # built into a recipe, with its settings
    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti", backbone="my_point_mlp", backbone_kwargs={"width": 8})
    assert type(model.backbone).__name__ == "PointMLPBackbone" and model.backbone.channels == (8, 16, 32, 32)
    with pytest.raises(TypeError, match="backbone 'my_point_mlp' takes no setting 'depth'; its settings: width, hidden"):
        recipes.create_model("regformer_pp_kitti", backbone="my_point_mlp", backbone_kwargs={"depth": 2})
    # registers two real KITTI scans
    source, target = (lidarreg.data.io.read_points(kitti_path(f)) for f in (0, 1))
    T = lidarreg.register(model, source, target)
    assert T.shape == (4, 4) and np.isfinite(T).all()
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4) and np.allclose(T[3], [0, 0, 0, 1])
    # trains a few steps through `lidarreg train`, the module named in the config
    config = {
        "model": {"name": "regformer_pp_kitti",
                  "overrides": {"sensor": "vlp16", "backbone": "my_point_mlp", "backbone_kwargs": {"width": 8}},
                  "imports": [str(user_backbone)]},
        "data": {"simulator": {"length": 2, "frame_gap": 1}, "batch_size": 1},
        "schedule": {"steps": 2},
        "logging": {"every": 1, "tensorboard": False, "progress": False},
        "checkpoint": {"dir": str(tmp_path / "run"), "every": 2},
    }
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(config))
    assert main(["train", str(tmp_path / "train.yaml")]) == 0
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if "loss" in r]
    assert steps and steps[-1] == 2 and all(np.isfinite(r["loss"]) for r in records if "loss" in r)
    # comes back with load_model: the checkpoint records the backbone's name, settings and module
    path = tmp_path / "run" / "model.safetensors"
    info = lidarreg.models.checkpoint_info(path)
    assert info.kwargs["backbone"] == "my_point_mlp" and info.kwargs["backbone_kwargs"] == {"width": 8}
    assert info.imports == ("my_backbone",)
    trained = lidarreg.load_model(path)
    assert type(trained.backbone).__name__ == "PointMLPBackbone" and trained.backbone.channels == (8, 16, 32, 32)
    checksum = float(sum(v.double().sum() for v in trained.state_dict().values() if v.is_floating_point()))
    # ... and in a fresh process, which imports the recorded module (from the folder it runs in)
    script = textwrap.dedent(f"""
        import lidarreg
        try:
            lidarreg.load_model({str(path)!r})
        except lidarreg.CheckpointError as err:
            print("ERROR", err)
        import os, sys
        sys.path.insert(0, {str(tmp_path)!r})
        m = lidarreg.load_model({str(path)!r})
        print("LOADED", type(m.backbone).__name__, sum(float(v.double().sum()) for v in m.state_dict().values()
                                                       if v.is_floating_point()))
    """)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", script], cwd=elsewhere, capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("ERROR") and "module my_backbone" in lines[0] and "cannot be imported" in lines[0]
    name, value = lines[1].split()[1:]
    assert name == "PointMLPBackbone" and abs(float(value) - checksum) < 1e-6 * max(1.0, abs(checksum))
