"""The architecture the package layout promises: ``lidarreg_ops`` <- ``lidarreg`` <- ``recipes``,
one public home for every shared helper, and a ``lidarreg`` that is cheap to import.

* nothing under ``lidarreg/`` or ``lidarreg_ops/`` imports ``recipes``;
* no module imports a private name (``_x``) of another module: what several modules need
  is public in its one home (``lidarreg.layers.checks``, ``lidarreg.layers.helpers``, ...);
* ``lidarreg`` exports its public names lazily (PEP 562), the old module paths still work;
* ``lidarreg --help`` and ``lidarreg CMD --help`` do not import torch, and answer in less
  than half the time of ``python -c "import torch"``.
"""

from __future__ import annotations

import ast
import importlib
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ("lidarreg", "lidarreg_ops")


def python_files(*packages: str) -> list[Path]:
    return sorted(p for pkg in packages for p in (ROOT / pkg).rglob("*.py"))


def imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """``(line, absolute module, [imported names])`` of every import statement of a file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(ROOT).with_suffix("")
    package = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            out.append((node.lineno, module, [a.name for a in node.names]))
    return out


def test_the_core_does_not_import_recipes():
    found = [f"{p.relative_to(ROOT)}:{line}: {module}"
             for p in python_files(*CORE) for line, module, _ in imports(p)
             if module == "recipes" or module.startswith("recipes.")]
    assert not found, "lidarreg / lidarreg_ops import the networks built on them:\n" + "\n".join(found)


def _is_module(dotted: str) -> bool:
    path = ROOT.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def test_no_module_imports_a_private_name_of_another():
    """``from .x import _y`` is the smell; a package importing its own private submodule
    (``from lidarreg_ops import _build``) is not."""
    found = []
    for p in python_files(*CORE, "recipes"):
        own = p.relative_to(ROOT).parts[0]
        for line, module, names in imports(p):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")
                       and not (module.split(".")[0] == own and _is_module(f"{module}.{n}"))]
            if private and module != "__future__":
                found.append(f"{p.relative_to(ROOT)}:{line}: from {module} import {', '.join(private)}")
    assert not found, ("private names imported from another module (make them public in one home, e.g. "
                       "lidarreg.layers.checks or lidarreg.layers.helpers):\n" + "\n".join(found))


def test_the_check_finds_private_imports(tmp_path, monkeypatch):
    """The scan above sees relative and absolute private imports."""
    pkg = ROOT / "lidarreg" / "layers" / "masks.py"
    assert any(m == "lidarreg.layers.checks" for _, m, _ in imports(pkg))
    probe = ROOT / "lidarreg" / "layers" / "_probe_for_test_layout.py"
    try:
        probe.write_text("from .masks import _check_divisible\nfrom lidarreg.geometry import _check\n")
        got = [(m, n) for _, m, n in imports(probe)]
    finally:
        probe.unlink()
    assert got == [("lidarreg.layers.masks", ["_check_divisible"]), ("lidarreg.geometry", ["_check"])]


def test_lidarreg_exports_resolve_lazily():
    import lidarreg

    # __all__ is a literal (for static analysis: the API reference), and it is the lazy table
    assert set(lidarreg.__all__) == {*lidarreg._EXPORTS, "__version__", "geometry"}

    for name in lidarreg.__all__:
        assert getattr(lidarreg, name) is not None, name
    assert lidarreg.PoseHead is importlib.import_module("lidarreg.layers.pose").PoseHead
    from lidarreg import PyramidLevel, RegistrationOutput  # noqa: F401  (the old import style)

    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        lidarreg.not_a_name  # noqa: B018


def test_each_module_has_one_path():
    """No alias modules: the data and metrics modules live under ``lidarreg.data`` and ``lidarreg.evaluation``."""
    for old in ("io", "datasets", "sim", "pairs", "augment", "metrics"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(f"lidarreg.{old}")
        with pytest.raises(AttributeError):
            getattr(importlib.import_module("lidarreg"), old)


# ------------------------------------------------------------------------------ start-up
def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("command", [[], ["train"], ["eval"], ["register"], ["bench"], ["odometry"], ["demo"]])
def test_help_does_not_import_torch(command):
    code = ("import sys; from lidarreg.cli import app\n"
            "try:\n    app([*sys.argv[1:], '--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = sorted(m for m in ('torch', 'numpy', 'recipes', 'lidarreg_ops') if m in sys.modules)\n"
            "print('HEAVY', heavy)")
    proc = _run("-c", code, *command)
    assert proc.returncode == 0, proc.stderr
    assert "Usage" in proc.stdout
    assert "HEAVY []" in proc.stdout, proc.stdout.splitlines()[-1]


def test_import_lidarreg_does_not_import_torch():
    proc = _run("-c", "import sys, lidarreg; print('torch' in sys.modules, lidarreg.__version__)")
    assert proc.stdout.split() == ["False", "0.1.0"], proc.stderr


def test_help_is_faster_than_half_an_import_of_torch():
    def best(*args: str, repeat: int = 2) -> float:
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            proc = _run(*args)
            times.append(time.perf_counter() - t0)
            assert proc.returncode == 0, proc.stderr
        return min(times)

    torch_s = best("-c", "import torch")
    help_s = best("-m", "lidarreg", "--help")
    assert help_s < 0.5 * torch_s, f"lidarreg --help {help_s:.2f} s vs import torch {torch_s:.2f} s"
