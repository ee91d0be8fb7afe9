"""The register / eval / odometry / odometry-eval commands: JSON output, plots, user errors without tracebacks."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lidarreg.cli import app

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITTI = DATA / "kitti_hdl64_6frames"
POSES = DATA / "kitti_odometry_poses"
PNG = b"\x89PNG\r\n\x1a\n"

runner = CliRunner()


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found: {path} (the shared data folder sits beside the project root)")
    return path


def invoke(*args: str):
    """Run a command in-process; fail with its output if it fails."""
    result = runner.invoke(app, [str(a) for a in args])
    if result.exit_code != 0:
        raise AssertionError(f"exit {result.exit_code}: {result.output}\n{result.exception!r}")
    return result


def invoke_json(*args: str) -> dict:
    return json.loads(invoke(*args, "--json").stdout)


def user_error(monkeypatch, capsys, *args: str) -> str:
    """Run the real entry point (with the error policy): it must exit 2 with one 'error:' line, no traceback."""
    from lidarreg.cli import main

    monkeypatch.setattr(sys, "argv", ["lidarreg", *map(str, args)])
    with pytest.raises(SystemExit) as info:
        main()
    out, err = capsys.readouterr()
    assert info.value.code == 2, (out, err)
    assert "Traceback" not in out + err
    assert err.startswith("error: ") or "Error" in err, err
    return err


@pytest.fixture(scope="module")
def sim_seq(tmp_path_factory) -> Path:
    """`lidarreg simulate --out DIR --frames 25 --seed 1 --sensor vlp16`."""
    out = tmp_path_factory.mktemp("sim") / "seq"
    invoke("simulate", "--out", out, "--frames", "25", "--seed", "1", "--sensor", "vlp16", "--no-progress")
    return out


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory) -> Path:
    import torch

    import lidarreg
    import recipes

    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti", sensor=lidarreg.Sensor(16, 256, 15.0, -15.0, 60.0),
                                 rows="elevation", ot_iters=5)
    return recipes.save_model(model, tmp_path_factory.mktemp("ckpt") / "small.safetensors")


@pytest.mark.parametrize("command", ["register", "eval", "odometry", "odometry-eval"])
def test_help_has_examples(command):
    out = invoke(command, "--help").output
    assert "Example" in out and "--json" in out


# -------------------------------------------------------------------------------- register
@pytest.mark.real_data
def test_register_real_kitti_pair_with_gicp():
    need(KITTI)
    d = invoke_json("register", KITTI / "000001.bin", KITTI / "000000.bin", "--method", "gicp")
    T = np.array(d["transform"])
    assert T.shape == (4, 4) and d["seconds"] > 0 and d["method"] == "gicp"
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    # the car drives ~0.7 m forward per frame: scan 1's points are ahead in scan 0's frame
    assert 0.4 < T[0, 3] < 1.0 and abs(T[1, 3]) < 0.2


@pytest.mark.real_data
def test_register_text_output():
    need(KITTI)
    out = invoke("register", KITTI / "000001.bin", KITTI / "000000.bin", "--method", "icp").stdout
    rows = [line for line in out.splitlines() if not line.startswith("#")]
    assert len(rows) == 4 and np.array([r.split() for r in rows], float).shape == (4, 4)
    assert "ms" in out


@pytest.mark.real_data
def test_register_with_a_checkpoint(small_checkpoint):
    need(KITTI)
    d = invoke_json("register", KITTI / "000001.bin", KITTI / "000000.bin", "--checkpoint", small_checkpoint)
    T = np.array(d["transform"])
    assert np.all(np.isfinite(T)) and d["method"] == "small.safetensors"
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)


@pytest.mark.real_data
def test_register_kiss_icp():
    need(KITTI)
    pytest.importorskip("kiss_icp", reason="kiss-icp (an optional extra) is not installed")
    T = np.array(invoke_json("register", KITTI / "000001.bin", KITTI / "000000.bin", "--method", "kiss-icp")["transform"])
    assert 0.4 < T[0, 3] < 1.0


def test_register_truncated_and_empty_scans_name_the_file(monkeypatch, capsys, tmp_path, sim_seq):
    good = sim_seq / "velodyne" / "000000.bin"
    trunc = tmp_path / "trunc.bin"
    trunc.write_bytes(good.read_bytes()[:1000])
    err = user_error(monkeypatch, capsys, "register", trunc, good, "--method", "gicp")
    assert "trunc.bin" in err and "truncated" in err
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    err = user_error(monkeypatch, capsys, "register", good, empty, "--method", "gicp")
    assert "empty.bin" in err and "no points" in err
    err = user_error(monkeypatch, capsys, "register", tmp_path / "missing.bin", good, "--method", "gicp")
    assert "missing.bin" in err


def test_register_bad_options(monkeypatch, capsys, sim_seq, tmp_path):
    scan = sim_seq / "velodyne" / "000000.bin"
    assert "unknown method" in user_error(monkeypatch, capsys, "register", scan, scan, "--method", "ndt")
    assert "only one" in user_error(monkeypatch, capsys, "register", scan, scan, "--method", "gicp", "--model", "x")
    assert "checkpoint not found" in user_error(monkeypatch, capsys, "register", scan, scan,
                                                "--checkpoint", tmp_path / "none.safetensors")
    assert "unknown preset" in user_error(monkeypatch, capsys, "register", scan, scan, "--sensor", "hdl1000",
                                          "--model", "regformer_pp_kitti")
    (tmp_path / "bad.safetensors").write_bytes(b"not a checkpoint")
    assert "bad.safetensors" in user_error(monkeypatch, capsys, "register", scan, scan,
                                           "--checkpoint", tmp_path / "bad.safetensors")


def test_register_default_needs_the_bundled_weights(monkeypatch, capsys, sim_seq):
    import recipes

    try:
        recipes.pretrained_path()
    except FileNotFoundError:
        scan = sim_seq / "velodyne" / "000000.bin"
        err = user_error(monkeypatch, capsys, "register", scan, scan)
        assert "bundled weights" in err and "--method gicp" in err
    else:
        pytest.skip("the bundled weights exist (running them on CPU is not a unit test)")


def test_entry_point_subprocess_has_no_traceback(tmp_path):
    trunc = tmp_path / "scan.bin"
    trunc.write_bytes(b"\0" * 17)
    proc = subprocess.run([sys.executable, "-m", "lidarreg", "register", str(trunc), str(trunc), "--method", "gicp"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "scan.bin" in proc.stderr and "truncated" in proc.stderr


# ------------------------------------------------------------------------------------ eval
def test_eval_json_on_a_simulated_sequence(sim_seq, tmp_path):
    plot, csv = tmp_path / "recall.png", tmp_path / "pairs.csv"
    d = invoke_json("eval", "--data", sim_seq, "--protocol", "consecutive", "--method", "gicp", "--no-progress",
                    "--plot", plot, "--per-pair", csv)
    for k in ("pairs", "rr", "rte_mean_success", "rre_mean_success", "rte_mean_all", "rre_mean_all", "ms_per_pair"):
        assert k in d, k
    assert d["pairs"] == 24 and d["rr"] == 1.0 and 0 < d["rte_mean_all"] < 0.1 and d["rre_mean_all"] < 0.5
    assert d["ms_per_pair"] > 0 and list(d["per_sequence"]) == ["seq"]
    assert plot.read_bytes()[:8] == PNG
    rows = csv.read_text().splitlines()
    assert len(rows) == 25 and rows[0].startswith("sequence,source,target,rte_m,rre_deg")


def test_eval_thresholds_and_text_report(sim_seq):
    d = invoke_json("eval", "--data", sim_seq, "--protocol", "frame-gap:2", "--method", "gicp", "--no-progress",
                    "--rte", "0.001", "--rre", "5")
    assert d["rr"] == 0.0 and d["rte_threshold"] == 0.001 and d["rte_mean_success"] is None
    assert d["rte_mean_all"] is not None
    out = invoke("eval", "--data", sim_seq, "--protocol", "frame-gap:2", "--method", "gicp", "--no-progress",
                 "--limit", "3").stdout
    assert "pairs: 3" in out and "over successful pairs" in out and "over all pairs" in out and "ms per pair" in out


def test_eval_a_checkpoint(sim_seq, small_checkpoint):
    d = invoke_json("eval", "--data", sim_seq, "--protocol", "frame-gap:10", "--checkpoint", small_checkpoint,
                    "--limit", "2", "--no-progress", "--warmup", "0")
    assert d["pairs"] == 2 and d["method"] == "small.safetensors" and d["invalid"] == 0


def test_eval_hregnet_list_on_a_kitti_root(sim_seq, tmp_path):
    from lidarreg.data.datasets import KITTIOdometry
    from lidarreg.data.pairs import FrameGap

    root = tmp_path / "kitti"
    (root / "sequences").mkdir(parents=True)
    (root / "poses").mkdir()
    (root / "sequences" / "08").symlink_to(sim_seq, target_is_directory=True)
    (root / "poses" / "08.txt").symlink_to(sim_seq / "poses.txt")
    pairs = FrameGap(1).pairs(KITTIOdometry(sim_seq))
    lst = tmp_path / "kitti_08.txt"
    lst.write_text("".join(f"{p.source_index} {p.target_index} " + " ".join(repr(float(x)) for x in p.T_source_to_target[:3].ravel()) + "\n"
                           for p in pairs))
    d = invoke_json("eval", "--data", root, "--protocol", f"list:{lst}", "--method", "gicp", "--no-progress")
    assert d["pairs"] == 24 and list(d["per_sequence"]) == ["08"] and d["rr"] == 1.0
    d = invoke_json("eval", "--data", root, "--sequence", "08", "--protocol", "frame-gap:1", "--method", "gicp",
                    "--no-progress", "--limit", "2")
    assert d["pairs"] == 2


@pytest.mark.real_data
def test_eval_published_lists_need_the_kitti_scans(monkeypatch, capsys, sim_seq):
    lst = need(DATA / "pair_lists" / "geotransformer_kitti_test.pkl")
    err = user_error(monkeypatch, capsys, "eval", "--data", sim_seq, "--protocol", f"list:{lst}", "--method", "gicp",
                     "--no-progress")
    assert "08, 09, 10" in err
    lst = need(DATA / "pair_lists" / "hregnet_kitti_08.txt")
    err = user_error(monkeypatch, capsys, "eval", "--data", sim_seq, "--protocol", f"list:{lst}", "--method", "gicp",
                     "--no-progress")
    assert "25 scans" in err


def test_eval_user_errors(monkeypatch, capsys, sim_seq, tmp_path):
    base = ["eval", "--no-progress", "--method", "gicp"]
    assert "unknown protocol" in user_error(monkeypatch, capsys, *base, "--data", sim_seq, "--protocol", "every:3")
    assert "no such folder" in user_error(monkeypatch, capsys, *base, "--data", tmp_path / "nope")
    assert "not a KITTI sequence" in user_error(monkeypatch, capsys, *base, "--data", tmp_path)
    assert "positive" in user_error(monkeypatch, capsys, *base, "--data", sim_seq, "--rte", "0")
    assert "no pairs" in user_error(monkeypatch, capsys, *base, "--data", sim_seq, "--protocol", "frame-gap:50")
    assert "pair list not found" in user_error(monkeypatch, capsys, *base, "--data", sim_seq, "--protocol", "list:x.txt")
    bad = tmp_path / "list.txt"
    bad.write_text("0 1 2 3\n")
    assert "line 1" in user_error(monkeypatch, capsys, *base, "--data", sim_seq, "--protocol", f"list:{bad}")


# -------------------------------------------------------------------------------- odometry
def test_odometry_then_odometry_eval(sim_seq, tmp_path):
    out, plot = tmp_path / "est" / "poses.txt", tmp_path / "traj.png"
    d = invoke_json("odometry", sim_seq, "--method", "gicp", "--out", out, "--plot", plot, "--no-progress")
    assert d["frames"] == 25 and d["frame"] == "camera" and d["ms_per_frame"] > 0
    assert d["segments"] == 0 and d["t_rel"] is None  # 33 m: shorter than the 100 m segments
    assert d["ate"] < 0.5 and plot.read_bytes()[:8] == PNG
    est = np.loadtxt(out)
    gt = np.loadtxt(sim_seq / "poses.txt")
    assert est.shape == gt.shape == (25, 12)
    np.testing.assert_allclose(est[0], gt[0], atol=1e-9)  # both start at the identity, in the camera frame
    assert np.linalg.norm(est[-1, [3, 7, 11]] - gt[-1, [3, 7, 11]]) < 1.0
    e = invoke_json("odometry-eval", "--gt", sim_seq / "poses.txt", "--est", out)
    assert e["frames"] == 25 and e["segments"] == 0 and e["ate"] == pytest.approx(d["ate"])
    lidar = tmp_path / "lidar.txt"
    assert invoke_json("odometry", sim_seq, "--method", "gicp", "--out", lidar, "--frame", "lidar", "--limit", "3",
                       "--no-progress")["frame"] == "lidar"
    assert np.loadtxt(lidar).shape == (3, 12)


def test_odometry_kiss_icp(sim_seq, tmp_path):
    pytest.importorskip("kiss_icp", reason="kiss-icp (an optional extra) is not installed")
    d = invoke_json("odometry", sim_seq, "--method", "kiss-icp", "--out", tmp_path / "k.txt", "--no-progress")
    assert d["method"] == "kiss-icp" and d["frames"] == 25 and d["ate"] < 0.5


def test_odometry_user_errors(monkeypatch, capsys, sim_seq, tmp_path):
    err = user_error(monkeypatch, capsys, "odometry", tmp_path / "nope", "--out", tmp_path / "o.txt", "--method", "gicp")
    assert "no such folder" in err
    err = user_error(monkeypatch, capsys, "odometry", sim_seq, "--out", tmp_path / "o.txt", "--method", "gicp",
                     "--frame", "world")
    assert "--frame" in err
    err = user_error(monkeypatch, capsys, "odometry", sim_seq, "--out", tmp_path / "o.txt", "--method", "gicp",
                     "--sequence", "09")
    assert "KITTI root" in err


# ---------------------------------------------------------------------------------- refine
class OffsetNetwork:
    """Stands in for the bundled weights: every pair's ground truth moved by 1 m along x."""

    def __init__(self, seq: Path) -> None:
        from lidarreg.data.datasets import KITTIOdometry

        ds = KITTIOdometry(seq)
        self.poses = ds.poses
        self.frame = {self.key(ds[i].points): i for i in range(len(ds))}

    @staticmethod
    def key(points) -> bytes:
        return np.ascontiguousarray(np.asarray(points)[:5, :3], dtype=np.float32).tobytes()

    def truth(self, i: int, j: int) -> np.ndarray:
        from lidarreg.data.pairs import relative_transform

        return relative_transform(self.poses[i], self.poses[j])

    def register(self, source, target):
        T = self.truth(self.frame[self.key(source)], self.frame[self.key(target)])
        T[0, 3] += 1.0
        return T


