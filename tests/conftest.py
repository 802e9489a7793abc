"""Shared set-ups: the CLI as a user runs it, its one-line errors, tiny scene folders."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_autocal_cli.main import main

SAMPLES = Path(__file__).resolve().parents[1] / "sample_scenes"


@pytest.fixture
def cli(capsys) -> Callable[..., tuple[int, str, str]]:
    """``cli("run", SCENE, ...)`` -> (exit code, stdout, stderr) of ``colmap-autocal``."""

    def run(*argv: str) -> tuple[int, str, str]:
        code = main([str(a) for a in argv])
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run


@pytest.fixture
def one_line_error() -> Callable[..., None]:
    """``one_line_error(code, err, *fragments)``: exit 2, one line, no traceback, each fragment in it."""

    def check(code: int, err: str, *fragments: str) -> None:
        assert code == 2, err
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1, err
        assert "Traceback" not in err
        for fragment in fragments:
            assert fragment in lines[0], lines[0]

    return check


def _snapshot(scene: Path) -> dict[str, str]:
    return {
        path.relative_to(scene).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(scene.rglob("*"))
        if path.is_file() and path.relative_to(scene).parts[0] != "autocal"
    }


@pytest.fixture
def snapshot() -> Callable[[Path], dict[str, str]]:
    """``snapshot(scene)``: sha256 of every file under ``scene`` outside ``scene/autocal``."""
    return _snapshot


@pytest.fixture
def samples() -> Path:
    """The bundled sample scenes (read only: copy before running on them)."""
    return SAMPLES


@pytest.fixture
def noise_images() -> Callable[..., None]:
    """``noise_images(folder, names, size=(64, 48), seed=0)``: random images COLMAP can read."""
    return write_noise_images


def write_noise_images(folder: Path, names: list[str], size: tuple[int, int] = (64, 48), seed: int = 0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in names:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


@pytest.fixture
def model_scene(tmp_path) -> Callable[[int], tuple[Path, list[str]]]:
    """``model_scene(num_frames)``: SCENE/sparse/0 from pycolmap's synthesizer (320 x 240 PINHOLE) and noise images."""

    def make(num_frames: int) -> tuple[Path, list[str]]:
        options = pycolmap.SyntheticDatasetOptions()
        options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, num_frames
        options.num_points3D = 60
        options.camera_width, options.camera_height = 320, 240
        options.camera_model_id = pycolmap.CameraModelId.PINHOLE
        options.camera_params = [300.0, 300.0, 160.0, 120.0]
        pycolmap.set_random_seed(1)
        model = pycolmap.synthesize_dataset(options)
        scene = tmp_path / "scene"
        (scene / "sparse" / "0").mkdir(parents=True)
        model.write(str(scene / "sparse" / "0"))
        names = sorted(image.name for image in model.images.values())
        write_noise_images(scene / "images", names, size=(320, 240))
        return scene, names

    return make
