"""Folders of sub-models (sparse/0, sparse/1): each upgraded with its own certificate, or the largest."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.submodels import submodel_folders, upgrade_submodels
from colmap_autocal.stratified.upgrade import UpgradeOptions
from colmap_autocal.testing.synthetic import wrong_intrinsics_model
from colmap_autocal_cli.main import main

# .ci/run runs these again at the lowest supported pycolmap
pytestmark = pytest.mark.pycolmap_api

F_TRUE = {"0": 900.0, "1": 1200.0}
OPTIONS = UpgradeOptions(metric_max_seconds=5.0, bundle_adjust=True)


@pytest.fixture
def sparse(tmp_path):
    """sparse/0 of 12 views (f 900) and sparse/1 of 8 views (f 1200), both written with f 600."""
    for name, views, seed in (("0", 12, 1), ("1", 8, 2)):
        model, _ = wrong_intrinsics_model(views, 0.0, seed, f_true=F_TRUE[name], principal_point_offset=30.0)
        (tmp_path / "sparse" / name).mkdir(parents=True)
        model.write_binary(str(tmp_path / "sparse" / name))
    return tmp_path / "sparse"


def test_every_submodel_is_calibrated(sparse, tmp_path):
    assert [f.name for f in submodel_folders(sparse)] == ["0", "1"] and submodel_folders(sparse / "0") == ()
    results = upgrade_submodels(sparse, tmp_path / "out", OPTIONS)
    assert [(r.name, r.num_images) for r in results] == [("0", 12), ("1", 8)]
    for sub in results:
        assert sub.result.certified and abs(sub.result.K[0, 0] / F_TRUE[sub.name] - 1) < 5e-3
        assert (tmp_path / "out" / sub.name / "cameras.bin").is_file()
    only = upgrade_submodels(sparse, tmp_path / "largest", OPTIONS, largest=True)
    assert [r.name for r in only] == ["0"] and not (tmp_path / "largest" / "1").exists()
    with pytest.raises(AutocalError, match="no sub-model"):
        upgrade_submodels(tmp_path / "out" / "0", tmp_path / "x", OPTIONS)


def test_cli_upgrade_of_a_sparse_folder_reports_each(sparse, tmp_path, capsys):
    report = tmp_path / "report.json"
    code = main(["upgrade", str(sparse), str(tmp_path / "out"), "--report", str(report), "--max-seconds", "5"])
    assert code == 0
    data = json.loads(report.read_text())
    assert [s["name"] for s in data["submodels"]] == ["0", "1"] and all(s["certified"] for s in data["submodels"])
    for entry in data["submodels"]:
        assert abs(np.array(entry["K"])[0, 0] / F_TRUE[entry["name"]] - 1) < 0.02
    out = capsys.readouterr().out
    assert "sub-model 0 (12 images)" in out and "sub-model 1 (8 images)" in out
    assert main(["upgrade", str(sparse), str(tmp_path / "one"), "--largest", "--report", str(report)]) == 0
    assert [s["name"] for s in json.loads(report.read_text())["submodels"]] == ["0"]


def test_run_calibrates_every_submodel_of_the_scene(sparse, cli, noise_images):
    scene = sparse.parent
    models = [pycolmap.Reconstruction(str(sparse / folder)) for folder in ("0", "1")]
    noise_images(scene / "images", sorted({image.name for model in models for image in model.images.values()}))
    code, out, err = cli("run", scene, "--max-seconds", "5")
    assert code == 0, err
    report = json.loads((scene / "autocal" / "report.json").read_text())
    assert [(s["name"], s["registered_images"]) for s in report["submodels"]] == [("0", 12), ("1", 8)]
    for entry in report["submodels"]:
        assert entry["certified"] and abs(entry["K"][0][0][0] / F_TRUE[entry["name"]] - 1) < 5e-3
    assert (scene / "autocal" / "submodels" / "1" / "cameras.bin").is_file() and "sub-model 1 (8 images)" in out
    assert cli("run", scene, "--largest", "--max-seconds", "5")[0] == 0
    assert [s["name"] for s in json.loads((scene / "autocal" / "report.json").read_text())["submodels"]] == ["0"]
