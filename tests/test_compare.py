"""`colmap-autocal compare`: error measures, the table, the ground-truth file, and one synthetic
scene whose principal point is 100 px off centre (COLMAP's mappers keep it at the centre)."""

from __future__ import annotations

import json
import math
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.pipeline.colmap import Intrinsics
from colmap_autocal.pipeline.compare import (
    Comparison,
    MethodRow,
    comparison_dict,
    format_table,
    intrinsics_errors,
    read_truth,
)
from colmap_autocal.testing.datasets import synthesize_colmap_dataset
from colmap_autocal_cli.main import main


def test_intrinsics_errors_against_the_truth():
    truth = Intrinsics(1000.0, 1000.0, 600.0, 400.0)
    e = intrinsics_errors(Intrinsics(1010.0, 995.0, 603.0, 396.0, skew=0.5), truth)
    assert e["fx_percent"] == pytest.approx(1.0)
    assert e["fy_percent"] == pytest.approx(-0.5)
    assert (e["cx_px"], e["cy_px"], e["skew_px"]) == pytest.approx((3.0, -4.0, 0.5))
    assert e["principal_point_px"] == pytest.approx(5.0)
    assert e["focal_percent"] == pytest.approx(1.0)


def test_read_truth_accepts_K_or_params_and_names_bad_files(tmp_path):
    (tmp_path / "k.json").write_text(json.dumps({"K": [[900, 1, 310], [0, 905, 250], [0, 0, 1]]}))
    assert read_truth(tmp_path / "k.json") == Intrinsics(900.0, 905.0, 310.0, 250.0, skew=1.0)
    (tmp_path / "p.json").write_text(json.dumps({"params": [900, 905, 310, 250]}))
    assert read_truth(tmp_path / "p.json") == Intrinsics(900.0, 905.0, 310.0, 250.0)
    (tmp_path / "bad.json").write_text(json.dumps({"focal": 900}))
    with pytest.raises(AutocalError, match="bad.json.*'K'"):
        read_truth(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(AutocalError, match="broken.json"):
        read_truth(tmp_path / "broken.json")


def test_table_lists_every_method_and_its_errors():
    truth = Intrinsics(800.0, 800.0, 400.0, 300.0)
    rows = (
        MethodRow("colmap_incremental", Intrinsics(808.0, 808.0, 320.0, 240.0), 0.9, 3.0, 10, 10),
        MethodRow("colmap_global", None, math.nan, math.nan, 0, 10, note="view-graph calibration failed"),
        MethodRow("colmap_autocal", Intrinsics(800.8, 799.2, 401.0, 299.0), 0.4, 6.0, 10, 10, certified=True),
    )
    comparison = Comparison("toy", rows, truth, (800, 600), 1.5)
    table = format_table([comparison])
    assert "colmap_global" in table and "failed: view-graph calibration failed" in table
    line = next(line for line in table.splitlines() if "colmap_incremental" in line)
    assert line.split()[-5:] == ["1.00", "1.00", "-80.0", "-60.0", "100.0"]
    entry = comparison_dict(comparison)["methods"][2]
    assert entry["errors"]["principal_point_px"] == pytest.approx(math.sqrt(2))
    json.dumps(comparison_dict(comparison), allow_nan=False)  # strict JSON: NaN became null


def test_compare_with_the_principal_point_off_centre_writes_only_autocal(tmp_path, capsys):
    """COLMAP's peers keep cx, cy at the centre; colmap-autocal finds the true one (8 views, 0.5 px noise).

    The scene's matches are given as SCENE/database.db (a seeded pycolmap synthetic
    scene); that file stays byte-identical and only SCENE/autocal/ is added.
    """
    pycolmap.logging.minloglevel = 2
    truth = Intrinsics(1100.0, 1100.0, 592.0, 444.0)
    data = synthesize_colmap_dataset(tmp_path / "synthetic", seed=3, true_intrinsics=truth, num_frames=8,
                                     num_points3D=200)
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    # A scene needs readable images; the synthetic matches have none, one placeholder stands in.
    cv2.imwrite(str(scene / "images" / "placeholder.png"), np.zeros((8, 8), np.uint8))
    shutil.copy(data.database_path, scene / "database.db")
    (scene / "truth.json").write_text(json.dumps({"params": [truth.fx, truth.fy, truth.cx, truth.cy]}))
    original = (scene / "database.db").read_bytes()
    code = main(["compare", str(scene), "--truth", str(scene / "truth.json")])
    out = capsys.readouterr().out
    assert code == 0
    assert (scene / "database.db").read_bytes() == original
    assert sorted(p.name for p in scene.iterdir()) == ["autocal", "database.db", "images", "truth.json"]
    saved = json.loads((scene / "autocal" / "compare.json").read_text())
    methods = {m["method"]: m for m in saved["methods"]}
    assert set(methods) == {"colmap_incremental", "colmap_global", "colmap_autocal_certified", "colmap_autocal"}
    ours, incremental = methods["colmap_autocal"], methods["colmap_incremental"]
    assert ours["certified"]
    assert abs(ours["errors"]["fx_percent"]) < 1.0 and abs(ours["errors"]["fy_percent"]) < 1.0
    assert ours["errors"]["principal_point_px"] < 0.01 * 1024
    assert incremental["errors"]["principal_point_px"] == pytest.approx(100.0, abs=1e-6)  # fixed at the centre
    assert ours["mean_reprojection_error"] < incremental["mean_reprojection_error"]
    assert "colmap_autocal" in out and "dpp px" in out
