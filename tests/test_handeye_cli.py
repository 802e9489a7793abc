"""`colmap-autocal handeye MODEL ROBOT_LOG` end to end on a small synthetic COLMAP model written with pycolmap."""

import json

import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.io.model import Observations, build_reconstruction
from colmap_autocal.testing.handeye_scenes import ball_scene
from colmap_autocal_cli.main import main


def _write_scene(tmp_path, noise=0.0, seed=51):
    scene = ball_scene(0, noise, n_points=40, n_poses=6, seed=seed)
    m = len(scene.names)
    observations = Observations(
        image_ids=np.arange(1, m + 1),
        image_names=scene.names,
        camera_ids=np.ones(m, dtype=np.int64),
        image_sizes=np.tile(scene.image_size, (m, 1)),
        point_ids=np.arange(1, len(scene.points_model) + 1),
        obs_image=scene.obs_pose,
        obs_point=scene.obs_point,
        obs_xy=scene.obs_xy,
        cam_from_world=scene.cam_from_world,
        K=scene.K,
        points_xyz=scene.points_model,
    )
    model = tmp_path / "sparse"
    model.mkdir()
    build_reconstruction(observations, scene.K[0], scene.cam_from_world, scene.points_model).write_binary(str(model))
    log = tmp_path / "robot_poses.csv"
    rows = ["image_name,tx,ty,tz,qw,qx,qy,qz"]
    for name, pose in zip(scene.names, scene.base_from_gripper):
        x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
        rows.append(",".join([name] + [f"{v:.17g}" for v in (*pose[:3, 3], w, x, y, z)]))
    log.write_text("\n".join(rows) + "\n")
    return scene, model, log


def test_cli_writes_the_report_of_the_contract(tmp_path, capsys):
    scene, model, log = _write_scene(tmp_path)
    report = tmp_path / "out" / "handeye.json"
    code = main(["handeye", str(model), str(log), "--report", str(report), "--baselines", "--workers", "2",
                 "--sigma-min", "0.3"])
    assert code == 0
    data = json.loads(report.read_text())
    for key in ("cam_from_gripper", "residual_linf_rad", "nodes", "seconds", "certified"):
        assert key in data
    assert data["certified"] is True and data["workers"] == 2
    x = np.array(data["cam_from_gripper"])
    assert np.allclose(x[:3, :3], scene.cam_from_gripper[:3, :3], atol=1e-6)
    assert np.allclose(x[:3, 3], scene.cam_from_gripper[:3, 3], atol=1e-3)  # mm, robot units kept
    assert data["residual_linf_rad"] < 1e-8
    assert set(data["baselines"]) == {"tsai", "park", "horaud", "andreff", "daniilidis"}
    assert not list(report.parent.glob(".*.tmp"))  # written atomically, no temporary left
    out = capsys.readouterr().out
    assert "cam_from_gripper" in out and "certified" in out


def test_cli_reports_a_log_image_missing_from_the_model(tmp_path, capsys):
    _, model, log = _write_scene(tmp_path)
    log.write_text(log.read_text() + "ghost.png,0,0,0,1,0,0,0\n")
    assert main(["handeye", str(model), str(log)]) == 2
    err = capsys.readouterr().err
    assert "robot_poses.csv" in err and "'ghost.png' (line 8)" in err and "not in the model" in err
    assert "Traceback" not in err


def test_cli_rejects_bad_workers(tmp_path, capsys):
    _, model, log = _write_scene(tmp_path)
    assert main(["handeye", str(model), str(log), "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
