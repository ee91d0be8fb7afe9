"""lidarreg.train: the typed config, the data (sampler, protocols, cache), the schedule, DDP
gradients against one process, bit-exact resume after a real kill, the loss going down, the CLI."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import recipes
from lidarreg.train import (
    ConfigError,
    StepSampler,
    TrainConfig,
    Trainer,
    apply_overrides,
    default_config,
    dump_config,
    learning_rate,
    load_checkpoint,
    load_config,
    parse_protocol,
    save_checkpoint,
)
from lidarreg.train.trainer import METRICS

ROOT = Path(__file__).resolve().parents[1]

# a 16 x 256 sensor: the simulator casts 4096 rays, a training step of the model below takes ~0.1 s
TINY_ELEVATIONS = [round(float(v), 6) for v in np.linspace(15.0, -15.0, 16)]
TINY = {
    "model": {"name": "regformer_pp_kitti",
              "overrides": {"sensor": {"height": 16, "width": 256, "fov_up": 16.0, "fov_down": -16.0,
                                       "max_range": 60.0, "name": "tiny"},
                            "rows": "elevation", "ot_iters": 5, "bat_depth": 1, "depths": [1, 1, 1],
                            "drop_path": 0.0}},
    "data": {"simulator": {"sensor": {"name": "tiny", "elevations": TINY_ELEVATIONS, "columns": 256,
                                      "max_range": 60.0},
                           "length": 16},
             "batch_size": 2},
    "schedule": {"steps": 4},
    "runtime": {"deterministic": True},
    "logging": {"every": 1, "tensorboard": False},
    "checkpoint": {"every": 2},
}


@pytest.fixture(autouse=True)
def _restore_torch_globals():
    """Trainers switch on deterministic algorithms (process-wide): leave other tests as they were."""
    state = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
             torch.get_num_threads())
    yield
    torch.use_deterministic_algorithms(state[0], warn_only=state[1])
    torch.set_num_threads(state[2])


def tiny(run_dir: Path, **sections) -> TrainConfig:
    cfg = TrainConfig.from_dict(TINY)
    return cfg.override(checkpoint={"dir": str(run_dir)}, **sections)


def subprocess_env() -> dict[str, str]:
    # one thread: the same float reduction order in every process of a comparison
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def lidarreg_cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lidarreg", *args], cwd=ROOT, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def records(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


# ----------------------------------------------------------------------------- config
def test_config_yaml_round_trip(tmp_path):
    cfg = tiny(tmp_path / "run").override(optim={"lr": 5e-4, "betas": [0.8, 0.99], "grad_clip_norm": None},
                                          data={"simulator": {"frame_gap": [5, 10]}, "source": "simulator"},
                                          schedule={"warmup_steps": 3})
    text = dump_config(cfg, tmp_path / "c.yaml")
    back = load_config(tmp_path / "c.yaml")
    assert back == cfg and back.to_dict() == cfg.to_dict()
    assert back.optim.betas == (0.8, 0.99) and back.data.simulator.frame_gap == (5, 10)
    assert back.optim.grad_clip_norm is None
    # the model fields are listed as comments, and the file is plain YAML
    assert "#   ot_iters: 5" in text and yaml.safe_load(text)["optim"]["lr"] == 5e-4
    # a partial file takes the defaults; YAML 1.2 floats without a dot are floats
    (tmp_path / "p.yaml").write_text("optim:\n  lr: 1e-4\nschedule:\n  min_lr: 1e-6\n")
    part = load_config(tmp_path / "p.yaml")
    assert part.optim.lr == 1e-4 and part.schedule.min_lr == 1e-6 and part.data == TrainConfig().data


def test_defaults_follow_the_paper():
    c = TrainConfig()
    assert (c.optim.lr, c.optim.betas, c.schedule.decay_steps, c.schedule.min_lr, c.data.batch_size) == (
        1e-3, (0.9, 0.999), 200_000, 1e-5, 16)
    assert default_config("regformer_pp_nuscenes").data.augment.max_yaw_deg == 30.0
    assert default_config("regformer_pp_kitti").data.augment.max_yaw_deg == 45.0


def test_unknown_keys_are_listed():
    with pytest.raises(ConfigError, match=r"unknown key optim\.lrr in optim; valid keys: lr, betas, eps"):
        TrainConfig.from_dict({"optim": {"lrr": 1.0}})
    with pytest.raises(ConfigError, match=r"unknown keys optimizer, epochs in the config; valid keys: model, data"):
        TrainConfig.from_dict({"optimizer": {}, "epochs": 3})
    with pytest.raises(ConfigError, match=r"unknown key data\.simulator\.gap .*valid keys: sensor, frame_gap"):
        TrainConfig.from_dict({"data": {"simulator": {"gap": 3}}})
    # model overrides are checked by recipes.RegFormerConfig.override (valid keys listed)
    with pytest.raises(ConfigError, match=r"model\.overrides: unknown config key\(s\) ot_iterations; valid keys: sen"):
        TrainConfig.from_dict({"model": {"overrides": {"ot_iterations": 5}}})
    with pytest.raises(ConfigError, match=r"model\.name: unknown model 'regformer_xl'"):
        TrainConfig.from_dict({"model": {"name": "regformer_xl"}})
    with pytest.raises(ConfigError, match=r"unknown key optim\.lrr in optim; valid keys: lr"):
        apply_overrides(TrainConfig(), ["optim.lrr=3"])


@pytest.mark.parametrize("data, message", [
    ({"optim": {"lr": "fast"}}, r"optim\.lr must be a number, got 'fast'"),
    ({"optim": {"lr": -1.0}}, r"optim\.lr: must be > 0"),
    ({"optim": {"betas": [0.9]}}, r"optim\.betas must be a list of 2 \(a number, a number\)"),
    ({"data": {"batch_size": 0}}, r"data\.batch_size: must be >= 1"),
    ({"data": {"batch_size": 2.5}}, r"data\.batch_size must be an integer, got 2\.5"),
    ({"data": {"source": "kitti"}}, r"data\.source must be one of 'simulator', 'dataset', got 'kitti'"),
    ({"data": {"dataset": {"protocol": "gap:3"}}}, r"data\.dataset\.protocol: unknown protocol 'gap:3'"),
    ({"data": {"dataset": {"kind": "waymo"}}}, r"data\.dataset\.kind: must be one of kitti"),
    ({"runtime": {"amp": "fp8"}}, r"runtime\.amp must be one of 'off', 'bf16', 'fp16', got 'fp8'"),
    ({"runtime": {"deterministic": "yes"}}, r"runtime\.deterministic must be true or false"),
    ({"schedule": {"decay_rate": 1.5}}, r"schedule\.decay_rate: must be in \(0, 1\]"),
    ({"model": {"overrides": {"ot_iters": "20"}}}, r"model\.overrides: config key 'ot_iters' must be int"),
    ({"optim": 3}, r"optim must be a mapping of keys lr, betas"),
])
def test_bad_values_are_named(data, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig.from_dict(data)


def test_example_configs_load():
    paths = sorted((ROOT / "configs").glob("*.yaml"))
    assert paths
    for path in paths:
        cfg = load_config(path)
        assert cfg.model.regformer_config() is not None
    sim = load_config(ROOT / "configs" / "regformer_pp_kitti_sim.yaml")
    assert (sim.model.name, sim.data.source, sim.data.simulator.sensor) == (
        "regformer_pp_kitti_bev", "simulator", "hdl64")
    assert sim.data.augment.enabled and sim.data.augment.swap == 0.5  # both directions
    # the gaps cover the 10-frame protocol's range from consecutive frames on; validation on held-out drives
    assert sim.schedule.stages[0].frame_gap[0] == 1 and 10 <= sim.schedule.stages[-1].frame_gap[1]
    assert sim.validation.every > 0 and sim.data.simulator.seed not in sim.validation.seeds
    assert not set(sim.validation.seeds) & {1000, 1001, 1002, 1003, 1004}  # the demo's and the card's drives
    # the loss weights of the reference code: the coarsest level 1.6, the finest 0.2
    assert sim.model.regformer_config().loss_alpha == (0.2, 0.4, 0.8, 1.6)
    assert sim.checkpoint.export == "regformer_pp_kitti_sim.safetensors"  # recipes.PRETRAINED's file name
    assert recipes.PRETRAINED["regformer_pp_kitti_sim"] == sim.checkpoint.export


def test_set_overrides():
    cfg = apply_overrides(TrainConfig(), ["optim.lr=5e-4", "model.overrides.ot_iters=20", "data.simulator.seed=7"])
    assert cfg.optim.lr == 5e-4 and cfg.model.overrides == {"ot_iters": 20} and cfg.data.simulator.seed == 7
    assert cfg.model.regformer_config().ot_iters == 20


# ------------------------------------------------------------------------------ data
def test_learning_rate_schedule():
    cfg = TrainConfig()
    assert learning_rate(0, cfg) == 1e-3 and learning_rate(199_999, cfg) == 1e-3
    assert learning_rate(200_000, cfg) == pytest.approx(7e-4)
    assert learning_rate(400_000, cfg) == pytest.approx(4.9e-4)
    assert learning_rate(10**8, cfg) == 1e-5  # "until 0.00001"
    smooth = cfg.override(schedule={"staircase": False, "warmup_steps": 10})
    assert learning_rate(100_000, smooth) == pytest.approx(1e-3 * 0.7 ** 0.5)
    assert learning_rate(0, smooth) == pytest.approx(1e-4)
    assert learning_rate(9, smooth) == pytest.approx(1e-3 * 0.7 ** (9 / 200_000))


def test_step_sampler_splits_and_resumes():
    full = StepSampler(10, 4, seed=3, start=0, stop=6)
    batches = [[k.index for k in b] for b in full]
    # an epoch is a permutation (the incomplete last batch dropped); epochs differ
    assert full.steps_per_epoch == 2
    assert len(set(batches[0] + batches[1])) == 8 and set(batches[0] + batches[1]) <= set(range(10))
    assert batches[0:2] != batches[2:4]
    # ranks take contiguous equal parts of the global batch, with the same augmentation seeds
    for step in range(6):
        parts = [StepSampler(10, 4, 3, 0, 6, rank=r, world_size=2).batch_of(step) for r in range(2)]
        glob = full.global_batch(step)
        assert [k.index for k in parts[0] + parts[1]] == [k.index for k in glob]
        assert [k.seed.entropy for k in parts[0] + parts[1]] == [k.seed.entropy for k in glob]
        assert [tuple(k.seed.spawn_key) for k in parts[0] + parts[1]] == [tuple(k.seed.spawn_key) for k in glob]
        assert {k.step for k in parts[0] + parts[1]} == {step}
    # a sampler started at step 3 yields what the uninterrupted one does from there
    later = [[k.index for k in b] for b in StepSampler(10, 4, 3, 3, 6)]
    assert later == batches[3:]
    assert [[k.index for k in b] for b in StepSampler(10, 4, 3, 0, 2, shuffle=False)] == [[0, 1, 2, 3], [4, 5, 6, 7]]
    with pytest.raises(ValueError, match="divisible"):
        StepSampler(10, 3, 0, 0, 1, world_size=2)
    with pytest.raises(ValueError, match="fewer than data.batch_size"):
        StepSampler(3, 4, 0, 0, 1)


def test_parse_protocol():
    from lidarreg.data.pairs import Consecutive, FrameGap, MinDistance

    p = parse_protocol("frame-gap:10")
    assert isinstance(p, FrameGap) and p.k == 10
    m = parse_protocol("min_distance:10,start=every,rule=fcgf,max_gap=50")
    assert isinstance(m, MinDistance) and (m.d, m.start, m.rule, m.max_gap) == (10.0, "every", "fcgf", 50)
    assert isinstance(parse_protocol("consecutive"), Consecutive)
    for bad in ("frame-gap", "frame-gap:x", "min-distance:10,foo=1", "nearest:3"):
        with pytest.raises(ValueError, match="expected frame-gap:K"):
            parse_protocol(bad)


def test_dataset_source_and_pair_cache(tmp_path):
    """A KITTI-format sequence + frame-gap protocol gives the simulator's ground truth; the cache
    returns identical pairs without simulating them again."""
    from lidarreg.data.sim import LidarModel, SimulatedPairs, Simulator, write_kitti_sequence

    sensor = LidarModel("tiny", tuple(TINY_ELEVATIONS), 256, 60.0)
    sim = Simulator(sensor, seed=5)
    write_kitti_sequence(tmp_path / "seq", sim.sequence(8))
    cfg = tiny(tmp_path / "run").override(data={"source": "dataset", "dataset": {
        "kind": "kitti", "root": str(tmp_path / "seq"), "protocol": "frame-gap:5"}})
    trainer = Trainer(cfg, progress=False)
    assert len(trainer.pairs) == 3  # 0->5, 1->6, 2->7
    src, tgt, T = trainer.pairs[1]
    frames = sim.sequence(8)
    expected = np.linalg.inv(frames[6][1]) @ frames[1][1]
    np.testing.assert_allclose(T.numpy(), expected, atol=1e-5)
    np.testing.assert_array_equal(src.numpy(), frames[1][0])
    m = trainer.forward_backward(trainer.batch(0), 0)
    assert torch.isfinite(m).all()
    with pytest.raises(ConfigError, match=r"FrameGap\(k=50\) gives no pairs"):
        Trainer(cfg.override(data={"dataset": {"protocol": "frame-gap:50"}}), progress=False)
    with pytest.raises(ConfigError, match="no velodyne folder"):
        Trainer(cfg.override(data={"dataset": {"root": str(tmp_path / "nothing")}}), progress=False)

    # the scan cache: a scan simulated once serves every gap and every later dataset
    calls = []

    class Counting(SimulatedPairs):
        def _simulator(self, w):
            calls.append(w)
            return super()._simulator(w)

    first = Counting(sensor, 10, seed=1, length=4, cache_dir=tmp_path / "cache").pair(2)
    n = len(calls)
    assert n >= 1
    again = Counting(sensor, 10, seed=1, length=4, cache_dir=tmp_path / "cache").pair(2)
    assert len(calls) == n and all(torch.equal(a, b) for a, b in zip(first, again))
    plain = SimulatedPairs(sensor, 10, seed=1, length=4).pair(2)
    assert all(torch.equal(a, b) for a, b in zip(first, plain))
    assert not list((tmp_path / "cache").rglob("*.tmp*"))


def test_checkpoint_writes_are_atomic(tmp_path, monkeypatch):
    path = tmp_path / "ck" / "last.pt"
    save_checkpoint({"step": 1, "w": torch.ones(3)}, path)

    def broken(obj, f, *a, **k):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({"step": 2, "w": torch.zeros(3)}, path)
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1 and list(path.parent.iterdir()) == [path]
    path.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable training checkpoint"):
        load_checkpoint(path)


# ------------------------------------------------------------------------- training
def test_training_lowers_the_loss(tmp_path):
    cfg = tiny(tmp_path / "run").override(data={"simulator": {"length": 4}, "augment": {"enabled": False, "swap": 0.0}},
                                          schedule={"steps": 30}, logging={"every": 5},
                                          checkpoint={"every": 1000})
    result = Trainer(cfg, progress=False).fit()
    recs = records(tmp_path / "run")
    assert [r["step"] for r in recs] == [5, 10, 15, 20, 25, 30] and result.finished
    first, last = recs[0], recs[-1]
    # seeded: the loss falls by more than a fifth in 30 steps on the fixed pairs
    assert last["loss"] < 0.8 * first["loss"], (first["loss"], last["loss"])
    assert last["rte_m"] < first["rte_m"]
    assert last["k_t"] > first["k_t"]  # the learnable loss weights train too
    # the export is what recipes.load_model reads, with the trained weights
    model = recipes.load_model(result.export)
    trained = load_checkpoint(result.checkpoint)["model"]
    assert all(torch.equal(v, trained[k]) for k, v in model.state_dict().items())
    assert (tmp_path / "run" / "config.yaml").exists() and load_config(tmp_path / "run" / "config.yaml") == cfg


def test_resume_after_a_kill_is_bit_exact(tmp_path):
    """4 steps uninterrupted == 2 steps (a chunk, --max-steps 2) + resume killed with SIGKILL after
    step 3 + resume to the end: the same logged losses, weights and Adam state, bit for bit."""
    cfg = tiny(tmp_path / "unused")
    dump_config(cfg, tmp_path / "train.yaml")
    a, b = tmp_path / "a", tmp_path / "b"
    common = [str(tmp_path / "train.yaml"), "--no-progress"]
    ref = lidarreg_cli("train", *common, "--out", str(a))  # runs alongside the chunks below
    chunk = lidarreg_cli("train", *common, "--out", str(b), "--max-steps", "2")
    out, err = chunk.communicate(timeout=300)
    assert chunk.returncode == 0, err
    assert "step 2/4: stopped (max_steps)" in out and load_checkpoint(b / "checkpoints" / "last.pt")["step"] == 2

    victim = lidarreg_cli("train", *common, "--out", str(b), "--resume")
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and victim.poll() is None:
        if any(r.get("step") == 3 for r in _safe_records(b)):
            victim.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    victim.communicate(timeout=60)
    assert victim.returncode == -signal.SIGKILL, "the resumed run finished before it could be killed"
    assert load_checkpoint(b / "checkpoints" / "last.pt")["step"] == 2  # the kill came between checkpoints
    assert [r["step"] for r in records(b)] == [1, 2, 3]  # step 3 was logged, then lost

    final = lidarreg_cli("train", *common, "--out", str(b), "--resume")
    out, err = final.communicate(timeout=300)
    assert final.returncode == 0, err
    out_ref, err_ref = ref.communicate(timeout=300)
    assert ref.returncode == 0, err_ref

    ra, rb = records(a), records(b)
    assert [r["step"] for r in rb] == [1, 2, 3, 4] and ra == rb  # every logged value, exactly
    ca, cb = load_checkpoint(a / "checkpoints" / "last.pt"), load_checkpoint(b / "checkpoints" / "last.pt")
    assert ca["step"] == cb["step"] == 4
    for k in ca["model"]:
        assert torch.equal(ca["model"][k], cb["model"][k]), k
    sa, sb = ca["optimizer"]["state"], cb["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for k in sa:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[k][name], sb[k][name]), (k, name)
    assert ca["scheduler"] == cb["scheduler"]
    ma, mb = recipes.load_model(a / "model.safetensors"), recipes.load_model(b / "model.safetensors")
    for (ka, va), (kb, vb) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka
    # the run folder refuses a second start, and --resume of a finished run only re-exports
    again = lidarreg_cli("train", *common, "--out", str(b))
    _, err = again.communicate(timeout=300)
    assert again.returncode == 2 and "already holds a run (checkpoint at step 4); pass --resume" in err


def _safe_records(run_dir: Path) -> list[dict]:
    try:
        text = (run_dir / "metrics.jsonl").read_text()
    except FileNotFoundError:
        return []
    out = []
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


def _ddp_worker(rank: int, world: int, port: int, cfg_dict: dict, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    trainer = Trainer(TrainConfig.from_dict(cfg_dict), run_dir=Path(out) / f"rank{rank}", progress=False)
    try:
        assert trainer.world_size == world and trainer.rank == rank
        batch = trainer.batch(0)
        metrics = trainer.forward_backward(batch, 0)
        grads = {n: p.grad.detach().clone() for n, p in trainer.model.named_parameters()}
        torch.save({"grads": grads, "metrics": metrics, "n": len(batch[0])}, Path(out) / f"grads{rank}.pt")
    finally:
        trainer.close()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_gradients_equal_one_process_on_the_combined_batch(tmp_path):
    """2 gloo processes with 1 pair each == 1 process with both pairs (gradients to 1e-6).

    Stochastic depth is off (``drop_path: 0``): its per-sample draws come from each rank's own
    generator, so with it the two runs would drop different blocks."""
    import torch.multiprocessing as mp

    cfg = tiny(tmp_path / "run")
    mp.start_processes(_ddp_worker, args=(2, _free_port(), cfg.to_dict(), str(tmp_path)), nprocs=2, join=True,
                       start_method="spawn")
    single = Trainer(cfg, progress=False)
    batch = single.batch(0)
    assert len(batch[0]) == 2
    metrics = single.forward_backward(batch, 0)
    ref = {n: p.grad for n, p in single.model.named_parameters()}
    parts = [torch.load(tmp_path / f"grads{r}.pt") for r in range(2)]
    assert [p["n"] for p in parts] == [1, 1]
    assert max(float(g.abs().max()) for g in ref.values()) > 1.0  # real gradients
    for name, g in ref.items():
        # all-reduced: the ranks hold the same gradients, bit for bit
        assert torch.equal(parts[0]["grads"][name], parts[1]["grads"][name]), name
        # float32 sums in another order: 1e-6 relative to the largest entry of the tensor (at least 1)
        tol = 1e-6 * max(1.0, float(g.abs().max()))
        torch.testing.assert_close(parts[0]["grads"][name], g, rtol=0.0, atol=tol, msg=name)
    # the two ranks' losses average to the combined batch's
    loss = METRICS.index("loss")
    assert (float(parts[0]["metrics"][loss]) + float(parts[1]["metrics"][loss])) / 2 == pytest.approx(
        float(metrics[loss]), rel=1e-6)


def test_chunks_stop_cleanly_by_time_and_by_signal(tmp_path):
    """--max-minutes and SIGTERM stop after the current step with a checkpoint and an export;
    the data comes from a DataLoader worker here."""
    cfg = tiny(tmp_path / "run").override(data={"num_workers": 1}, schedule={"steps": 10},
                                          checkpoint={"every": 100})
    result = Trainer(cfg, progress=False).fit(max_minutes=0.0)
    assert (result.step, result.stopped_by, result.finished) == (1, "max_minutes", False)
    assert load_checkpoint(result.checkpoint)["step"] == 1 and recipes.load_model(result.export) is not None

    trainer = Trainer(cfg, resume=True, progress=False)
    assert trainer.step == 1
    step = trainer.train_step

    def step_then_signal(batch):
        out = step(batch)
        if trainer.step == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    trainer.train_step = step_then_signal
    before = signal.getsignal(signal.SIGTERM)
    result = trainer.fit()
    assert (result.step, result.stopped_by) == (3, "signal")
    assert load_checkpoint(result.checkpoint)["step"] == 3 and signal.getsignal(signal.SIGTERM) is before
    assert [r["step"] for r in records(tmp_path / "run")] == [1, 2, 3]


def test_torchrun_two_processes(tmp_path):
    """``torchrun --nproc_per_node=2 -m lidarreg train``: gloo DDP, rank 0 alone logs and writes;
    the logged losses are those of one process on the whole batch."""
    cfg = tiny(tmp_path / "ddp").override(schedule={"steps": 2})
    dump_config(cfg, tmp_path / "c.yaml")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
                           "--master_addr=127.0.0.1", f"--master_port={_free_port()}",
                           "-m", "lidarreg", "train", str(tmp_path / "c.yaml"), "--no-progress", "--json"],
                          cwd=ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)  # one JSON document: rank 1 prints nothing
    assert result["finished"] and result["step"] == 2
    state = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.pt")
    assert state["sampler"]["world_size"] == 2 and len(state["rng"]) == 2
    single = Trainer(cfg.override(checkpoint={"dir": str(tmp_path / "single")}), progress=False)
    single.fit()
    ddp, one = records(tmp_path / "ddp"), records(tmp_path / "single")
    assert [r["step"] for r in ddp] == [1, 2]
    for a, b in zip(ddp, one):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5) and a["rte_m"] == pytest.approx(b["rte_m"], rel=1e-5)


def test_missing_tensorboard_warns_and_logs_json(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails
    cfg = tiny(tmp_path / "run").override(logging={"tensorboard": True}, schedule={"steps": 1})
    with pytest.warns(UserWarning, match="tensorboard is not installed"):
        Trainer(cfg, progress=False).fit()
    assert [r["step"] for r in records(tmp_path / "run")] == [1]
    assert not (tmp_path / "run" / "tensorboard").exists()


def test_tensorboard_scalars(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = tiny(tmp_path / "run").override(logging={"tensorboard": True}, checkpoint={"every": 2})
    crashing = Trainer(cfg, progress=False)
    step = crashing.train_step

    def crash_in_step_4(batch):
        if crashing.step == 3:
            raise RuntimeError("power cut")  # step 3 logged, the last checkpoint is step 2's
        return step(batch)

    crashing.train_step = crash_in_step_4
    with pytest.raises(RuntimeError, match="power cut"):
        crashing.fit()
    assert [r["step"] for r in records(tmp_path / "run")] == [1, 2, 3]
    Trainer(cfg, resume=True, progress=False).fit()  # from step 2: step 3 is logged again
    acc = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    acc.Reload()
    loss = acc.Scalars("train/loss")
    assert [e.step for e in loss] == [1, 2, 3, 4]  # the dead run's step 3 purged
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in records(tmp_path / "run")])
    assert {"train/lr", "train/grad_norm", "train/rte_m", "train/loss_level0"} <= set(acc.Tags()["scalars"])


def test_bf16_autocast_step_on_cpu(tmp_path):
    """The AMP path of the trainer, forced onto the CPU (the trainer itself uses AMP on CUDA only)."""
    trainer = Trainer(tiny(tmp_path / "run"), progress=False)
    trainer.amp_dtype = torch.bfloat16
    m = trainer.forward_backward(trainer.batch(0), 0)
    assert torch.isfinite(m).all()


def test_amp_is_off_on_cpu(tmp_path):
    with pytest.warns(UserWarning, match="AMP is used on CUDA only"):
        trainer = Trainer(tiny(tmp_path / "run").override(runtime={"amp": "bf16"}), progress=False)
    assert trainer.amp_dtype is None and trainer.scaler is None


# ------------------------------------------------------------------------------- CLI
def test_cli_help_and_dump_config(tmp_path):
    from typer.testing import CliRunner

    from lidarreg.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["train", "--help"])
    assert res.exit_code == 0 and "Example: lidarreg train configs/" in res.output
    res = runner.invoke(app, ["train", "--dump-config", "--model", "regformer_pp_nuscenes"])
    assert res.exit_code == 0, res.output
    (tmp_path / "d.yaml").write_text(res.output)
    assert load_config(tmp_path / "d.yaml") == default_config("regformer_pp_nuscenes")
    # a config completed with --set, dumped
    (tmp_path / "p.yaml").write_text("schedule: {steps: 7}\n")
    res = runner.invoke(app, ["train", str(tmp_path / "p.yaml"), "--set", "optim.lr=2e-4", "--dump-config"])
    assert res.exit_code == 0, res.output
    (tmp_path / "q.yaml").write_text(res.output)
    q = load_config(tmp_path / "q.yaml")
    assert (q.schedule.steps, q.optim.lr) == (7, 2e-4)


@pytest.mark.parametrize("text, args, message", [
    ("optim: {lrr: 1}\n", [], "error: train config: unknown key optim.lrr in optim; valid keys: lr, betas"),
    ("optim: {lr: fast}\n", [], "error: train config: optim.lr must be a number, got 'fast'"),
    ("model: [1, 2\n", [], "error: train config:"),
])
def test_cli_user_errors_in_process(tmp_path, text, args, message):
    from typer.testing import CliRunner

    from lidarreg.cli import UserError, app

    (tmp_path / "c.yaml").write_text(text)
    res = CliRunner().invoke(app, ["train", str(tmp_path / "c.yaml"), *args])
    assert isinstance(res.exception, UserError)
    assert f"error: {res.exception}".startswith(message) and "\n" not in str(res.exception)


def test_cli_user_errors_exit_2_with_one_line(tmp_path):
    (tmp_path / "c.yaml").write_text("optim:\n  lrr: 1\n")
    proc = lidarreg_cli("train", str(tmp_path / "c.yaml"))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "Traceback" not in err
    assert err.strip().splitlines() == [
        "error: train config: unknown key optim.lrr in optim; valid keys: lr, betas, eps, weight_decay, grad_clip_norm, "
        "train_only"]


def test_cli_errors_for_missing_files_and_resume(tmp_path):
    from typer.testing import CliRunner

    from lidarreg.cli import UserError, app

    runner = CliRunner()
    res = runner.invoke(app, ["train", str(tmp_path / "none.yaml")])
    assert isinstance(res.exception, UserError) and "config file not found" in str(res.exception)
    res = runner.invoke(app, ["train"])
    assert isinstance(res.exception, UserError) and "missing CONFIG.yaml" in str(res.exception)
    dump_config(tiny(tmp_path / "run"), tmp_path / "c.yaml")
    res = runner.invoke(app, ["train", str(tmp_path / "c.yaml"), "--resume"])
    assert isinstance(res.exception, UserError) and "nothing to resume" in str(res.exception)
    res = runner.invoke(app, ["train", str(tmp_path / "c.yaml"), "--set", "data.batch_size=32"])
    assert isinstance(res.exception, UserError) and "16 pairs, fewer than data.batch_size (32)" in str(res.exception)


# ------------------------------------------------------------- curriculum, swap, validation
class _FakePairs(torch.utils.data.Dataset):
    """Pairs whose content tells what was asked: T's translation is (index, gap, +-1)."""

    def __init__(self) -> None:
        self.calls = []

    def __len__(self) -> int:
        return 8

    def pair(self, i, gap=None, *, reverse=False):
        self.calls.append((i, gap, reverse))
        T = torch.eye(4)
        T[:3, 3] = torch.tensor([float(i), float(gap or 0), 1.0])
        src, tgt = torch.full((5, 4), float(i)), torch.full((7, 4), -1.0)
        if reverse:
            return tgt, src, torch.linalg.inv(T)
        return src, tgt, T


