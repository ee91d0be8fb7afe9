"""Build, fallback and registration of the compiled ops."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import lidarreg_ops
from lidarreg_ops import _build

ROOT = Path(__file__).resolve().parents[1]


def run_python(code: str, **env) -> subprocess.CompletedProcess:
    full_env = {**os.environ, **{k: str(v) for k, v in env.items()}}
    full_env["PYTHONPATH"] = str(ROOT) + os.pathsep + full_env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env=full_env, cwd=ROOT, timeout=600)


FALLBACK_SCRIPT = """
    import warnings, json, torch
    warnings.simplefilter("always")
    with warnings.catch_warnings(record=True) as caught:
        import lidarreg_ops as L
        ref = torch.rand(1, 4, 8, 3); cen = torch.zeros(1, 3, 2, dtype=torch.long); q = torch.rand(1, 3, 3)
        a = L.window_select_k(ref, cen, q, kernel=3, k=4)
        b = L.window_select_k(ref, cen, q, kernel=3, k=4)
        c = L.window_select_k(ref, cen, q, kernel=3, k=4, backend="reference")
        s = L.range_scatter(torch.tensor([0, 0]), torch.tensor([2.0, 1.0]), 1)
    build = [w for w in caught if issubclass(w.category, L.LidarregOpsBuildWarning)]
    print(json.dumps({"warnings": len(build), "message": str(build[0].message) if build else "",
                      "same": bool(torch.equal(a[0], c[0]) and torch.equal(b[1], c[1])), "scatter": s.tolist()}))
