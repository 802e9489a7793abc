"""Undistorted images and PINHOLE cameras of a calibrated model, for dense MVS and splatting.

Gaussian splatting, NeRF tools and COLMAP's own patch-match stereo read undistorted
images with PINHOLE (or SIMPLE_PINHOLE) cameras.  COLMAP's undistorter
(``pycolmap.undistort_images``, output type "COLMAP") writes them, with the model's
keypoints undistorted alike and the patch-match configuration:

    DIR/images/       undistorted images, of the size the cameras state
    DIR/sparse/       the model with PINHOLE cameras (binary, or text with ``text``)
    DIR/stereo/       patch-match configuration; DIR/run-colmap-*.sh

The folder is written atomically (a staging sibling renamed into place), never over or
into an input.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import cv2
import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.files import check_outputs_apart, check_replaceable, check_writable, replace_folder

logger = logging.getLogger(__name__)

# What COLMAP's undistorter writes; an existing output holding anything else is not replaced.
UNDISTORTED_ENTRIES = frozenset({"images", "sparse", "stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"})
LABEL = "undistorted output"


@dataclass(frozen=True)
class Undistorted:
    """The undistorted folder and its cameras."""

    path: Path
    num_images: int
    cameras: tuple[tuple[int, str, int, int, tuple[float, ...]], ...]  # (id, model, width, height, params)


def check_image_folder(image_dir: str | Path) -> None:
    """AutocalError unless ``image_dir`` (the model's images, for --undistort-to) is a folder."""
    if not Path(image_dir).is_dir():
        raise AutocalError("no such image folder (the images of the model, for --undistort-to)", image_dir)


def check_undistort_output(output_dir: str | Path, inputs: Mapping[str, str | Path | None]) -> None:
    """AutocalError when ``output_dir`` is, contains or lies in an input, holds foreign files, or cannot be written."""
    check_outputs_apart({LABEL: output_dir}, inputs, folders=frozenset({LABEL}))
    check_replaceable(output_dir, UNDISTORTED_ENTRIES, "what COLMAP's undistorter writes")
    check_writable(output_dir, f"{LABEL} folder", folder=True)


def _as_text(sparse: Path) -> None:
    """Rewrite the model in ``sparse`` as text files (COLMAP's undistorter writes binary)."""
    model = pycolmap.Reconstruction(str(sparse))
    for path in sparse.glob("*.bin"):
        path.unlink()
    model.write_text(str(sparse))


def undistort_model(
    model_dir: str | Path, image_dir: str | Path, output_dir: str | Path, *, text: bool = False
) -> Undistorted:
    """Undistort the images of the model at ``model_dir`` (found in ``image_dir``) into ``output_dir``.

    AutocalError when an image of the model is missing or cannot be undistorted (COLMAP
    only logs those).  The output is checked by :func:`check_undistort_output`.
    """
    model_dir, image_dir, output_dir = Path(model_dir), Path(image_dir), Path(output_dir)
    check_undistort_output(output_dir, {"model": model_dir, "images": image_dir})
    check_image_folder(image_dir)
    names = [image.name for image in pycolmap.Reconstruction(str(model_dir)).images.values()]
    missing = [name for name in names if not (image_dir / name).is_file()]
    if missing:
        raise AutocalError(
            f"{len(missing)} image(s) of the model are not in the image folder, e.g. {missing[0]}", image_dir
        )
    # COLMAP copies the images of a camera without distortion as they are, whatever they hold.
    for name in names:
        if not cv2.haveImageReader(str(image_dir / name)):
            raise AutocalError("not an image file (no decoder reads it)", image_dir / name)

    def fill(staging: Path) -> None:
        pycolmap.undistort_images(str(staging), str(model_dir), str(image_dir), output_type="COLMAP")
        written = {p.relative_to(staging / "images").as_posix() for p in (staging / "images").rglob("*") if p.is_file()}
        lost = sorted(set(names) - written)
        if lost:
            raise AutocalError(f"COLMAP's undistorter wrote no image for {len(lost)} of them, e.g. {lost[0]}", image_dir)
        if text:
            _as_text(staging / "sparse")

    replace_folder(output_dir, fill)
    model = pycolmap.Reconstruction(str(output_dir / "sparse"))
    cameras = tuple(
        (int(cid), cam.model_name, int(cam.width), int(cam.height), tuple(float(v) for v in cam.params))
        for cid, cam in sorted(model.cameras.items())
    )
    logger.info("undistorted %d images into %s (%s)", len(names), output_dir, ", ".join(c[1] for c in cameras))
    return Undistorted(output_dir, len(names), cameras)
