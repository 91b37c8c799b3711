"""The benchmark tools in tools/ run: each answers --help, and the quick ones print their tables on
small inputs (the full benchmarks are run by hand; their tables are in docs/)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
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


@pytest.mark.slow
def test_bench_scale_cameras_row_runs_the_dome_end_to_end(tmp_path):
    from conftest import shared_path

    shared_path("data", "panoptic", "160906_band1")
    out = run_tool(tool("bench_scale.py"), "cameras", "--values", "5", "--work", str(tmp_path))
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
def test_bench_detect_compares_pose_backends_per_cpu_second():
    from conftest import shared_path

    videos = shared_path("data", "pose2sim_single", "videos")
    out = run_tool(tool("bench_detect.py"), "--models-dir", str(shared_path("models")), "--videos", str(videos),
                   "--frames", "2", "--compare-poses", "movenet", "movenet_thunder")
    rows = _rows(out, "cam0")
    assert {row[0] for row in rows} == {"cam01", "cam02", "cam03", "cam04"}, out[-2000:]
    assert all(float(row[2]) > 0 and float(row[3]) > 0 for row in rows), out[-2000:]


@pytest.mark.slow
def test_bench_detect_local_engine_gives_a_figure_per_camera_and_setting():
    from conftest import shared_path

    videos = shared_path("data", "pose2sim_single", "videos")
    out = run_tool(tool("bench_detect.py"), "--models-dir", str(shared_path("models")), "--videos", str(videos),
                   "--frames", "2", "--runs", "1", "--local", "movenet", "--local-settings", "default", "old")
    rows = _rows(out, "movenet")
    assert [row[1].split(" ")[0] for row in rows] == ["default", "old"], out[-2000:]
    for row in rows:  # four cameras, then the slowest camera, the stage's seconds and frames/s over all cameras
        assert len(row) == 2 + 4 + 3 and all(float(cell.split(" ")[0]) > 0 for cell in row[2:]), out[-2000:]
    assert "(-)" not in rows[0][2] and "(-)" in rows[1][2]  # per-CPU figures only for 1-thread workers


@pytest.mark.slow
def test_bench_detect_sessions_agree_with_each_other():
    from conftest import shared_path

    videos = shared_path("data", "pose2sim_single", "videos")
    out = run_tool(tool("bench_detect.py"), "--models-dir", str(shared_path("models")), "--videos", str(videos),
                   "--frames", "1", "--sessions")
    rows = [row for row in _rows(out, "") if row[0] not in ("model and session", "---")]
    assert len(rows) == 6, out[-2000:]
    assert all(float(row[3]) < 1e-4 for row in rows), out[-2000:]  # the variants compute the same outputs


@pytest.mark.slow
def test_eval_pose_crops_prints_a_row_per_backend_and_crop_scale():
    out = run_tool(tool("eval_pose_crops.py"), "--pose", "movenet", "--crop-scales", "1.0", "1.25")
    rows = _rows(out, "movenet")
    assert [row[1] for row in rows] == ["1", "1.25"], out[-2000:]
    assert all(int(row[2]) > 100 and 0 < float(row[3]) < 50 for row in rows), out[-2000:]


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


@pytest.mark.slow
def test_eval_noise_runs_shelf_with_and_without_noise(tmp_path):
    from conftest import shared_path
    from pme_sfm.scene import load_scene

    shelf = shared_path("data", "shelf")
    out = run_tool(tool("eval_noise.py"), "-o", str(tmp_path), "--shelf", str(shelf), "--levels", "0,2",
                   "--seeds", "1", "--frames", "60")
    summary = {line.split(" | ")[0]: line for line in out.splitlines() if line.endswith("|")
               and line.split(" | ")[0] in ("| 0", "| 2") and line.split(" | ")[1] == "5/5"}
    assert set(summary) == {"| 0", "| 2"}, out  # both levels, every camera registered
    assert "| 99.6 / 95.2 / 98.5 / 97.8 |" in summary["| 2"]  # the paper's 2x2 figures beside ours
    # the 2x2 scene is the clean one moved by at most 1 px per axis, joint by joint
    clean, noisy = load_scene(tmp_path / "n0_s0" / "scene"), load_scene(tmp_path / "n2_s0" / "scene")
    a, b = clean.poses["cam0"][0].keypoints, noisy.poses["cam0"][0].keypoints
    seen = a[..., 2] > 0
    assert 0 < np.abs(b - a)[seen][:, :2].max() <= 1.001 and np.array_equal(a[~seen], b[~seen])


def _convert_models():
    import importlib.util

    spec = importlib.util.spec_from_file_location("convert_models", tool("convert_models.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _collapse_mvn(model):
    """The inverse of the re-ID rewrite: each mvn<i>_* block back into one MeanVarianceNormalization
    node (what the Open Model Zoo file holds), so that the rewrite can be run on a real model here."""
    from onnx import helper

    g, nodes = model.graph, []
    for node in g.node:
        outs = [o for o in node.output if o.startswith("mvn")]
        if node.op_type == "ReduceMean" and outs and outs[0].endswith("_mean"):
            axes = next(list(a.ints) for a in node.attribute if a.name == "axes")
            nodes.append(("mvn", node.input[0], outs[0][:-len("_mean")], axes))
        elif node.op_type == "Div" and node.input[0].startswith("mvn") and node.input[0].endswith("_d"):
            kind, x, prefix, axes = next(n for n in nodes if isinstance(n, tuple) and n[2] == node.input[0][:-2])
            nodes[nodes.index((kind, x, prefix, axes))] = helper.make_node(
                "MeanVarianceNormalization", [x], [node.output[0]], axes=axes)
        elif not any(name.startswith("mvn") for name in list(node.input) + list(node.output)):
            nodes.append(node)
    del g.node[:]
    g.node.extend(nodes)
    kept = [i for i in g.initializer if i.name != "mvn_eps"]
    del g.initializer[:]
    g.initializer.extend(kept)
    return model


def test_reid_rewrite_gives_the_shared_file_back_from_mean_variance_normalization():
    import onnx
    import onnxruntime as ort

    from conftest import shared_path

    path = shared_path("models", "person_reid_retail_0287.onnx")
    convert = _convert_models()
    original = _collapse_mvn(onnx.load(str(path)))
    assert sum(n.op_type == "MeanVarianceNormalization" for n in original.graph.node) == 12
    rewritten, count = convert.rewrite_mean_variance_normalization(onnx.load_from_string(original.SerializeToString()))
    assert count == 12
    shared = onnx.load(str(path))
    assert [(n.op_type, list(n.input), list(n.output)) for n in rewritten.graph.node] == \
        [(n.op_type, list(n.input), list(n.output)) for n in shared.graph.node]
    import cv2

    image = cv2.imread(str(shared_path("data", "panoptic_pizza", "view_0.jpg")))
    crop = cv2.resize(image[100:480, 380:560], (128, 256))[..., ::-1].astype(np.float32)
    blob = np.ascontiguousarray(crop.transpose(2, 0, 1)[None])
    ours, theirs = (ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
                    .run(None, {"data": blob})[0] for m in (rewritten, shared))
    assert np.isfinite(ours).all() and np.allclose(ours, theirs, atol=1e-6)


@pytest.mark.slow
def test_convert_models_reproduces_movenet_lightning_from_the_tflite(tmp_path):
    pytest.importorskip("tf2onnx", reason="the converter's dependencies: pip install -e '.[convert]'")
    from conftest import shared_path

    models = shared_path("models")
    out = run_tool(tool("convert_models.py"), "-o", str(tmp_path), "--only", "lightning",
                   "--lightning-tflite", str(models / "movenet_lightning_int8.tflite"), "--compare", str(models),
                   "--data", str(shared_path("data")))
    assert "| movenet_lightning_int8w_floatact.onnx | 2D pose, MoveNet Lightning (default) | ok" in out
    row = next(line for line in out.splitlines() if line.startswith("| movenet_lightning") and " joints |" in line)
    joints, median, largest = (float(c.split()[0]) for c in row.split("|")[2:5])
    assert joints >= 100 and median < 0.5 and largest < 2.0, row  # the same model on real crops


def test_uint8_input_cast_keeps_the_model_output():
    """The Cast put in front of the converted Thunder graph: uint8 pixels in, the same output as before."""
    import onnx
    import onnxruntime as ort

    from conftest import shared_path

    model = onnx.load(str(shared_path("models", "person_reid_retail_0287.onnx")))
    cast = _convert_models().uint8_input(onnx.load_from_string(model.SerializeToString()))
    onnx.checker.check_model(cast)
    pixels = np.random.default_rng(0).integers(0, 256, (1, 3, 256, 128), dtype=np.uint8)
    runs = [ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]) for m in (model, cast)]
    assert runs[1].get_inputs()[0].name == "input_uint8" and runs[1].get_inputs()[0].type == "tensor(uint8)"
    before = runs[0].run(None, {"data": pixels.astype(np.float32)})[0]
    assert np.array_equal(runs[1].run(None, {"input_uint8": pixels})[0], before)


@pytest.mark.slow
def test_bench_run_times_the_whole_run_and_checks_the_cameras(tmp_path):
    scene = tmp_path / "scene"
    subprocess.run([str(Path(sys.executable).parent / "pme-sfm"), "-q", "synth", str(scene), "--set",
                    "num_frames=20"], check=True, capture_output=True)
    out = run_tool(tool("bench_run.py"), str(scene), "-o", str(tmp_path / "runs"), "--runs", "1")
    header, first, median = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| ")][:3]
    row = dict(zip((h.strip() for h in header), (c.strip() for c in first)))
    assert row["registered"] == "5/5" and float(row["rotation_deg_max"]) < 0.5
    assert float(row["wall_s"]) >= float(row["match_s"]) > 0 and int(row["mapper_runs"]) >= 1
    assert median[0].strip() == "this median"


@pytest.mark.slow
def test_bench_processes_compares_the_settings_and_their_outputs(tmp_path):
    scene = tmp_path / "scene"
    subprocess.run([str(Path(sys.executable).parent / "pme-sfm"), "-q", "synth", str(scene), "--set",
                    "num_frames=20"], check=True, capture_output=True)
    out = run_tool(tool("bench_processes.py"), str(scene), "-o", str(tmp_path / "runs"), "--processes", "1,2",
                   "--repeats", "1", "--sample-s", "0.2")
    header, *rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| ")]
    rows = [dict(zip((h.strip() for h in header), (c.strip() for c in row))) for row in rows]
    assert [r["processes"] for r in rows] == ["1", "2"] and all(r["same outputs as first"] == "yes" for r in rows)
    assert all(float(r["wall_s"]) > 0 and float(r["cpu_s"]) > 0 and float(r["peak_pss_mb"]) > 100 for r in rows)


@pytest.mark.slow
def test_bench_clustering_times_each_measure(tmp_path):
    out = run_tool(tool("bench_scale.py"), "clustering", "--cameras", "4", "--frames", "8", "--repeats", "1",
                   "--work", str(tmp_path))
    rows = {line.split("|")[1].strip(): line.split("|")[2:-1] for line in out.splitlines() if line.startswith("| ")}
    for name in ("appearance clustering", "geometry round: clustering with the pair cost"):
        assert float(rows[name][1]) > 0  # the median wall ms of this checkout
    # the whole round: the same clustering calls, with the epipolar costs (and the joints' normalisation) added
    whole, clustering = rows["geometry round: epipolar costs + clustering"], rows["geometry round: clustering with the pair cost"]
    assert float(whole[3]) > float(clustering[3])  # CPU ms medians


@pytest.mark.slow
def test_eval_2d_limit_exact_projections_give_the_true_cameras(synth_scene, tmp_path):
    """Exact projections of the calibrated people (scale 0) give the true cameras; the scene's own 2D noise
    (scale 1) costs a little; a row per residual kind."""
    root = synth_scene("default", num_frames=20, features=False)
    out = run_tool(tool("eval_2d_limit.py"), str(root), "--identities", str(root / "gt" / "identities.jsonl"),
                   "-o", str(tmp_path / "lim"), "--scales", "0,1", "--seeds", "0")
    rows = {(r[1].strip(), r[2].strip()): r for r in
            (line.split("|") for line in out.splitlines() if line.startswith("| ") and "---" not in line)
            if r[1].strip() != "residuals"}
    assert set(rows) == {("own", "0"), ("own", "1"), ("own - camera shift", "1"),
                         ("own - camera x joint shift", "1"), ("shuffled", "1")}
    assert rows[("own", "0")][5].strip() == "5/5" and float(rows[("own", "0")][6]) < 0.01
    assert 0.01 < float(rows[("own", "1")][6]) < 0.5 and float(rows[("own", "1")][4]) > 0.5  # median px
