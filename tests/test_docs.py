"""The documentation: every code example runs as written, and the site builds.

* Every ```python block of README.md and of every page under docs/ is executed from the
  project root; the blocks of one page run in order in one namespace, so later blocks use
  the names of earlier ones. Blocks that are not meant to run use another fence
  (```text, ```bash, ```console). A block with a ``title="NAME"`` is a file the reader
  saves, not a snippet: docs/tutorial.md and the README's "Your own network", whose blocks
  (shell commands and files included) run in a scratch folder, are run by tests/test_tutorial.py.
* ``mkdocs build --strict`` (mkdocs.yml: material theme, mkdocstrings API reference) passes.
* Every public module of ``lidarreg``, ``lidarreg_ops`` and ``recipes`` (found by walking the
  packages) has an API page, and the API reference covers every name in the ``__all__`` of
  every one of them.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DATA = ROOT.parent / "shared" / "data"

# an opening ```python fence (optionally indented, e.g. inside a list item, and optionally
# with attributes after the language), its body, and the closing fence at the same indent
_FENCE = re.compile(
    r"^(?P<indent>[ \t]*)```python(?:[ \t][^\n]*)?\n(?P<body>.*?)^(?P=indent)```[ \t]*$",
    flags=re.S | re.M,
)
# the opening fence of a block that is a file (its title names it)
_TITLED = re.compile(r'[ \t]*```python[^\n]*\btitle="')
# pages whose blocks tests/test_tutorial.py runs in a scratch folder (shell commands included)
RUN_ELSEWHERE = ("tutorial.md",)
# fences that look like python but would not be executed
_ALMOST_PYTHON = re.compile(r"^[ \t]*```[ \t]*(py|py3|python3|Python|PYTHON|\{\.?python[^}]*\})[ \t]*$", flags=re.M)


def python_blocks_with_lines(path: Path) -> list[tuple[int, str]]:
    """``(line of the opening fence, dedented code)`` of every ```python block of ``path``
    (a block titled as a file, ```python title="my_nets.py"``, is a file, not a snippet)."""
    text = path.read_text()
    blocks = []
    for match in _FENCE.finditer(text):
        if _TITLED.match(match.group(0)):
            continue
        line = text.count("\n", 0, match.start()) + 1
        blocks.append((line, textwrap.dedent(match["body"])))
    return blocks


def python_blocks(path: Path) -> list[str]:
    return [code for _, code in python_blocks_with_lines(path)]


def run_blocks(path: Path, namespace: dict) -> None:
    """Execute the page's blocks in order in ``namespace``; tracebacks name the page's lines."""
    name = path.relative_to(ROOT).as_posix()
    for line, code in python_blocks_with_lines(path):
        # pad so that the line numbers of a traceback are those of the markdown file
        exec(compile("\n" * line + code, name, "exec"), namespace)


def doc_pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md"))


def _page_param(path: Path):
    needs_data = "../shared/data" in path.read_text()
    marks = [pytest.mark.real_data] if needs_data else []
    return pytest.param(path, marks=marks, id=path.relative_to(DOCS).as_posix())


PAGES_WITH_CODE = [_page_param(p) for p in doc_pages() if python_blocks(p) and p.name not in RUN_ELSEWHERE]


# ------------------------------------------------------------------------------- README.md
@pytest.mark.real_data
@pytest.mark.parametrize("index", range(len(python_blocks(ROOT / "README.md"))))
def test_readme_examples_run(index, monkeypatch):
    if not DATA.exists():
        pytest.skip("the README examples read ../shared/data")
    monkeypatch.chdir(ROOT)
    line, code = python_blocks_with_lines(ROOT / "README.md")[index]
    namespace: dict = {"__name__": "__docs__"}
    exec(compile("\n" * line + code, "README.md", "exec"), namespace)
    if "groups" in namespace:
        groups, idx = namespace["groups"], namespace["idx"]
        assert groups.shape == (2, 16, 224, 32, 3)
        assert int((idx >= 0).sum()) > 20_000  # real windows hold neighbours


# ------------------------------------------------------------------------------- docs/*.md
@pytest.mark.parametrize("page", PAGES_WITH_CODE)
def test_docs_page_examples_run(page: Path, monkeypatch):
    """All ```python blocks of one docs page, in order, in one namespace, from the root."""
    if "../shared/data" in page.read_text() and not DATA.exists():
        pytest.skip(f"{page.name} reads ../shared/data, which is not beside the project root")
    monkeypatch.chdir(ROOT)
    run_blocks(page, {"__name__": "__docs__"})


def test_docs_pages_are_collected():
    """The pages above are found, and no python example hides behind a fence that is not run."""
    assert len(PAGES_WITH_CODE) >= 5
    for page in [ROOT / "README.md", *doc_pages()]:
        bad = _ALMOST_PYTHON.findall(page.read_text())
        assert not bad, f"{page.relative_to(ROOT)}: use ```python (run by this test) or ```text, not ```{bad[0]}"


