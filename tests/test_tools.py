"""The benchmark tools in tools/ run: each answers --help, and the quick ones print their tables on
small inputs (the full benchmarks are run by hand; their tables are in docs/)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

TOOLS = sorted((Path(__file__).resolve().parents[1] / "tools").glob("*.py"))


def run_tool(tool: Path, *args: str, timeout: float = 600) -> str:
    proc = subprocess.run([sys.executable, str(tool), *args], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.parametrize("tool", TOOLS, ids=[t.name for t in TOOLS])
def test_tool_answers_help(tool):
    assert "usage:" in run_tool(tool, "--help", timeout=120)


def tool(name: str) -> Path:
    return next(t for t in TOOLS if t.name == name)


@pytest.mark.slow
def test_bench_scale_prints_a_row_per_setting(tmp_path):
    out = run_tool(tool("bench_scale.py"), "--frames", "20", "--max-mapping-frames", "none,10",
                   "--work", str(tmp_path))
    rows = [line for line in out.splitlines() if line.startswith("| 20 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["none", "10"]


@pytest.mark.slow
def test_bench_scale_cameras_row_runs_the_dome_end_to_end(tmp_path):
    from conftest import shared_path

    shared_path("data", "panoptic", "160906_band1")
    out = run_tool(tool("bench_scale.py"), "--frames", "none", "--cameras", "5", "--work", str(tmp_path))
    row = next(line for line in out.splitlines() if line.startswith("| 5 |")).split("|")
    assert row[8].strip() == "5/5" and float(row[9]) < 1.0  # every camera registered, within 1 degree


def test_bench_blas_threads_compares_both_settings(synth_scene):
    scene = synth_scene("easy", num_frames=10)
    out = run_tool(tool("bench_blas_threads.py"), str(scene), "--repeats", "1")
    assert "| one BLAS thread |" in out and "identities identical: True" in out


@pytest.mark.slow
def test_eval_pair_support_prints_unrelated_pairs():
    out = run_tool(tool("eval_pair_support.py"), "--count", "1")
    assert "| 1 vs 2 people (seeds 100, 200) |" in out