"""


def test_failed_build_warns_once_and_falls_back(tmp_path):
    # a compiler that always fails, and an empty cache
    res = run_python(FALLBACK_SCRIPT, LIDARREG_OPS_CACHE=tmp_path, CXX="/bin/false")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["warnings"] == 1, out
    assert "plain-PyTorch reference" in out["message"]
    assert out["same"] and out["scatter"] == [1]
    # nothing is remembered against the build for this CPU: a working compiler later gets it
    assert not any(tmp_path.rglob("native-build-failed"))


def test_no_build_env_uses_reference_without_compiling(tmp_path):
    res = run_python(FALLBACK_SCRIPT, LIDARREG_OPS_CACHE=tmp_path, LIDARREG_OPS_NO_BUILD=1)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["warnings"] == 1 and "LIDARREG_OPS_NO_BUILD" in out["message"]
    assert out["same"]
    assert not any(tmp_path.rglob("*.so"))


def test_ahead_of_time_build_is_used_by_a_later_process(tmp_path):
    res = subprocess.run([sys.executable, "-m", "lidarreg_ops", "build", "--quiet"], capture_output=True, text=True,
                         env={**os.environ, "LIDARREG_OPS_CACHE": str(tmp_path)}, cwd=ROOT, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "cpu: ok" in res.stdout
    assert len(list(tmp_path.rglob("lidarreg_ops_cpu_native.so"))) == 1
    check = run_python(
        """
        import json, torch, lidarreg_ops as L
        from lidarreg_ops import _build, _library
        print(json.dumps([_build.ensure_loaded("cpu"), _library.has_kernel("window_select_k", "cpu")]))
        """,
        LIDARREG_OPS_CACHE=tmp_path, LIDARREG_OPS_NO_BUILD=1,
    )
    assert json.loads(check.stdout.strip().splitlines()[-1]) == [None, True], check.stderr
    # that build was the one for this CPU: a portable process finds none and does not build
    portable = run_python(
        """
        import json, lidarreg_ops as L
        from lidarreg_ops import _build
        print(json.dumps(_build.ensure_loaded("cpu")))
        """,
        LIDARREG_OPS_CACHE=tmp_path, LIDARREG_OPS_NO_BUILD=1, LIDARREG_OPS_PORTABLE=1,
    )
    assert "LIDARREG_OPS_NO_BUILD" in json.loads(portable.stdout.strip().splitlines()[-1]), portable.stderr


def test_cpu_kernels_are_built_for_this_cpu_unless_portable(monkeypatch):
    # the native build has flags and a cache key of its own, and the key follows the CPU
    assert "-march=native" in _build._cflags("cpu", native=True)
    assert "-march=native" not in _build._cflags("cpu", native=False)
    assert "-march=native" not in _build._cflags("cuda", native=True)
    native, portable = _build._build_dir("cpu", native=True), _build._build_dir("cpu", native=False)
    assert native != portable and native.parent == portable.parent
    assert _build._cpu_identity() == _build._cpu_identity() != ""
    monkeypatch.setattr(_build, "_cpu_identity", lambda: "another CPU")
    assert _build._build_dir("cpu", native=True) != native
    assert _build._build_dir("cpu", native=False) == portable


@pytest.mark.slow
def test_a_compiler_without_native_flags_gets_the_portable_build(tmp_path):
    # a compiler that rejects -march=native: the portable build loads, and the failure is
    # remembered (a later process does not try again)
    cxx = tmp_path / "cxx"
    cxx.write_text('#!/bin/sh\nfor a in "$@"; do [ "$a" = "-march=native" ] && exit 1; done\nexec c++ "$@"\n')
    cxx.chmod(0o755)
    code = """
        import json, lidarreg_ops as L
        from lidarreg_ops import _build
        print(json.dumps([_build.ensure_loaded("cpu"), _build.extension_status()["cpu_build"]]))
    """
    cache = tmp_path / "cache"
    res = run_python(code, LIDARREG_OPS_CACHE=cache, CXX=cxx)
    assert json.loads(res.stdout.strip().splitlines()[-1]) == [None, "portable"], res.stderr
    assert len(list(cache.rglob("native-build-failed"))) == 1
    again = run_python(code, LIDARREG_OPS_CACHE=cache, CXX="/bin/false")  # nothing is compiled again
    assert json.loads(again.stdout.strip().splitlines()[-1]) == [None, "portable"], again.stderr


def test_unavailable_backend_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(lidarreg_ops.BackendUnavailableError, match="window_select_k: backend='cuda'"):
        lidarreg_ops.window_select_k(torch.zeros(1, 2, 2, 3), torch.zeros(1, 1, 2, dtype=torch.long),
                                     torch.zeros(1, 1, 3), kernel=1, k=1, backend="cuda")


def test_registered_ops_pass_opcheck():
    assert _build.ensure_loaded("cpu") is None
    ref = torch.rand(2, 5, 9, 3)
    ref[0, 1] = 0
    args = (ref, torch.randint(0, 5, (2, 7, 2)), torch.rand(2, 7, 3), 3, 5, 4, 0.5, True)
    torch.library.opcheck(torch.ops.lidarreg.window_select_k.default, args)
    torch.library.opcheck(torch.ops.lidarreg.range_scatter.default,
                          (torch.tensor([0, 2, 2, -1]), torch.tensor([1.0, 3.0, 2.0, 0.0]), 4))
    pts, cen, idx = torch.rand(2, 9, 4), torch.rand(2, 5, 3), torch.randint(-1, 9, (2, 5, 3))
    ws, bs = [torch.rand(6, 4), torch.rand(2, 6)], [torch.rand(6), torch.rand(2)]
    torch.library.opcheck(torch.ops.lidarreg.neighbour_mlp_max.default, (pts, cen, idx, ws, bs))
    out, arg = torch.ops.lidarreg.neighbour_mlp_max(pts, cen, idx, ws, bs)
    torch.library.opcheck(torch.ops.lidarreg.neighbour_mlp_max_backward.default,
                          (pts, cen, idx, arg, torch.rand(2, 5, 2), ws, bs))
    torch.library.opcheck(torch.ops.lidarreg.shift_overlap.default,
                          (torch.rand(2, 6, 7) < 0.5, torch.rand(2, 3, 6, 7) < 0.3, 2))
    torch.library.opcheck(torch.ops.lidarreg.slot_max.default, (torch.randn(5, 3, 4),))
    torch.library.opcheck(torch.ops.lidarreg.cell_height_span.default,
                          (torch.randn(2, 50, 3) * 3, torch.rand(2, 50) < 0.8, 1.0, 4.0, 8))
    torch.library.opcheck(torch.ops.lidarreg.scan_rings.default,
                          (torch.linspace(-3.0, 3.0, 40, dtype=torch.float64).repeat(2),
                           torch.randn(80, dtype=torch.float64), 0.087, 4))
    torch.library.opcheck(torch.ops.lidarreg.cell_lowest_z.default,
                          (torch.randn(2, 50, 3) * 3, torch.rand(2, 50) < 0.8, 1.0, 0.5, 4.0, 8))
    torch.library.opcheck(torch.ops.lidarreg.cell_plane_sums.default,
                          (torch.randn(2, 50, 3) * 3, torch.rand(2, 50) < 0.8, torch.randn(2, 3) * 0.1, 1.0, 0.5,
                           4.0, 8, 0.5))
    torch.library.opcheck(torch.ops.lidarreg.window_moments.default,
                          (torch.randn(2, 4, 16, 3), torch.rand(2, 4, 16) < 0.7, torch.randn(2, 2, 2, 3), 2.0,
                           2, 8, 4, 16, 1, 1, 1, 4, True))
    torch.library.opcheck(torch.ops.lidarreg.slot_max_backward.default,
                          (torch.randn(5, 4), torch.randint(0, 3, (5, 4)), 3))


def test_torch_compile_and_export_see_the_custom_op():
    assert _build.ensure_loaded("cpu") is None

    class Gather(torch.nn.Module):
        def forward(self, ref, centers, query):
            idx, d2 = lidarreg_ops.window_select_k(ref, centers, query, kernel=(3, 5), k=4, max_dist=1.0, backend="cpu")
            return idx, d2.sum(-1)

    ref = torch.rand(1, 6, 12, 3)
    cen = torch.randint(0, 6, (1, 10, 2))
    q = torch.rand(1, 10, 3)
    eager = Gather()(ref, cen, q)
    compiled = torch.compile(Gather(), backend="aot_eager", fullgraph=True)(ref, cen, q)
    assert torch.equal(eager[0], compiled[0]) and torch.equal(eager[1], compiled[1])
    exported = torch.export.export(Gather(), (ref, cen, q))
    assert "lidarreg.window_select_k" in str(exported.graph)
    out = exported.module()(ref, cen, q)
    assert torch.equal(out[0], eager[0])


def _nvcc_home() -> str | None:
    return _build._find_cuda_home()


@pytest.mark.skipif(_nvcc_home() is None, reason="no CUDA toolkit (nvcc) on this machine")
def test_cuda_sources_compile(tmp_path):
    """The .cu kernels compile with the torch CUDA build, with or without a GPU."""
    env = {**os.environ, "LIDARREG_OPS_CACHE": str(tmp_path), "TORCH_CUDA_ARCH_LIST": "8.0;9.0",
           "CUDA_HOME": _nvcc_home()}
    res = subprocess.run([sys.executable, "-m", "lidarreg_ops", "build", "--cuda-only"],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=1200)
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    assert "cuda: ok" in res.stdout
    so = list(tmp_path.rglob("lidarreg_ops_cuda.so"))
    assert len(so) == 1 and so[0].stat().st_size > 100_000
    if shutil.which("cuobjdump"):
        listing = subprocess.run(["cuobjdump", "--list-elf", str(so[0])], capture_output=True, text=True).stdout
        assert "sm_80" in listing and "sm_90" in listing


def test_direct_op_calls_check_their_arguments():
    assert _build.ensure_loaded("cpu") is None
    ref = torch.rand(2, 4, 8, 3)
    with pytest.raises(RuntimeError, match="centers must be"):
        torch.ops.lidarreg.window_select_k(ref, torch.zeros(1, 3, 2, dtype=torch.long), torch.rand(1, 3, 3), 3, 3, 2, 1.0, True)
    with pytest.raises(RuntimeError, match="kernel sizes must be odd"):
        torch.ops.lidarreg.window_select_k(ref, torch.zeros(2, 3, 2, dtype=torch.long), torch.rand(2, 3, 3), 2, 3, 2, 1.0, True)
    with pytest.raises(RuntimeError, match="key must be float32"):
        torch.ops.lidarreg.range_scatter(torch.zeros(3, dtype=torch.long), torch.zeros(3, dtype=torch.float64), 4)
