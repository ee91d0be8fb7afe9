"""The registries of a network's parts (backbones, associations), the settings that reach them,
and the conformance check of a backbone (``lidarreg.testing.check_backbone``)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import lidarreg
import recipes
from lidarreg.backbones import BACKBONES, Backbone, RangeCNNBackbone, SetAbstractionBackbone
from lidarreg.backbones.set_abstraction import block_first_valid
from lidarreg.layers.association import ASSOCIATIONS
from lidarreg.models import registry
from lidarreg.testing import BackboneCheckError, check_backbone


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def scratch_backbones():
    """Backbones registered by a test are removed again afterwards."""
    before = set(BACKBONES._entries)
    yield
    for name in set(BACKBONES._entries) - before:
        del BACKBONES._entries[name]


class PointMLP(Backbone):
    """A small correct backbone: each level = the first valid point of its block through a Linear."""

    def __init__(self, width: int = 8, strides=((4, 8), (8, 16), (16, 32), (16, 64)), declared=None,
                 leak: bool = False, unused: bool = False, mix: bool = False, batchnorm: bool = False) -> None:
        super().__init__()
        self.computed = tuple(tuple(s) for s in strides)
        self.strides = tuple(tuple(s) for s in (declared or strides))
        self.channels = (width, 2 * width, 4 * width, 4 * width)
        self.proj = nn.ModuleList(nn.Linear(3, c) for c in self.channels)
        self.unused = nn.Linear(3, 3) if unused else None
        self.norm = nn.BatchNorm1d(width) if batchnorm else None
        self.leak, self.mix = leak, mix

    def forward(self, xyz, mask, row_elevation=None):
        xyzs, feats, masks = [], [], []
        for s, proj in zip(self.computed, self.proj):
            pts, valid, _ = block_first_valid(xyz, mask, s)
            f = torch.relu(proj(pts))
            if self.leak:  # the mean over every pixel, invalid ones included
                f = f + xyz.mean(dim=(1, 2))[:, None, None, :1]
            if self.mix:  # statistics over the batch
                f = f - f.mean(0, keepdim=True)
            f = torch.where(valid[..., None], f, torch.zeros((), dtype=f.dtype))
            xyzs.append(pts)
            feats.append(f)
            masks.append(valid)
        return self.levels(xyzs, feats, masks, row_elevation)


# ------------------------------------------------------------------------------ registries
SHIPPED = ["point_swin", "point_transformer", "pointnet2", "range_cnn"]


def shipped(names):
    """The names of ``names`` that lidarreg registers (other tests and docs pages add their own)."""
    return [n for n in names if BACKBONES.entry(n).module.startswith("lidarreg.")]


def test_the_shipped_parts_are_registered_and_the_registry_is_a_mapping():
    assert shipped(lidarreg.list_backbones()) == SHIPPED
    assert shipped(lidarreg.list_backbones("point_*")) == ["point_swin", "point_transformer"]
    assert BACKBONES["range_cnn"] is RangeCNNBackbone and "pointnet2" in BACKBONES and "resnet" not in BACKBONES
    assert sorted(BACKBONES) == lidarreg.list_backbones() and len(BACKBONES) == len(lidarreg.list_backbones())
    assert [n for n in lidarreg.list_associations() if ASSOCIATIONS.entry(n).module.startswith("lidarreg.")] == [
        "3dflow_cost_volume", "bat", "pwclo_cost_volume"]
    assert ASSOCIATIONS["bat"] is lidarreg.BijectiveAssociation
    with pytest.raises(ValueError, match="unknown backbone 'resnet'.*point_swin, point_transformer"):
        lidarreg.create_backbone("resnet")
    with pytest.raises(TypeError, match="backbone 'pointnet2' takes no setting 'depths'; its settings: channels"):
        lidarreg.create_backbone("pointnet2", depths=(1, 1))
    with pytest.raises(TypeError, match="association 'bat' takes no setting 'k_target'"):
        lidarreg.create_association("bat", dim=64, k_target=3)
    assert lidarreg.create_association("pwclo_cost_volume", dim=32, k_target=8).k_target == 8


def test_register_backbone_forms(scratch_backbones):
    @lidarreg.register_backbone
    def tiny_point_mlp(width=4):
        return PointMLP(width)

    assert "tiny_point_mlp" in lidarreg.list_backbones("tiny_*")
    assert lidarreg.create_backbone("tiny_point_mlp", width=2).channels == (2, 4, 8, 8)
    assert lidarreg.register_backbone(tiny_point_mlp) is tiny_point_mlp  # the same builder again: fine
    lidarreg.register_backbone("tiny_point_mlp_class")(PointMLP)           # a class, by another name
    assert lidarreg.create_backbone("tiny_point_mlp_class", width=3).channels == (3, 6, 12, 12)
    with pytest.raises(ValueError, match="registered twice"):
        lidarreg.register_backbone(name="tiny_point_mlp")(PointMLP)
    with pytest.raises(TypeError, match="takes no setting 'depth'; its settings: width"):
        lidarreg.create_backbone("tiny_point_mlp", depth=3)


def test_backbones_of_installed_packages_come_through_the_entry_point_group(scratch_backbones, monkeypatch):
    class FakeEntryPoint:
        name, value = "fake_pkg", "fake_pkg.backbones"

        def load(self):
            lidarreg.register_backbone("plugin_point_mlp")(PointMLP)

    groups = []

    def entry_points(group=registry.ENTRY_POINT_GROUP):
        groups.append(group)
        return [FakeEntryPoint()] if group == "lidarreg.backbones" else []

    monkeypatch.setattr(registry, "_entry_points", entry_points)
    monkeypatch.setattr(BACKBONES, "_plugins_loaded", False)
    assert isinstance(lidarreg.create_backbone("plugin_point_mlp", width=2), PointMLP)
    assert groups == ["lidarreg.backbones"]


# ------------------------------------------------------------------------------- settings
def test_settings_a_backbone_does_not_take_are_an_error_naming_them():
    with pytest.raises(TypeError, match=r"backbone 'pointnet2' does not take depths.*point_swin"):
        recipes.create_model("regformer_pp_kitti", backbone="pointnet2", depths=(1, 1, 1))
    with pytest.raises(TypeError, match=r"embed_k.*backbone_kwargs=\{'depths'|does not take embed_k, depths"):
        recipes.create_model("regformer_pp_kitti", backbone="point_transformer", embed_k=8, depths=(1, 1, 1))
    with pytest.raises(TypeError, match="backbone 'range_cnn' takes no setting 'radii'"):
        recipes.create_model("regformer_pp_kitti", backbone="range_cnn", backbone_kwargs={"radii": [1.0]})
    with pytest.raises(TypeError, match="depths of the point_swin backbone come from the config"):
        recipes.create_model("regformer_pp_kitti", backbone_kwargs={"depths": (1, 1, 1)})
    with pytest.raises(TypeError, match="association 'pwclo_cost_volume' does not take bat_depth"):
        recipes.create_model("regformer_pp_kitti", association="pwclo_cost_volume", bat_depth=2)
    with pytest.raises(TypeError, match="takes no setting 'dim'"):
        recipes.create_model("regformer_pp_kitti", association_kwargs={"dim": 8})
    with pytest.raises(TypeError, match="backbone_kwargs.norm_layer must be a JSON value"):
        recipes.get_config("regformer_pp_kitti", backbone="range_cnn", backbone_kwargs={"norm_layer": nn.LayerNorm})
    # the same checks where a training config is read
    from lidarreg.train.config import ConfigError, TrainConfig

    with pytest.raises(ConfigError, match="model.overrides: backbone 'pointnet2' does not take depths"):
        TrainConfig.from_dict({"model": {"overrides": {"backbone": "pointnet2", "depths": [1, 1, 1]}}}).model.check()


def test_settings_reach_the_parts_and_the_checkpoint(tmp_path):
    model = recipes.create_model("regformer_pp_kitti", sensor="vlp16", backbone="range_cnn",
                                 backbone_kwargs={"channels": [8, 16, 32, 32], "depths": [0, 1, 0, 1]},
                                 association="pwclo_cost_volume", association_kwargs={"k_target": 8})
    assert isinstance(model.backbone, RangeCNNBackbone) and model.backbone.channels == (8, 16, 32, 32)
    assert [len(b) for b in model.backbone.blocks] == [0, 1, 0, 1]
    assert model.association.k_target == 8 and model.association.dim == 32
    assert model.config.backbone_kwargs == {"channels": (8, 16, 32, 32), "depths": (0, 1, 0, 1)}
    path = lidarreg.save_model(model, tmp_path / "m.safetensors")
    info = lidarreg.models.checkpoint_info(path)
    assert info.kwargs["backbone_kwargs"] == {"channels": [8, 16, 32, 32], "depths": [0, 1, 0, 1]}
    assert info.imports == ()  # the parts are lidarreg's
    again = lidarreg.load_model(path)
    assert again.config == model.config and again.backbone.channels == (8, 16, 32, 32)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))
    # the paper's settings still come from the fields for the Point Swin backbone
    swin = recipes.create_model("regformer_pp_kitti", sensor="vlp16", depths=(1, 1, 2), backbone_kwargs={})
    assert [len(s.blocks) for s in swin.backbone.stages] == [1, 1, 2]


def test_pointnet2_settings_through_a_yaml_config(tmp_path):
    from lidarreg.train.config import load_config

    (tmp_path / "c.yaml").write_text(
        "model:\n  name: regformer_pp_kitti\n  overrides:\n    backbone: pointnet2\n"
        "    backbone_kwargs: {k: [8, 8, 8, 8]}\n")
    cfg = load_config(tmp_path / "c.yaml")
    assert cfg.checkpoint.dir == "runs/regformer_pp_kitti"
    assert cfg.model.check().backbone_kwargs == {"k": (8, 8, 8, 8)}
    net = cfg.model.build()
    assert isinstance(net.backbone, SetAbstractionBackbone) and [sa.k for sa in net.backbone.sa_layers] == [8, 8, 8, 8]


def test_the_run_folder_is_that_of_the_model():
    from lidarreg.train.config import TrainConfig, apply_overrides, default_config

    assert TrainConfig().checkpoint.dir == "runs/regformer_pp_kitti"
    assert TrainConfig.from_dict({"model": {"name": "regformer_kitti"}}).checkpoint.dir == "runs/regformer_kitti"
    given = TrainConfig.from_dict({"model": {"name": "regformer_kitti"}, "checkpoint": {"dir": "elsewhere"}})
    assert given.checkpoint.dir == "elsewhere"
    assert given.override(model={"name": "regformer_pp_kitti"}).checkpoint.dir == "elsewhere"
    assert TrainConfig().override(model={"name": "regformer_kitti"}).checkpoint.dir == "runs/regformer_kitti"
    assert apply_overrides(TrainConfig(), ["model.name=regformer_kitti"]).checkpoint.dir == "runs/regformer_kitti"
    assert default_config("regformer_kitti").checkpoint.dir == "runs/regformer_kitti"


# --------------------------------------------------------------------------- check_backbone
def test_the_shipped_backbones_pass_check_backbone():
    for name in SHIPPED:
        report = check_backbone(name, sensor="vlp16")
        assert report.levels == ((4, 224, 16), (2, 112, 32), (1, 56, 64), (1, 28, 64)), name
        assert report.checks[-1] == "gradients"


def test_check_backbone_passes_a_correct_backbone_and_leaves_it_unchanged():
    net = PointMLP(4)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    net.eval()
    rng = torch.get_rng_state()
    report = check_backbone(net, sensor="vlp16")
    assert report.name == "PointMLP" and report.channels == (4, 8, 16, 16) and report.image == (2, 16, 1792)
    assert not net.training and all(p.grad is None for p in net.parameters())
    assert all(torch.equal(v, net.state_dict()[k]) for k, v in state.items())
    assert torch.equal(rng, torch.get_rng_state())


@pytest.mark.parametrize("broken, prop", [
    (dict(declared=((4, 8), (8, 16), (16, 32), (16, 32))), "shapes: level 3 xyz"),   # wrong strides
    (dict(strides=((4, 8), (8, 16), (16, 32), (8, 64))), "levels: strides\\[3\\]"),  # a level finer than the last
    (dict(leak=True), "invalid pixels: filling the invalid input pixels with 10000.0 changes the features"),
    (dict(unused=True), "gradients: no gradient reaches 2 parameters: unused.weight, unused.bias"),
    (dict(mix=True), "batch: cloud 0 run alone differs"),
    (dict(batchnorm=True), "batch: it has BatchNorm1d"),
])
def test_check_backbone_fails_on_broken_backbones(broken, prop):
    with pytest.raises(BackboneCheckError, match=f"backbone PointMLP: {prop}"):
        check_backbone(PointMLP(4, **broken), sensor="vlp16")


def test_check_backbone_fails_on_points_that_are_not_the_scans_and_on_features_at_invalid_pixels():
    class Centroids(PointMLP):
        def forward(self, xyz, mask, row_elevation=None):
            levels = super().forward(xyz, mask, row_elevation)
            levels[1] = type(levels[1])(xyz=levels[1].xyz * 0.5, feat=levels[1].feat, mask=levels[1].mask,
                                        row_elevation=levels[1].row_elevation)
            return levels

    class Unmasked(PointMLP):
        def forward(self, xyz, mask, row_elevation=None):
            levels = super().forward(xyz, mask, row_elevation)
            lv = levels[0]
            levels[0] = type(lv)(xyz=lv.xyz, feat=lv.feat + 1.0, mask=lv.mask, row_elevation=lv.row_elevation)
            return levels

    with pytest.raises(BackboneCheckError, match="points: .* valid points of level 1 are not valid input points"):
        check_backbone(Centroids(4), sensor="vlp16")
    with pytest.raises(BackboneCheckError, match="masks: level 0 feat is not zero at its invalid pixels"):
        check_backbone(Unmasked(4), sensor="vlp16")
    with pytest.raises(BackboneCheckError, match="forward: TypeError"):
        check_backbone(nn.Linear(3, 3), sensor="vlp16")
    with pytest.raises(ValueError, match="at least 2"):
        check_backbone(PointMLP(4), batch=1)


def test_a_users_association_registers_builds_into_a_recipe_and_its_module_is_recorded(tmp_path):
    from lidarreg.layers import PWCLOCostVolume

    @lidarreg.register_association
    def small_cost_volume(dim=64, k_target=8):
        """A PWCLO cost volume with fewer target neighbours (a user's association)."""
        return PWCLOCostVolume(dim=dim, k_target=k_target)

    try:
        assert "small_cost_volume" in lidarreg.list_associations("small_*")
        model = recipes.create_model("regformer_pp_kitti", sensor="vlp16", association="small_cost_volume",
                                     association_kwargs={"k_target": 4})
        assert isinstance(model.association, PWCLOCostVolume) and model.association.k_target == 4
        with pytest.raises(TypeError, match="association 'small_cost_volume' takes no setting 'heads'"):
            recipes.create_model("regformer_pp_kitti", association="small_cost_volume", association_kwargs={"heads": 2})
        with pytest.raises(TypeError, match="association 'small_cost_volume' does not take bat_heads"):
            recipes.create_model("regformer_pp_kitti", association="small_cost_volume", bat_heads=4)
        path = lidarreg.save_model(model, tmp_path / "m.safetensors")
        assert lidarreg.models.checkpoint_info(path).imports == (__name__,)  # the module that registers it
        assert lidarreg.load_model(path).association.k_target == 4
    finally:
        ASSOCIATIONS._entries.pop("small_cost_volume", None)


@pytest.mark.real_data
def test_check_backbone_on_given_images_of_real_scans():
    from .realdata import kitti_path

    if not kitti_path(1).exists():
        pytest.skip("the KITTI scans of ../shared/data/kitti_hdl64_6frames are missing (beside the project root)")
    image = lidarreg.RangeProjection("hdl64")([lidarreg.data.io.read_points(kitti_path(f)) for f in (0, 1)])
    report = check_backbone(PointMLP(4), image=image)
    assert report.image == (2, 64, 1792) and report.levels[3] == (4, 28, 16)
    with pytest.raises(TypeError, match="image must be a lidarreg.RangeImage"):
        check_backbone(PointMLP(4), image=image.xyz)