def test_stages_and_swap_follow_the_step():
    from lidarreg.train import AugmentConfig, AugmentedPairs, PairKey, StageConfig, stage_at

    stages = (StageConfig(step=0, frame_gap=(1, 3), max_yaw_deg=5.0), StageConfig(step=10, frame_gap=7),
              StageConfig(step=20, max_yaw_deg=30.0))
    assert stage_at(stages, 5) == {"frame_gap": (1, 3), "max_yaw_deg": 5.0}
    assert stage_at(stages, 25) == {"frame_gap": 7, "max_yaw_deg": 30.0}
    assert stage_at((StageConfig(step=3, frame_gap=2),), 1) == {}
    pairs = _FakePairs()
    aug = AugmentedPairs(pairs, AugmentConfig(enabled=False, swap=0.5), stages, start=5)
    seeds = [np.random.SeedSequence([1, k]) for k in range(200)]
    early = [aug[PairKey(k % 8, s, 0)] for k, s in enumerate(seeds)]  # schedule step 5: gaps 1..3
    gaps = {c[1] for c in pairs.calls}
    assert gaps == {1, 2, 3}
    reversed_ = sum(c[2] for c in pairs.calls)
    assert 70 < reversed_ < 130  # p = 0.5
    # a swapped pair is the same motion seen the other way: the source is the old target, T inverted
    for (src, tgt, T), (i, gap, rev) in zip(early, pairs.calls):
        fwd = torch.eye(4)
        fwd[:3, 3] = torch.tensor([float(i), float(gap), 1.0])
        assert torch.allclose(T, torch.linalg.inv(fwd) if rev else fwd)
        assert src.shape[0] == (7 if rev else 5)
    pairs.calls.clear()
    aug[PairKey(0, seeds[0], 5)]  # schedule step 10: the second stage
    assert pairs.calls[0][1] == 7
    # the same key gives the same pair (a pure function of seed and step)
    a, b = aug[PairKey(3, seeds[7], 2)], aug[PairKey(3, seeds[7], 2)]
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    # stage checks
    with pytest.raises(ConfigError, match=r"schedule.stages\[1\].step: stages must be in increasing step order"):
        TrainConfig.from_dict({"schedule": {"stages": [{"step": 5}, {"step": 5}]}})
    with pytest.raises(ConfigError, match=r"data.augment.swap"):
        TrainConfig.from_dict({"data": {"augment": {"swap": 1.5}}})
    with pytest.raises(ConfigError, match=r"unknown key schedule.stages\[0\].gap"):
        TrainConfig.from_dict({"schedule": {"stages": [{"gap": 5}]}})