@pytest.fixture
def offset_network(monkeypatch, sim_seq) -> OffsetNetwork:
    """The default pretrained weights (``lidarreg.models.load_pretrained()``) are an
    :class:`OffsetNetwork` of the simulated drive."""
    from lidarreg.models import registry

    net = OffsetNetwork(sim_seq)
    monkeypatch.setattr(registry, "load_pretrained", lambda *args, **kwargs: net)
    return net


def test_register_refine_gicp_polishes_the_networks_estimate(offset_network, sim_seq):
    v = sim_seq / "velodyne"
    gt = offset_network.truth(5, 0)
    alone = invoke_json("register", v / "000005.bin", v / "000000.bin")
    polished = invoke_json("register", v / "000005.bin", v / "000000.bin", "--refine", "gicp")
    assert alone["method"] == "pretrained" and polished["method"] == "pretrained + gicp"
    assert np.linalg.norm(np.array(alone["transform"])[:3, 3] - gt[:3, 3]) == pytest.approx(1.0, abs=1e-5)
    assert np.linalg.norm(np.array(polished["transform"])[:3, 3] - gt[:3, 3]) < 0.05
    same = invoke_json("register", v / "000005.bin", v / "000000.bin", "--refine", "none")
    np.testing.assert_allclose(same["transform"], alone["transform"])


