"""`tacpat experiment ...`: the JSON the issue specifies, the tables written, bad input refused."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tacpat.cli import app


def _run(args):
    return CliRunner().invoke(app, args, catch_exceptions=False)


@pytest.mark.slow
def test_table1_json_and_files(tmp_path):
    res = _run(["experiment", "table1", "--trials", "3", "--seed", "2", "--json", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    rows = out["rows"]
    assert {(r["hole_mm"], r["correction"]) for r in rows} == {
        (h, c) for h in (31.6, 30.7) for c in ("none", "paper_y", "full")}
    for r in rows:
        assert set(r) >= {"part", "hole_mm", "refinement", "trials", "inserted", "rate", "paper_rate"}
        assert r["trials"] == 3 and 0 <= r["inserted"] <= 3 and r["rate"] == r["inserted"] / 3
        assert r["refinement"] == (r["correction"] != "none")
    assert {r["paper_rate"] for r in rows} == {0.25, 0.95, 0.10, 0.60}
    for name in ("table1.md", "table1.csv", "table1_trials.csv", "table1.json"):
        assert (tmp_path / name).is_file()
    assert "paper" in (tmp_path / "table1.md").read_text()


@pytest.mark.slow
def test_table2_json(tmp_path):
    # exact depth: this checks the experiment, not perception's rate on reconstructed depth
    res = _run(["experiment", "table2", "--repeats", "2", "--depth-mode", "exact", "--json", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)["rows"]
    assert [r["offset_mm"] for r in rows] == [1.0, 2.0, 3.0, -1.0, -2.0, -3.0]
    assert sum(r["identified"] for r in rows) >= 6
    for r in rows:
        assert set(r) >= {"offset_mm", "estimated_mm", "error_mm", "error_pct", "paper_error_mm"}
        if r["identified"]:
            assert r["error_mm"] < 0.2 and r["estimated_mm"] * r["offset_mm"] > 0   # the sign of Y holds
    assert (tmp_path / "table2.csv").read_text().startswith("offset_mm,")


def test_bad_grasp_override_is_one_error_line(tmp_path):
    proc = subprocess.run([str(Path(sys.executable).parent / "tacpat"), "experiment", "table2", "--grasp", "pivot=corner",
                           "--out", str(tmp_path)], check=False, capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: --grasp 'pivot=corner'") and "squaring_pivot" in proc.stderr
    proc = subprocess.run([str(Path(sys.executable).parent / "tacpat"), "experiment", "table2", "--grasp",
                           "squaring_pivot=edge", "--out", str(tmp_path)], check=False, capture_output=True, text=True)
    assert proc.returncode == 2 and "squaring_pivot" in proc.stderr


def test_bad_detector_or_regrasp_override_is_one_error_line(tmp_path):
    tacpat = str(Path(sys.executable).parent / "tacpat")
    for args, named in ((["--regrasp", "max_regrasps=9"], "cell.regrasp"),
                        (["--detector", "sigma=4"], "xy_sigma_mm")):
        proc = subprocess.run([tacpat, "experiment", "pack", *args, "--out", str(tmp_path)], check=False,
                              capture_output=True, text=True)
        assert proc.returncode == 2 and proc.stderr.strip().startswith(f"error: {args[0]}"), proc.stderr
        assert named in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "pack.json").exists()
