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


def test_bench_blas_threads_compares_both_settings(synth_scene):
    scene = synth_scene("easy", num_frames=10)
    out = run_tool(tool("bench_blas_threads.py"), str(scene), "--repeats", "1")
    assert "| one BLAS thread |" in out and "identities identical: True" in out


@pytest.mark.slow
def test_eval_pair_support_prints_unrelated_pairs():
    out = run_tool(tool("eval_pair_support.py"), "--count", "1")
    assert "| 1 vs 2 people (seeds 100, 200) |" in out


# ----------------------------------------------------------------------------- each benchmark on a small input
# (slow tier: they run the whole pipeline; the full benchmarks and their tables are in docs/)

def _rows(out: str, first_cell: str) -> list[list[str]]:
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in out.splitlines()
            if line.startswith(f"| {first_cell}")]


@pytest.mark.slow
def test_eval_matching_scores_a_small_preset():
    out = run_tool(tool("eval_matching.py"), "--presets", "easy", "--frames", "12")
    rows = _rows(out, "Stage `match` (appearance+geometry), ids over all frames")
    assert rows and all(float(value) > 0.9 for value in rows[0][1:5]), out[-2000:]


@pytest.mark.slow
def test_eval_reconstruction_prints_the_camera_errors(synth_scene, tmp_path):
    scene = synth_scene("easy", num_frames=12)
    out = run_tool(tool("eval_reconstruction.py"), str(scene), str(tmp_path / "run"), "--run")
    row = _rows(out, "estimated cameras")[0]
    assert row[1] == "4/4" and float(row[2]) < 2.0, out[-2000:]


@pytest.mark.slow
def test_eval_scale_prints_the_scale_error_of_one_seed(tmp_path):
    out = run_tool(tool("eval_scale.py"), "-o", str(tmp_path), "--preset", "easy", "--seeds", "1", "--frames", "30")
    row = _rows(out, "within 3%")[0]
    assert row[2:] and all(cell.endswith("/1") for cell in row[2:]), out[-2000:]  # the one seed was scored


@pytest.mark.slow
def test_hostile_inputs_every_case_gets_its_expected_answer():
    out = run_tool(tool("hostile_inputs.py"))
    rows = [line for line in out.splitlines() if line.startswith("| ") and not line.startswith("| case")]
    assert len(rows) > 20 and all(line.rstrip().endswith("| yes |") for line in rows), out[-3000:]


@pytest.mark.slow
def test_bench_detect_times_each_step_on_the_real_videos():
    from conftest import shared_path

    videos = shared_path("data", "pose2sim_single", "videos")
    out = run_tool(tool("bench_detect.py"), "--models-dir", str(shared_path("models")), "--videos", str(videos),
                   "--frames", "2", "--runs", "1")
    assert {row[0] for row in _rows(out, "cam0")} == {"cam01", "cam02", "cam03", "cam04"}, out[-2000:]


@pytest.mark.slow
def test_eval_joints2d_prints_a_row_per_signal_and_scene(synth_scene, tmp_path):
    scene = synth_scene("easy", num_frames=20)
    out = run_tool(tool("eval_joints2d.py"), "-o", str(tmp_path), "--variants", "default,smooth_2d_frames 5",
                   "--scene", f"easy={scene},{scene / 'gt' / 'identities.jsonl'}")
    rows = [line.split("|")[1:4] for line in out.splitlines() if "| easy |" in line]
    assert [[c.strip() for c in r] for r in rows] == [["default", "easy", "4/4"],
                                                       ["smooth_2d_frames 5", "easy", "4/4"]], out[-2000:]


@pytest.mark.slow
def test_eval_real_reconstructs_the_pizza_views(tmp_path):
    from conftest import shared_path

    out = run_tool(tool("eval_real.py"), "-o", str(tmp_path), "--scenes", "pizza",
                   "--models-dir", str(shared_path("models")))
    assert _rows(out, "pizza"), out[-2000:]
    assert (tmp_path / "pizza" / "result" / "overlays" / "all_views.jpg").is_file()