def test_eval_refine_gicp_polishes_every_pair(offset_network, sim_seq):
    base = ["eval", "--data", sim_seq, "--protocol", "frame-gap:10", "--limit", "3", "--no-progress", "--warmup", "0"]
    alone = invoke_json(*base)
    polished = invoke_json(*base, "--refine", "gicp")
    assert alone["method"] == "pretrained" and polished["method"] == "pretrained + gicp"
    assert alone["pairs"] == polished["pairs"] == 3
    assert alone["rte_mean_all"] == pytest.approx(1.0, abs=1e-5)
    assert polished["rr"] == 1.0 and polished["rte_mean_all"] < 0.05 and polished["rre_mean_all"] < 0.3


def test_odometry_refine_gicp_polishes_every_step(offset_network, sim_seq, tmp_path):
    alone = invoke_json("odometry", sim_seq, "--out", tmp_path / "a.txt", "--no-progress")
    polished = invoke_json("odometry", sim_seq, "--out", tmp_path / "b.txt", "--refine", "gicp", "--no-progress")
    assert polished["method"] == "pretrained + gicp" and polished["frames"] == 25
    assert alone["ate"] > 2.0  # 1 m too far per frame, 24 frames
    assert polished["ate"] < 0.5


def test_refine_user_errors(monkeypatch, capsys, sim_seq, tmp_path):
    v = sim_seq / "velodyne"
    err = user_error(monkeypatch, capsys, "register", v / "000001.bin", v / "000000.bin", "--method", "gicp",
                     "--refine", "ndt")
    assert "--refine" in err and "'ndt'" in err
    err = user_error(monkeypatch, capsys, "eval", "--data", sim_seq, "--method", "gicp", "--refine", "ndt")
    assert "--refine" in err
    err = user_error(monkeypatch, capsys, "odometry", sim_seq, "--out", tmp_path / "o.txt", "--method", "kiss-icp",
                     "--refine", "gicp")
    assert "--refine" in err and "KISS-ICP" in err


