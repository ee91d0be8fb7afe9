"""lidarreg demo: the main job runs end to end (a shortened drive), compares the network with
the classical pipelines, says when it loses, and writes its figures."""

from __future__ import annotations

import json
import re
import sys

import pytest
from typer.testing import CliRunner

import recipes
from lidarreg.cli import app
from lidarreg.cli.demo import (CLASSICAL, NETWORK, POLISHED, SEARCH, SEARCH_POLISHED, classical_methods, format_table,
                               loss_lines, losses)

MULTI, KISS, GICP = (label for label, _ in CLASSICAL)


def kiss_installed() -> bool:
    try:
        import kiss_icp  # noqa: F401
    except ImportError:
        return False
    return True


def columns(line: str) -> list[str]:
    """The columns of a table line: separated by two or more spaces."""
    return re.split(r"\s{2,}", line.strip())


def row(rr: float, kind: str) -> dict:
    return {"rr": rr, "rte_mean_success": 0.5, "rre_mean_success": 1.0, "rte_mean_all": 2.0,
            "rre_mean_all": 3.0, "accepted": 0.25, "ms_per_pair": 120.0, "kind": kind}


def test_bundled_weights_are_shipped_with_a_card():
    path = recipes.pretrained_path()
    assert path.stat().st_size < 20 * 2**20
    card = recipes.pretrained_card()
    for key in ("config", "training", "evaluation"):
        assert key in card, key
    for key in ("command", "steps", "commit"):
        assert key in card["training"], key
    model = recipes.load_pretrained()
    assert model.config == recipes.RegFormerConfig.from_dict(card["config"])


def test_demo_runs_and_writes_the_figures(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["demo", "--frames", "13", "--gap", "10", "--out", str(tmp_path), "--json",
                              "--no-progress"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output[res.output.index("{"):])
    assert data["pairs"] == 3 and data["threads"] >= 1
    expected = [NETWORK, POLISHED, SEARCH, SEARCH_POLISHED, MULTI, KISS, GICP]
    assert list(data["methods"]) == [m for m in expected if m != KISS or kiss_installed()]
    assert (KISS in data["skipped"]) is not kiss_installed()
    for name, r in data["methods"].items():
        assert 0.0 <= r["rr"] <= 1.0 and r["ms_per_pair"] > 0 and 0.0 <= r["accepted"] <= 1.0
        assert r["kind"] == ("learned" if name in (NETWORK, POLISHED) else "classical")
    rows = data["methods"]
    # the search alone is the network's coarse pose: on these pairs it registers them too
    assert rows[SEARCH]["rr"] == 1.0 and rows[SEARCH_POLISHED]["rr"] == 1.0
    assert rows[SEARCH_POLISHED]["ms_per_pair"] > rows[SEARCH]["ms_per_pair"]
    # GICP from the identity fails every pair, and its confidence rejects every one of its poses
    assert rows[GICP]["accepted"] == 0.0 and rows[MULTI]["accepted"] == 1.0
    # the polish adds GICP's time to the network's; multi-scale GICP recovers what GICP from the identity cannot
    assert rows[POLISHED]["ms_per_pair"] > rows[NETWORK]["ms_per_pair"]
    assert rows[MULTI]["rr"] >= rows[GICP]["rr"] and rows[MULTI]["rr"] == 1.0
    assert rows[GICP]["rr"] == 0.0  # these pairs are 10-11 m apart
    assert data["losses"] == losses(rows)
    assert [e["method"] for e in data["losses"]] == [n for n in (NETWORK, POLISHED) if rows[n]["rr"] < 1.0]
    for name in ("recall.png", "attention.png"):
        png = (tmp_path / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_demo_text_table(tmp_path):
    res = CliRunner().invoke(app, ["demo", "--frames", "12", "--gap", "10", "--out", str(tmp_path), "--no-progress",
                                   "--threads", "1"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("method"))
    assert columns(lines[start]) == ["method", "RR %", "RTE m (succ)", "RRE deg (succ)", "RTE m (all)",
                                     "RRE deg (all)", "accepted %", "ms/pair"]
    assert set(lines[start + 1]) == {"-"}
    end = lines.index("", start)
    body = [columns(line) for line in lines[start + 2:end]]
    names = [c[0] for c in body]
    expected = [NETWORK, POLISHED, SEARCH, SEARCH_POLISHED, MULTI, KISS, GICP]
    assert names == [m for m in expected if m != KISS or kiss_installed()]
    for c in body:
        assert len(c) == 8 and 0.0 <= float(c[1]) <= 100.0 and 0.0 <= float(c[6]) <= 100.0
    rr = {c[0]: float(c[1]) for c in body}
    assert rr[MULTI] == 100.0 and rr[GICP] == 0.0
    said = [line for line in lines if " loses to " in line]
    if rr[NETWORK] < 100.0:
        assert f"{NETWORK} loses to {MULTI} on RR ({rr[NETWORK]:.1f} % against 100.0 %)" in said[0]
    assert "the network ran on 1 torch thread(s)" in res.output


def test_the_loss_line_names_the_classical_method():
    rows = {NETWORK: row(0.233, "learned"), POLISHED: row(0.967, "learned"), MULTI: row(0.967, "classical"),
            KISS: row(0.5, "classical"), GICP: row(0.0, "classical")}
    found = losses(rows)
    assert found == [{"method": NETWORK, "rr": 0.233,
                      "loses_to": [{"method": MULTI, "rr": 0.967}, {"method": KISS, "rr": 0.5}]}]
    assert loss_lines(found) == [
        "RegFormer++ (bundled) loses to GICP multi-scale (small_gicp) on RR (23.3 % against 96.7 %); "
        "also to KISS-ICP (pairwise) (50.0 %)"
    ]
    rows[POLISHED]["rr"] = 0.9
    assert [e["method"] for e in losses(rows)] == [NETWORK, POLISHED]
    # a network that beats every classical pipeline: nothing to say
    rows = {NETWORK: row(0.8, "learned"), MULTI: row(0.8, "classical"), GICP: row(0.1, "classical")}
    assert losses(rows) == [] and loss_lines([]) == []


def test_table_format():
    rows = {NETWORK: row(0.233, "learned"), POLISHED: row(1.0, "learned"), MULTI: {**row(0.0, "classical"),
            "rte_mean_success": None, "rre_mean_success": None}}
    lines = format_table(rows)
    assert len(lines) == 5 and set(lines[1]) == {"-"} and len(lines[1]) == len(lines[0])
    assert [columns(x) for x in lines[2:]] == [
        [NETWORK, "23.3", "0.500", "1.000", "2.000", "3.000", "25.0", "120"],
        [POLISHED, "100.0", "0.500", "1.000", "2.000", "3.000", "25.0", "120"],
        [MULTI, "0.0", "n/a", "n/a", "2.000", "3.000", "25.0", "120"],
    ]


def test_kiss_icp_row_is_skipped_with_the_reason_without_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "kiss_icp", None)
    methods, skipped = classical_methods()
    assert list(methods) == [MULTI, GICP]
    assert list(skipped) == [KISS] and "pip install kiss-icp" in skipped[KISS]
    monkeypatch.undo()
    if kiss_installed():
        methods, skipped = classical_methods()
        assert list(methods) == [MULTI, KISS, GICP] and skipped == {}
        assert methods[KISS].name == "kiss-icp"