def test_swapped_simulated_pairs_are_the_inverse_motion():
    from lidarreg.data.sim import LidarModel, SimulatedPairs

    pairs = SimulatedPairs(LidarModel("tiny", tuple(TINY_ELEVATIONS), 256, 60.0), 4, seed=2, length=4)
    s, t, T = pairs.pair(1)
    s2, t2, T2 = pairs.pair(1, reverse=True)
    assert torch.equal(s, t2) and torch.equal(t, s2)
    assert torch.allclose(T2.double() @ T.double(), torch.eye(4, dtype=torch.float64), atol=1e-5)
    s3, t3, T3 = pairs.pair(1, gap=2)
    assert torch.equal(s3, s) and not torch.equal(t3, t)
    with pytest.raises(ValueError, match="gap must be an int >= 1"):
        pairs.pair(1, gap=0)


def test_schedule_continues_from_the_init_checkpoint(tmp_path):
    first = Trainer(tiny(tmp_path / "a", schedule={"steps": 2, "decay_steps": 3}), progress=False)
    result = first.fit()
    from safetensors import safe_open

    with safe_open(str(result.export), framework="pt") as f:
        assert f.metadata()["schedule_step"] == "2"
    cfg = tiny(tmp_path / "b", model={"init": str(result.export)}, schedule={"steps": 2, "decay_steps": 3})
    second = Trainer(cfg, progress=False)
    assert second.schedule_start == 2
    # lr of the run's step 1 is that of schedule step 3: one decay
    second.fit(max_steps=2)
    rec = records(tmp_path / "b")
    assert rec[0]["lr"] == pytest.approx(learning_rate(2, cfg)) and rec[1]["lr"] == pytest.approx(learning_rate(3, cfg))
    assert learning_rate(3, cfg) < learning_rate(2, cfg)
    explicit = Trainer(tiny(tmp_path / "c", model={"init": str(result.export)}, schedule={"start": 0}), progress=False)
    assert explicit.schedule_start == 0