def test_block_extraction(tmp_path):
    path = tmp_path / "sample.md"
    path.write_text(
        "a\n```python\nx = 1\n```\n\n1. item\n\n    ```python\n    y = x + 1\n    ```\n"
        "```text\nnot run\n```\n```bash\nls\n```\n```python linenums=\"1\"\nz = y * 10\n```\n"
        "```python title=\"a_file.py\"\nraise KeyError('a file, not run')\n```\n"
    )
    assert python_blocks_with_lines(path) == [(2, "x = 1\n"), (8, "y = x + 1\n"), (17, "z = y * 10\n")]
    namespace: dict = {}
    for line, code in python_blocks_with_lines(path):
        exec(compile("\n" * line + code, "sample.md", "exec"), namespace)
    assert namespace["z"] == 20
    path.write_text("```python\nraise KeyError('boom')\n```\n")
    with pytest.raises(KeyError) as info:
        exec(compile("\n" * 1 + python_blocks(path)[0], "sample.md", "exec"), {})
    assert info.traceback[-1].lineno + 1 == 2  # the markdown line of the failing statement


# ------------------------------------------------------------------------------- the site
# the packages whose public modules the API reference must cover
PACKAGES = ("lidarreg", "lidarreg_ops", "recipes")
# a `::: dotted.name` mkdocstrings directive on a line of its own
_DIRECTIVE = re.compile(r"^[ \t]*:::[ \t]+(?P<name>[A-Za-z_][\w.]*)[ \t]*$", flags=re.M)


def public_modules(packages: tuple[str, ...] = PACKAGES) -> list[str]:
    """Every public module of ``packages``: the packages, their subpackages and modules.

    Found with :func:`pkgutil.walk_packages`, so a new module is covered without editing
    this file. A module is public when no part of its dotted name below the package starts
    with ``_`` (this excludes ``__main__``, ``_build`` and everything inside a private
    subpackage).
    """
    names = []
    for package in packages:
        module = importlib.import_module(package)
        names.append(package)
        for info in pkgutil.walk_packages(module.__path__, prefix=package + "."):
            if not any(part.startswith("_") for part in info.name.split(".")[1:]):
                names.append(info.name)
    return sorted(set(names))


def documented_modules(docs: Path = DOCS) -> dict[str, list[str]]:
    """``{dotted name: [pages]}`` of every ``::: name`` directive of the pages under ``docs``."""
    found: dict[str, list[str]] = {}
    for page in sorted(docs.rglob("*.md")):
        for match in _DIRECTIVE.finditer(page.read_text()):
            found.setdefault(match["name"], []).append(page.relative_to(docs).as_posix())
    return found


