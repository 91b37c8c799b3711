"""`pme-sfm models check`: the model files of ../shared/models are found, open with their backends'
signatures and are the tested files; a missing, truncated or wrong file is named with what to do."""
from __future__ import annotations

import shutil

from pme_sfm import cli
from pme_sfm.detect import models


def test_the_shared_models_are_the_tested_files(shared_dir, capsys):
    rows = {r["file"]: r for r in models.check(shared_dir / "models")}
    for name in ("yolox_nano.onnx", "movenet_lightning_int8w_floatact.onnx", "movenet_thunder.onnx",
                 "person_reid_retail_0287.onnx"):
        assert rows[name]["status"] == "ok, tested file", rows[name]
    assert rows["rtmpose-m_simcc-body7_pt-body7_420e-256x192.onnx"]["status"] == "missing"
    assert cli.main(["models", "check", str(shared_dir / "models")]) == 0
    assert "ok, tested file" in capsys.readouterr().out


def test_missing_truncated_and_wrong_files_are_named(shared_dir, tmp_path, caplog):
    (tmp_path / "yolox_nano.onnx").write_bytes((shared_dir / "models" / "yolox_nano.onnx").read_bytes()[:1000])
    # a re-ID model where the pose model belongs
    shutil.copy(shared_dir / "models" / "person_reid_retail_0287.onnx",
                tmp_path / "movenet_lightning_int8w_floatact.onnx")
    rows = {r["file"]: r for r in models.check(tmp_path)}
    assert rows["yolox_nano.onnx"]["status"] in ("wrong signature", "unreadable")
    assert rows["movenet_lightning_int8w_floatact.onnx"]["status"] == "wrong signature"
    assert "expected image" in rows["movenet_lightning_int8w_floatact.onnx"]["detail"]
    assert rows["person_reid_retail_0287.onnx"]["status"] == "missing"
    assert "open_model_zoo" in rows["person_reid_retail_0287.onnx"]["detail"]
    assert cli.main(["models", "check", str(tmp_path)]) == 1
    assert "yolox_nano.onnx" in caplog.text
    assert cli.main(["models", "check", str(tmp_path / "nowhere")]) == 2