def test_partial_init_loads_what_fits(tmp_path):
    base = Trainer(tiny(tmp_path / "a", schedule={"steps": 1}), progress=False).fit()
    kabsch = {"name": "regformer_pp_kitti_kabsch", "overrides": TINY["model"]["overrides"], "init": str(base.export)}
    with pytest.raises(ConfigError, match="does not fit model regformer_pp_kitti_kabsch"):
        Trainer(tiny(tmp_path / "b", model=kabsch), progress=False)
    with pytest.warns(UserWarning, match=r"initialised afresh: pose_head.confidence.bias"):
        t = Trainer(tiny(tmp_path / "c", model={**kabsch, "init_partial": True}), progress=False)
    ref = recipes.load_model(base.export).state_dict()
    own = t.model.state_dict()
    assert torch.equal(own["refiner.head.0.fc_t.weight"], ref["refiner.head.0.fc_t.weight"])


class _Oracle(torch.nn.Module):
    """Returns the ground truth of each pair (looked up by its point count), or the identity."""

    def __init__(self, truth, identity=False):
        super().__init__()
        self.truth, self.identity = truth, identity
        self.w = torch.nn.Parameter(torch.zeros(()))

    @property
    def device(self):
        return torch.device("cpu")

    def forward(self, src, tgt, init_pose=None):
        T = torch.stack([torch.eye(4) if self.identity else torch.as_tensor(self.truth[(len(s), len(t))]).float()
                         for s, t in zip(src, tgt)])
        return type("Out", (), {"transform": T, "transforms": [T, T]})()