@pytest.mark.real_data
def test_odometry_eval_real_trajectories(tmp_path):
    root = need(POSES)
    from lidarreg.evaluation.odometry import evaluate_trajectory_files

    plot = tmp_path / "t.png"
    d = invoke_json("odometry-eval", "--gt", root / "gt" / "09.txt", "--est", root / "estimates" / "a" / "09.txt",
                    "--plot", plot)
    ref = evaluate_trajectory_files(root / "gt" / "09.txt", root / "estimates" / "a" / "09.txt")
    assert d["t_rel"] == pytest.approx(ref.t_rel) and d["r_rel"] == pytest.approx(ref.r_rel)
    assert d["segments"] == ref.segments > 900 and 0.5 < d["t_rel"] < 1.5
    assert plot.read_bytes()[:8] == PNG
    # the 13-column estimate (2 frames fewer) is aligned by frame index
    d = invoke_json("odometry-eval", "--gt", root / "gt" / "09.txt", "--est", root / "estimates" / "b" / "09.txt")
    assert d["frames"] == 1589 and d["missing_frames"] == 2
    out = invoke("odometry-eval", "--gt", root / "gt" / "10.txt", "--est", root / "estimates" / "c" / "10.txt").stdout
    assert "t_rel" in out and "deg/100 m" in out and "800 m" in out
    s = invoke_json("odometry-eval", "--gt", root / "gt" / "09.txt", "--est", root / "estimates" / "b" / "09.txt",
                    "--align", "scale")
    assert s["scale"] > 10 and s["t_rel"] < d["t_rel"]
    assert not math.isnan(s["r_rel"])