def test_public_module_discovery(tmp_path, monkeypatch):
    """The walk finds modules and subpackages at any depth and skips the private ones."""
    pkg = tmp_path / "docs_probe_pkg"
    for rel in ["__init__.py", "__main__.py", "_private.py", "public.py", "sub/__init__.py",
                "sub/leaf.py", "sub/_hidden.py", "_internal/__init__.py", "_internal/inner.py"]:
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert public_modules(("docs_probe_pkg",)) == [
        "docs_probe_pkg", "docs_probe_pkg.public", "docs_probe_pkg.sub", "docs_probe_pkg.sub.leaf",
    ]
    modules = public_modules()
    for name in ("lidarreg", "lidarreg.train", "lidarreg.evaluation.plots", "lidarreg.layers.checks", "lidarreg.data.io",
                 "lidarreg_ops.reference.knn", "recipes.registry"):
        assert name in modules
    assert not [m for m in modules if "._" in m or m.endswith("__main__")]


def test_every_public_module_has_an_api_page(tmp_path):
    """Each public module of lidarreg, lidarreg_ops and recipes has a `::: module` directive."""
    documented = documented_modules()
    missing = [name for name in public_modules() if name not in documented]
    assert not missing, (
        "public modules without an API page (add a `::: module.name` directive to a page "
        "under docs/api/ and the page to the nav of mkdocs.yml): " + ", ".join(missing)
    )
    # the check itself: a page-less module is reported
    (tmp_path / "page.md").write_text("# x\n\n::: lidarreg.data.io\n    options:\n      members: false\n")
    assert set(documented_modules(tmp_path)) == {"lidarreg.data.io"}


@pytest.fixture(scope="module")
def built_site(tmp_path_factory) -> Path:
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[dev]' installs it)")
    site = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    log = proc.stdout + proc.stderr
    problems = [line for line in log.splitlines() if line.startswith(("WARNING", "ERROR"))]
    assert proc.returncode == 0, "mkdocs build --strict failed:\n" + "\n".join(problems or log.splitlines()[-40:])
    return site


def test_mkdocs_build_strict(built_site: Path):
    """Strict: no warning (broken links, pages missing from the nav, docstring problems)."""
    for page in doc_pages():
        rel = page.relative_to(DOCS).with_suffix("")
        html = built_site / (rel.parent if rel.name == "index" else rel) / "index.html"
        assert html.is_file(), f"{page.relative_to(ROOT)} was not built"


def test_api_reference_covers_all_exports(built_site: Path):
    """Every name of the ``__all__`` of every public module is in the API reference.

    A name counts as documented under its module, under the module that defines it, or under a package above
    the module that exports the same object (``lidarreg.data.sim.Simulator`` for
    ``lidarreg.data.sim.simulator.Simulator``).
    """
    anchors: set[str] = set()
    for html in (built_site / "api").rglob("*.html"):
        anchors |= set(re.findall(r'id="([A-Za-z_][\w.]*)"', html.read_text()))
    missing = []
    for name in public_modules():
        module = importlib.import_module(name)
        parents = [name.rsplit(".", depth)[0] for depth in range(1, name.count(".") + 1)]
        for export in getattr(module, "__all__", ()):
            obj = getattr(module, export)
            candidates = {f"{name}.{export}", f"{module.__name__}.{export}",
                          f"{getattr(obj, '__module__', name)}.{export}"}
            candidates |= {
                f"{parent}.{export}" for parent in parents
                if getattr(importlib.import_module(parent), export, None) is obj
            }
            if not candidates & anchors:
                missing.append(f"{name}.{export}")
    assert not missing, (
        "not in the API reference (give it a docstring, or a '#:' comment above a constant, "
        "and render it on its module's page): " + ", ".join(missing)
    )


# ------------------------------------------------------------------------- generated tables
def test_the_recipes_table_lists_every_registered_recipe():
    """docs/recipes.md's table is what docs/make_recipes_table.py writes from the registry now."""
    import importlib.util

    import recipes

    spec = importlib.util.spec_from_file_location("make_recipes_table", DOCS / "make_recipes_table.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    table = script.recipes_table()
    page = (DOCS / "recipes.md").read_text()
    assert script.with_table(page, table) == page, "docs/recipes.md is not current: run python docs/make_recipes_table.py"
    listed = re.findall(r"^\| `(\w+)` \|", table, flags=re.M)
    assert listed == [n for n in recipes.list_models() if n.startswith("regformer")] and len(listed) >= 25
