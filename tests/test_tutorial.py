"""The paths of the docs that a user follows from a shell run end to end, as written.

Every fenced block of docs/tutorial.md, and of the README's "Your own network", runs in order
in a fresh scratch folder beside ``../shared`` (a folder ``proj`` next to a link ``shared`` to
the real one), as a reader would run them: a block with a ``title="NAME"`` is a file the
reader saves there; the ```python blocks run in one Python session started in that folder;
the ```bash blocks in a shell there, with the ``lidarreg`` command of this checkout.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"

# any fenced block: its language, its attributes (title="..."), its body
_FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[\w-]*)(?P<attrs>[^\n]*)\n(?P<body>.*?)^(?P=indent)```[ \t]*$",
                    flags=re.S | re.M)
_TITLE = re.compile(r'title="(?P<title>[^"]+)"')

# runs in the scratch folder: argv = [page, first line, last line]; the blocks of the page
# between those lines, in order, in one namespace (tracebacks name the page's lines)
_DRIVER = textwrap.dedent('''
    import re, subprocess, sys, textwrap
    page, first, last = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    fence = re.compile(FENCE, flags=re.S | re.M)
    text = open(page).read()
    namespace = {"__name__": "__main__"}
    for m in fence.finditer(text):
        line = text.count("\\n", 0, m.start()) + 1
        if not first <= line <= last:
            continue
        body, lang = textwrap.dedent(m["body"]), m["lang"]
        title = re.search(r'title="([^"]+)"', m["attrs"])
        print(f"--- {page}:{line} {lang} {title[1] if title else ''}", flush=True)
        if title:
            open(title[1], "w").write(body)
        elif lang == "python":
            exec(compile("\\n" * line + body, page, "exec"), namespace)
        elif lang == "bash":
            proc = subprocess.run(["bash", "-euo", "pipefail", "-c", body])
            if proc.returncode:
                sys.exit(f"{page}:{line}: the bash block failed (exit {proc.returncode})")
        else:
            sys.exit(f"{page}:{line}: a ```{lang} block without a title: neither a file nor run")
''').replace("FENCE", repr(_FENCE.pattern))


def blocks(text: str) -> list[tuple[int, str, str | None]]:
    """``(line, language, title or None)`` of every fenced block of ``text``."""
    out = []
    for m in _FENCE.finditer(text):
        title = _TITLE.search(m["attrs"])
        out.append((text.count("\n", 0, m.start()) + 1, m["lang"], title["title"] if title else None))
    return out


def section_lines(text: str, heading: str) -> tuple[int, int]:
    """First and last line of the section under ``heading`` (to the next heading of its level)."""
    lines = text.splitlines()
    start = lines.index(heading) + 1
    level = heading.split(" ")[0]
    end = next((i for i in range(start, len(lines)) if lines[i].startswith(level + " ")), len(lines))
    return start + 1, end


def run_page(page: Path, tmp_path: Path, lines: tuple[int, int], timeout: float) -> str:
    """Run the page's blocks between ``lines`` in a scratch folder beside ``shared``; returns the output."""
    proj = tmp_path / "proj"
    proj.mkdir()
    if SHARED.exists():
        (tmp_path / "shared").symlink_to(SHARED, target_is_directory=True)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    command = bin_dir / "lidarreg"  # the `lidarreg` command of this checkout and this interpreter
    command.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m lidarreg "$@"\n')
    command.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
           "OMP_NUM_THREADS": "2", "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-c", _DRIVER, str(page), str(lines[0]), str(lines[1])], cwd=proj,
                          env=env, capture_output=True, text=True, timeout=timeout)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{page.name} failed in a scratch folder:\n{out[-6000:]}"
    return out


def test_the_tutorial_has_only_blocks_that_run():
    text = (ROOT / "docs" / "tutorial.md").read_text()
    found = blocks(text)
    assert {lang for _, lang, title in found if title is None} <= {"python", "bash"}, found
    assert [title for _, _, title in found if title] == ["my_nets.py", "tiny.yaml"]
    assert sum(lang == "bash" for _, lang, _ in found) == 1


def test_every_block_of_the_tutorial_runs_in_a_scratch_folder(tmp_path):
    page = ROOT / "docs" / "tutorial.md"
    out = run_page(page, tmp_path, (1, len(page.read_text().splitlines())), timeout=600)
    proj = tmp_path / "proj"
    assert (proj / "my_nets.py").is_file() and (proj / "sim" / "00" / "poses.txt").is_file()
    assert (proj / "runs" / "tiny_regnet" / "model.safetensors").is_file()  # runs/<model name>
    assert "torch.float32" in out and "RR" in out  # register's dtype; the eval table


def test_the_readmes_own_network_runs_as_written(tmp_path):
    page = ROOT / "README.md"
    text = page.read_text()
    lines = section_lines(text, "## Your own network")
    section = [b for b in blocks(text) if lines[0] <= b[0] <= lines[1]]
    assert [(lang, title) for _, lang, title in section] == [
        ("python", "my_nets.py"), ("yaml", "my_net.yaml"), ("bash", None)]
    out = run_page(page, tmp_path, lines, timeout=600)
    proj = tmp_path / "proj"
    assert (proj / "runs" / "my_net" / "model.safetensors").is_file(), out[-3000:]
    assert "RR" in out


@pytest.mark.parametrize("text, heading, want", [
    ("# a\n## x\n1\n2\n## y\n3\n", "## x", (3, 4)),
    ("## x\n1\n### sub\n2\n", "## x", (2, 4)),
])
def test_section_lines(text, heading, want):
    assert section_lines(text, heading) == want
