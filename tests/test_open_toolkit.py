"""An open toolkit: a network that is not RegFormer, composed from the public layers in a user's
own file and registered with a bare ``@recipes.register_model``, is listed, built with keyword
arguments, saved and loaded back identically, and trains, evaluates and benchmarks through
the command line like a recipe. Also: the registry's forms and errors, entry points, and the
checkpoints of earlier versions (the bundled weights) loading through the registry.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import lidarreg
import recipes
from lidarreg.models import registry

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "recipes" / "weights" / "regformer_pp_kitti_sim.safetensors"

# the user's file: a range CNN pyramid, BAT on the coarsest level, a regression pose head,
# one output pose and a plain-tensor loss; nothing of recipes but the decorator
USER_NETS = textwrap.dedent('''
    """My networks (a user's file, not part of lidarreg)."""
    import torch
    from torch import nn

    import lidarreg
    import recipes
    from lidarreg.backbones import create_backbone
    from lidarreg.geometry import se3_from_qt, se3_to_qt

    TINY = {"height": 16, "width": 256, "fov_up": 16.0, "fov_down": -16.0, "max_range": 60.0, "name": "tiny"}


    class CoarseNet(nn.Module):
        def __init__(self, sensor, depth, hidden):
            super().__init__()
            self.projection = lidarreg.RangeProjection(sensor, rows="elevation")
            self.backbone = create_backbone("range_cnn")
            c = self.backbone.channels[3]
            self.association = lidarreg.BijectiveAssociation(dim=c, depth=depth, num_heads=2, window_size=(1, 2))
            out = self.association.gather.out_dim
            self.head = lidarreg.PoseHead(out, c, mlp=(hidden, out))

        def forward(self, source, target):
            s, t = self.projection(source), self.projection(target)
            B = s.batch_size
            levels = self.backbone(torch.cat([s.xyz, t.xyz]).float(), torch.cat([s.mask, t.mask]))
            top = levels[3]
            bat = self.association(top.feat[:B], top.xyz[:B], top.mask[:B], top.feat[B:], top.xyz[B:], top.mask[B:])
            q, tr = self.head(bat.fe, top.feat[:B].flatten(1, 2), bat.fe_mask)
            return lidarreg.RegistrationOutput(transform=se3_from_qt(q, tr))

        def loss(self, output, T_gt):
            q_gt, t_gt = se3_to_qt(T_gt.to(output.transform))
            q, t = output.poses[0]
            return (t - t_gt).abs().sum(-1).mean() + torch.minimum((q - q_gt).norm(dim=-1),
                                                                   (q + q_gt).norm(dim=-1)).mean()


    @recipes.register_model
    def toolkit_coarse_net(sensor=TINY, depth=1, hidden=32):
        """BAT on a range-CNN pyramid, one pose (the open-toolkit test's network)."""
        return CoarseNet(sensor, depth, hidden)
''')

TINY_SIM = {"name": "tiny", "elevations": [round(float(v), 6) for v in np.linspace(15.0, -15.0, 16)],
            "columns": 256, "max_range": 60.0}


def env(*paths: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *map(str, paths)]), "OMP_NUM_THREADS": "1"}


def lidarreg_cli(*args, cwd: Path, paths: tuple[Path, ...] = ()) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "lidarreg", *map(str, args)], cwd=cwd, env=env(*paths),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"lidarreg {' '.join(map(str, args))}: exit {proc.returncode}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def user_module(tmp_path_factory):
    """The user's file in a folder of its own, importable as ``toolkit_user_nets``."""
    folder = tmp_path_factory.mktemp("user")
    (folder / "toolkit_user_nets.py").write_text(USER_NETS)
    sys.path.insert(0, str(folder))
    try:
        import toolkit_user_nets  # noqa: F401  (registers toolkit_coarse_net)

        yield folder
    finally:
        sys.path.remove(str(folder))


def test_a_users_network_is_listed_built_saved_and_loaded_identically(user_module, tmp_path):
    assert recipes.list_models("toolkit_*") == ["toolkit_coarse_net"]
    assert "toolkit_coarse_net" in lidarreg.list_models() and "regformer_pp_kitti" in lidarreg.list_models()
    entry = registry.model_entry("toolkit_coarse_net")
    assert entry.module == "toolkit_user_nets" and entry.description.startswith("BAT on a range-CNN pyramid")
    torch.manual_seed(0)
    model = recipes.create_model("toolkit_coarse_net", hidden=16).eval()
    assert type(model).__name__ == "CoarseNet" and not isinstance(model, recipes.RegFormer)
    assert model.model_spec == registry.ModelSpec("toolkit_coarse_net", {"hidden": 16})
    assert model.head.logit_mlp[0].out_features == 16
    with pytest.raises(TypeError, match="valid keyword arguments: sensor, depth, hidden"):
        registry.check_model_kwargs("toolkit_coarse_net", widht=3)

    path = recipes.save_model(model, tmp_path / "coarse.safetensors")
    info = lidarreg.models.checkpoint_info(path)
    assert (info.name, info.kwargs, info.module) == ("toolkit_coarse_net", {"hidden": 16}, "toolkit_user_nets")
    loaded = recipes.load_model(path).eval()
    assert type(loaded) is type(model)
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    g = torch.Generator().manual_seed(3)
    src = torch.randn(3000, 3, generator=g) * torch.tensor([20.0, 20.0, 1.0])
    tgt = src + torch.tensor([0.5, 0.0, 0.0])
    with torch.no_grad():
        out_a, out_b = model([src], [tgt]), loaded([src], [tgt])
    assert isinstance(out_a, lidarreg.RegistrationOutput)
    assert torch.equal(out_a.transform, out_b.transform)
    # one output pose: poses and transforms are filled in from the transform
    assert len(out_a.poses) == 1 and torch.equal(out_a.transforms[0], out_a.transform)
    # registering one pair needs no method of the model's
    T = lidarreg.register(model, src.numpy(), tgt.numpy())
    assert isinstance(T, np.ndarray) and T.dtype == np.float64 and np.allclose(T, out_a.transform[0].numpy(), atol=1e-6)
    # the loss is a plain tensor, and it trains
    loss = model.train().loss(model([src], [tgt]), out_a.transform)
    loss.backward()
    assert torch.isfinite(loss) and model.head.fc_t.weight.grad is not None


def test_a_users_network_trains_evaluates_and_benchmarks_through_the_cli(user_module, tmp_path):
    nets = user_module / "toolkit_user_nets.py"
    config = {
        "model": {"name": "toolkit_coarse_net", "overrides": {"hidden": 16}, "imports": [str(nets)]},
        "data": {"simulator": {"sensor": TINY_SIM, "length": 4, "frame_gap": 2}, "batch_size": 2},
        "schedule": {"steps": 2},
        "runtime": {"deterministic": True},
        "logging": {"every": 1, "tensorboard": False, "progress": False},
        "checkpoint": {"dir": str(tmp_path / "run"), "every": 2},
        "validation": {"every": 2, "seeds": [2000], "pairs_per_seed": 1, "sensor": TINY_SIM},
    }
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(config))
    # train: the config's model.imports names the user's file; the CLI runs elsewhere
    proc = lidarreg_cli("train", tmp_path / "train.yaml", "--json", cwd=ROOT)
    result = json.loads(proc.stdout)
    assert result["finished"] and result["step"] == 2
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in records if "loss" in r]
    assert [r["step"] for r in train] == [1, 2] and all(np.isfinite(r["loss"]) for r in train)
    assert "k_t" not in train[0] and "l0" not in train[0]  # a plain-tensor loss: no per-level terms
    assert any("val" in r for r in records) and (tmp_path / "run" / "best.safetensors").exists()
    export = Path(result["export"])
    assert lidarreg.models.checkpoint_info(export).name == "toolkit_coarse_net"
    # resume of the finished run only re-exports (the run's config.yaml keeps model.imports)
    lidarreg_cli("train", tmp_path / "run" / "config.yaml", "--resume", cwd=ROOT)
    # evaluate on a simulated sequence; --import names the module
    lidarreg_cli("simulate", "--out", tmp_path / "seq", "--sensor", "vlp16", "--frames", "4", "--no-progress",
                 cwd=ROOT)
    proc = lidarreg_cli("eval", "--data", tmp_path / "seq", "--protocol", "frame-gap:2", "--checkpoint", export,
                        "--import", nets, "--json", "--no-progress", "--warmup", "0", cwd=ROOT)
    scores = json.loads(proc.stdout)
    assert scores["pairs"] == 2 and scores["method"] == export.name and 0.0 <= scores["rr"] <= 1.0
    # benchmark: no --import; the checkpoint records the module, which is on the path
    scans = sorted((tmp_path / "seq" / "velodyne").glob("*.bin"))
    proc = lidarreg_cli("bench", scans[2], scans[0], "--checkpoint", export, "--repeat", "1", "--threads", "1",
                        "--json", cwd=ROOT, paths=(user_module,))
    bench = json.loads(proc.stdout)
    assert bench["method_ms"] > 0 and bench["gicp_ms"] > 0
    # and in-process: the trained model loads back with its keyword arguments
    assert lidarreg.load_model(export).model_spec.kwargs == {"hidden": 16}


def test_a_checkpoint_of_an_unknown_model_names_the_module(tmp_path):
    from safetensors.torch import save_file

    meta = {"format": lidarreg.models.CHECKPOINT_FORMAT, "model": "nobody_net", "kwargs": "{}",
            "module": "no_such_module_xyz"}
    save_file({"w": torch.zeros(1)}, tmp_path / "x.safetensors", metadata=meta)
    with pytest.raises(lidarreg.CheckpointError, match="no_such_module_xyz.*cannot be imported"):
        lidarreg.load_model(tmp_path / "x.safetensors")
    # and a model built without the registry cannot be saved
    with pytest.raises(ValueError, match="needs a registered model"):
        lidarreg.save_model(torch.nn.Linear(2, 2), tmp_path / "y.safetensors")


# ------------------------------------------------------------------------------- registry
def test_register_model_forms_and_wildcards():
    def toolkit_form_a(x=1):
        return torch.nn.Linear(x, 1)

    def toolkit_form_b(x=1):
        """Named with a paper reference."""
        return torch.nn.Linear(x, 2)

    try:
        assert recipes.register_model(toolkit_form_a) is toolkit_form_a            # bare
        recipes.register_model("toolkit_form_b_v2", "A paper, Table 1")(toolkit_form_b)  # named
        assert registry.model_entry("toolkit_form_b_v2").paper_ref == "A paper, Table 1"
        assert registry.model_entry("toolkit_form_b_v2").description == "Named with a paper reference."
        assert recipes.list_models("toolkit_form_*") == ["toolkit_form_a", "toolkit_form_b_v2"]
        assert recipes.list_models(["toolkit_form_a", "*_v2"]) == ["toolkit_form_a", "toolkit_form_b_v2"]
        assert recipes.list_models("toolkit_form") == []                           # wildcards, not substrings
        recipes.register_model(toolkit_form_a)                                     # the same function again: fine
        with pytest.raises(ValueError, match="registered twice"):
            recipes.register_model(name="toolkit_form_a")(toolkit_form_b)
        assert recipes.create_model("toolkit_form_a", x=3).in_features == 3
        with pytest.raises(ValueError, match="unknown model 'toolkit_form_c'.*model.imports"):
            recipes.create_model("toolkit_form_c")
    finally:
        for name in ("toolkit_form_a", "toolkit_form_b_v2"):
            registry._MODELS.pop(name, None)


def test_every_recipe_is_a_builder_and_overrides_work():
    assert set(recipes.list_models("regformer_pp_kitti*")) >= {"regformer_pp_kitti", "regformer_pp_kitti_kabsch",
                                                                "regformer_pp_kitti_bev", "regformer_pp_kitti_no_ot"}
    assert len(recipes.list_models("regformer*")) == 27
    model = recipes.models.regformer_kitti(ot_iters=3, sensor="vlp16")  # the builder itself
    assert isinstance(model, recipes.RegFormer) and model.config.feature_ot is False
    spec = model.checkpoint_spec()  # built without create_model: the recipe is found from the config
    assert spec.name == "regformer_kitti" and spec.kwargs["sensor"] == "vlp16"
    with pytest.raises(ValueError, match="not a RegFormer recipe"):
        def toolkit_plain():
            return torch.nn.Linear(1, 1)

        recipes.register_model(toolkit_plain)
        try:
            recipes.get_config("toolkit_plain")
        finally:
            registry._MODELS.pop("toolkit_plain", None)


def test_the_recipes_come_through_the_entry_point():
    eps = [ep for ep in registry._entry_points() if ep.name == "recipes"]
    assert eps and eps[0].value == "recipes" and eps[0].group == "lidarreg.models"
    # the core finds the recipes and the bundled weights by name, without importing recipes itself
    code = ("import sys, lidarreg; assert 'recipes' not in sys.modules; "
            "print(lidarreg.list_pretrained(), 'regformer_pp_kitti' in lidarreg.list_models(), "
            "'recipes' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env(), capture_output=True, text=True,
                          timeout=300)
    assert proc.stdout.split() == ["['regformer_pp_kitti_sim']", "True", "True"], proc.stderr


# ---------------------------------------------------------------------- older checkpoints
@pytest.mark.skipif(not BUNDLED.exists(), reason="the bundled weights are not shipped")
def test_the_bundled_weights_of_the_earlier_format_load_through_the_registry(tmp_path):
    from safetensors import safe_open

    with safe_open(str(BUNDLED), framework="pt") as f:
        meta = f.metadata()
    info = lidarreg.models.checkpoint_info(BUNDLED)
    if meta["format"] == "lidarreg-regformer-1":  # a RegFormerConfig only: the recipe is found from it
        config = recipes.RegFormerConfig.from_dict(json.loads(meta["config"]))
        assert info.name == recipes.checkpoint.recipe_of(config)
        assert info.name == ("regformer_pp_kitti_kabsch" if config.pose_head == "procrustes" else "regformer_pp_kitti")
    model = lidarreg.load_model(BUNDLED).eval()
    assert model.config == recipes.RegFormerConfig.from_dict(info.kwargs)
    assert model.model_spec.name == info.name
    assert recipes.load_pretrained().config == model.config
    assert lidarreg.create_model(info.name, pretrained=True).config == model.config
    assert registry.default_pretrained() == "regformer_pp_kitti_sim" and info.name in lidarreg.list_models(pretrained=True)
    # written again, it is an ordinary model checkpoint with the same weights
    path = lidarreg.save_model(model, tmp_path / "again.safetensors")
    again = lidarreg.load_model(path)
    assert lidarreg.models.checkpoint_info(path).metadata["format"] == "lidarreg-model-1"
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))
    # the same weights on another sensor
    assert lidarreg.load_model(BUNDLED, sensor="vlp16").config.sensor == "vlp16"


def test_a_legacy_procrustes_checkpoint_loads_as_the_kabsch_recipe(tmp_path):
    from safetensors.torch import save_file

    small = {"height": 16, "width": 256, "fov_up": 15.0, "fov_down": -15.0, "max_range": 60.0}
    model = recipes.create_model("regformer_pp_kitti_kabsch", sensor=small, rows="elevation", ot_iters=3)
    legacy = {"format": "lidarreg-regformer-1", "config": json.dumps(model.config.to_dict()), "lidarreg_version": "0.1.0"}
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, tmp_path / "old.safetensors",
              metadata=legacy)
    loaded = lidarreg.load_model(tmp_path / "old.safetensors")
    assert loaded.model_spec.name == "regformer_pp_kitti_kabsch" and loaded.config == model.config
    assert isinstance(loaded.pose_head, lidarreg.ProcrustesPoseHead)