def test_validation_scores_and_keeps_the_best(tmp_path):
    from lidarreg.data.sim import LidarModel
    from lidarreg.train import ValidationConfig
    from lidarreg.train.validation import Validator

    sensor = LidarModel("tiny", tuple(TINY_ELEVATIONS), 256, 60.0)
    v = Validator(ValidationConfig(every=1, seeds=(2000, 2001), pairs_per_seed=2, gap=10), sensor, tmp_path / "cache")
    pairs = v.pairs()
    assert len(pairs) == 8 and [p[3] for p in pairs[:2]] == ["forward", "reverse"]
    assert np.allclose(pairs[0][2] @ pairs[1][2], np.eye(4), atol=1e-9)
    assert np.linalg.norm(pairs[0][2][:3, 3]) > 2  # the drive moved
    truth = {(len(s), len(t)): T for s, t, T, _ in pairs}
    good = v(_Oracle(truth))
    assert good["rr"] == 1.0 and good["rte_mean_all"] < 1e-5 and good["corr_x"] == pytest.approx(1.0)
    bad = v(_Oracle(truth, identity=True))
    t = np.stack([p[2][:3, 3] for p in pairs])
    assert bad["rte_mean_all"] == pytest.approx(np.linalg.norm(t, axis=1).mean(), rel=1e-5)
    assert bad["corr_x"] is None and bad["constant_rte"] == pytest.approx(
        np.linalg.norm(t - t.mean(0), axis=1).mean())
    # cached: a second validator reads the same scans
    again = Validator(ValidationConfig(every=1, seeds=(2000, 2001), pairs_per_seed=2, gap=10), sensor,
                      tmp_path / "cache").pairs()
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(pairs, again))

    # in a run: records in metrics.jsonl, the best model exported
    cfg = tiny(tmp_path / "run", schedule={"steps": 2},
               validation={"every": 1, "seeds": [2000], "pairs_per_seed": 1, "cache_dir": str(tmp_path / "cache")})
    Trainer(cfg, progress=False).fit()
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    vals = [r for r in lines if "val" in r]
    assert [r["step"] for r in vals] == [0, 1, 2]  # the start of the learning curve, then every step
    for key in ("rr", "rte_l3", "rre_l0", "constant_rte", "inject_rr", "rr_forward", "rr_reverse", "rte_mean_all_reverse",
                "rre_mean_all_forward"):
        assert key in vals[0]["val"]
    from lidarreg.evaluation.plots import plot_learning_curves
    from lidarreg.train.validation import read_validation

    recs = read_validation(tmp_path / "run")
    assert [r["step"] for r in recs] == [0, 1, 2] and recs[0]["rr"] == vals[0]["val"]["rr"]
    png = plot_learning_curves({"tiny": recs}, tmp_path / "curve.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    with pytest.raises(ValueError, match="at least one run"):
        plot_learning_curves({"empty": []}, tmp_path / "none.png")
    best = json.loads((tmp_path / "run" / "best.json").read_text())
    assert best["step"] in (0, 1, 2) and recipes.load_model(tmp_path / "run" / "best.safetensors") is not None
    with pytest.raises(ConfigError, match="must not contain the training seed"):
        TrainConfig.from_dict({"validation": {"every": 5, "seeds": [0, 1]}})


def test_best_key_weighs_rotation_and_translation():
    from lidarreg.train.validation import best_key, is_better

    a = {"rr": 1.0, "rte_mean_all": 0.18, "rre_mean_all": 0.96}
    b = {"rr": 1.0, "rte_mean_all": 0.17, "rre_mean_all": 1.40}  # better RTE, much worse RRE
    assert is_better(a, b) and not is_better(b, a)
    assert best_key(a)[1] == pytest.approx(-(0.18 / 2 + 0.96 / 5))
    assert is_better({"rr": 0.9, "rte_mean_all": 5.0, "rre_mean_all": 9.0}, {"rr": 0.8, "rte_mean_all": 0.1, "rre_mean_all": 0.1})
    assert is_better(a, None) and best_key({"rr": None})[1] == float("-inf")


def test_offset_injection_measures_what_the_refiner_corrects(tmp_path):
    from lidarreg.geometry import se3_from_qt
    from lidarreg.data.sim import LidarModel
    from lidarreg.train import ValidationConfig
    from lidarreg.train.validation import INJECT_OFFSET, Validator

    class _Holds(torch.nn.Module):  # a network whose refiner changes nothing: it returns its start
        def forward(self, src, tgt, init_pose=None):
            T = se3_from_qt(*init_pose) if init_pose is not None else torch.eye(4).expand(len(src), 4, 4)
            return type("Out", (), {"transform": T, "transforms": [T, T]})()

    sensor = LidarModel("tiny", tuple(TINY_ELEVATIONS), 256, 60.0)
    v = Validator(ValidationConfig(every=1, seeds=(2000,), pairs_per_seed=2, gap=10), sensor, tmp_path / "cache")
    res = v(_Holds())
    assert res["inject_rte_mean_all"] < 1e-4 and res["inject_rre_mean_all"] < 0.05
    assert res["inject_offset_rte_mean_all"] == pytest.approx(math.hypot(*INJECT_OFFSET[:2]), abs=1e-3)
    assert res["inject_offset_rre_mean_all"] == pytest.approx(INJECT_OFFSET[2], abs=0.05)


def test_resume_accepts_fields_the_network_gained_and_names_changed_ones(tmp_path):
    from lidarreg.train.trainer import save_checkpoint

    cfg = tiny(tmp_path / "run", schedule={"steps": 4})
    result = Trainer(cfg, progress=False).fit(max_minutes=0.0)
    state = load_checkpoint(result.checkpoint)
    kwargs = json.loads(state["model_kwargs"])
    # a checkpoint of before the network gained a field (at its default now): resumes, warns
    older = dict(kwargs)
    older.pop("refine_start_noise")
    save_checkpoint({**state, "model_kwargs": json.dumps(older)}, result.checkpoint)
    with pytest.warns(UserWarning, match="gained fields since.*refine_start_noise"):
        assert Trainer(cfg, resume=True, progress=False).step == result.step
    # a field whose value differs: refused, by name
    other = {**kwargs, "output_level": 2}
    save_checkpoint({**state, "model_kwargs": json.dumps(other)}, result.checkpoint)
    with pytest.raises(ConfigError, match="output_level: 2 -> 0"):
        Trainer(cfg, resume=True, progress=False)


def test_train_only_trains_the_named_part_over_a_frozen_rest(tmp_path):
    """optim.train_only = [refiner]: the refiner's weights move, every other weight stays bit for
    bit, the frozen parts run in eval mode, and a name of no module is an error that lists them."""
    cfg = tiny(tmp_path / "run", optim={"train_only": ["refiner"]}, schedule={"steps": 2},
               model={**TINY["model"], "overrides": {**TINY["model"]["overrides"], "drop_path": 0.2}})
    trainer = Trainer(cfg, progress=False)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    seen = []
    trainer.model.backbone.register_forward_pre_hook(lambda m, a: seen.append(m.training))
    trainer.fit()
    after = trainer.model.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("refiner.") for k in moved), sorted(moved)[:5]
    assert any(k.startswith("refiner.head.0") for k in moved)
    assert seen and not any(seen)  # the frozen backbone ran in eval mode (no stochastic depth)
    assert all(p.requires_grad == n.startswith("refiner.") for n, p in trainer.model.named_parameters())
    with pytest.raises(ConfigError, match=r"optim.train_only: 'refiners' names no parameters.*backbone"):
        Trainer(tiny(tmp_path / "bad", optim={"train_only": ["refiners"]}), progress=False)