@pytest.mark.real_data
def test_odometry_eval_errors(monkeypatch, capsys, tmp_path):
    root = need(POSES)
    err = user_error(monkeypatch, capsys, "odometry-eval", "--gt", root / "gt" / "09.txt", "--est", root / "gt" / "10.txt")
    assert "1591" in err and "1201" in err
    bad = tmp_path / "bad.txt"
    lines = (root / "estimates" / "c" / "10.txt").read_text().splitlines()
    lines[4] = " ".join(lines[4].split()[:10])
    bad.write_text("\n".join(lines) + "\n")
    err = user_error(monkeypatch, capsys, "odometry-eval", "--gt", root / "gt" / "10.txt", "--est", bad)
    assert "bad.txt: line 5" in err
    err = user_error(monkeypatch, capsys, "odometry-eval", "--gt", tmp_path / "none.txt", "--est", bad)
    assert "none.txt" in err


def test_bench_times_a_method_against_gicp():
    from typer.testing import CliRunner

    from lidarreg.cli import app

    kitti = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_hdl64_6frames"
    if not kitti.exists():
        pytest.skip("real data not found beside the project root")
    res = CliRunner().invoke(app, ["bench", str(kitti / "000000.bin"), str(kitti / "000001.bin"),
                                   "--method", "icp", "--repeat", "1", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output[res.output.index("{"):])
    assert data["points"] == [124_668, 124_605]
    assert data["method_ms"] > 0 and data["gicp_ms"] > 0
    assert data["ratio"] == pytest.approx(data["method_ms"] / data["gicp_ms"])
    res = CliRunner().invoke(app, ["bench", str(kitti / "000000.bin")])
    assert res.exit_code != 0


def test_cli_threads_wait_as_the_command_needs_unless_told_otherwise():
    """Before torch loads, the CLI makes training wait passively (threads that spin collapse on
    a shared machine) and the other commands spin first where the CPUs are idle (registration's
    many short parallel regions), and leaves a setting of the user's alone."""
    import os
    import subprocess
    import sys

    code = ("import contextlib, io, os, sys, lidarreg.cli as c\n"
            "with contextlib.redirect_stdout(io.StringIO()): c.main([sys.argv[1], '--help'])\n"
            "print(os.environ.get('OMP_WAIT_POLICY'), os.environ.get('GOMP_SPINCOUNT'), 'torch' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}

    def policy(command: str, **extra: str) -> list[str]:
        out = subprocess.run([sys.executable, "-c", code, command], env={**env, **extra}, capture_output=True,
                             text=True, check=True)
        return out.stdout.split()

    assert policy("train") == ["PASSIVE", "None", "False"]
    # the others by the CPUs' load when they start: spin on idle CPUs, passive on busy ones
    assert policy("register") in (["PASSIVE", "10000", "False"], ["PASSIVE", "None", "False"])
    assert policy("odometry") in (["PASSIVE", "10000", "False"], ["PASSIVE", "None", "False"])
    assert policy("register", OMP_WAIT_POLICY="ACTIVE") == ["ACTIVE", "None", "False"]
    assert policy("train", GOMP_SPINCOUNT="10") == ["None", "10", "False"]


def test_openmp_wait_leaves_a_loaded_runtime_and_rejects_unknown_policies():
    import torch  # noqa: F401  (loaded: too late to set)

    from lidarreg.runtime import openmp_wait

    assert openmp_wait("brief") is False and openmp_wait("auto") is False
    with pytest.raises(ValueError, match="policy must be one of"):
        openmp_wait("spinning")


def test_auto_wait_spins_on_idle_cpus_and_waits_passively_on_busy_ones(monkeypatch):
    import os

    import lidarreg.runtime as rt

    assert rt.auto_wait(0.0) == "spin" and rt.auto_wait(0.3) == "spin"
    assert rt.auto_wait(0.5) == "passive" and rt.auto_wait(1.0) == "passive"
    assert rt.auto_wait(None) == "brief"  # no /proc/stat: the short spin
    assert rt.OPENMP_WAITS["spin"]["GOMP_SPINCOUNT"] == "10000"
    with pytest.raises(ValueError, match="interval"):
        rt.cpus_busy(0.0)
    busy = rt.cpus_busy(0.05)
    if busy is not None:  # Linux: a share of the process's CPUs
        assert 0.0 <= busy <= len(os.sched_getaffinity(0)) + 1e-6

    # the counters of one busy and one idle CPU: one CPU busy
    ticks = iter([{0: (100, 1000), 1: (100, 1000)}, {0: (100, 1100), 1: (200, 1100)}])
    monkeypatch.setattr(rt, "_cpu_times", lambda cpus: next(ticks))
    monkeypatch.setattr(rt.time, "sleep", lambda s: None)
    assert rt.cpus_busy() == pytest.approx(1.0)
    # "auto" sets what it chose (torch must not be loaded: in a fresh process)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    code = ("import os, lidarreg.runtime as r\n"
            "r.cpus_busy = lambda interval=0.1: float(os.environ['BUSY'])\n"
            "print(r.openmp_wait('auto'), os.environ.get('GOMP_SPINCOUNT'))")
    for busy, want in (("0.0", "True 10000"), ("1.5", "True None")):
        out = subprocess.run([sys.executable, "-c", code], env={**env, "BUSY": busy}, capture_output=True,
                             text=True, check=True)
        assert out.stdout.strip() == want
