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
    out = run_tool(tool("bench_scale.py"), "subset", "--frames", "20", "--max-mapping-frames", "none,10",
                   "--work", str(tmp_path))
    rows = [line for line in out.splitlines() if line.startswith("| 20 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["none", "10"]


@pytest.mark.slow
def test_bench_scale_frames_times_every_stage_of_each_length(tmp_path):
    out = run_tool(tool("bench_scale.py"), "frames", "--frames", "30,60", "--identities", "gt",
                   "--reference", "60", "--work", str(tmp_path))
    lines = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| ")]
    tables = [lines[0:3], lines[3:6]]
    for table in tables:  # seconds, then peak memory: a header and a row per length
        assert table[0][0].strip() == "frames" and [r[0].strip() for r in table[1:]] == ["30", "60"]
        assert all(float(c) >= 0 for r in table[1:] for c in r[1:] if c.strip() not in ("-", "all", "gt ids"))
    seconds = {h.strip(): c.strip() for h, c in zip(tables[0][0], tables[0][2])}
    assert seconds["rotation change vs 60 deg"] == "0.0000" and float(seconds["rotation_deg_max"]) < 0.5


def test_bench_blas_threads_compares_both_settings(synth_scene):
    scene = synth_scene("easy", num_frames=10)
    out = run_tool(tool("bench_blas_threads.py"), str(scene), "--repeats", "1")
    assert "| one BLAS thread |" in out and "identities identical: True" in out


@pytest.mark.slow
def test_eval_pair_support_prints_unrelated_pairs():
    out = run_tool(tool("eval_pair_support.py"), "--count", "1")
    assert "| 1 vs 2 people (seeds 100, 200) |" in out
