"""The camera an image was taken with, from its EXIF tags (read by Pillow).

Used by ``group_by="exif"`` (:mod:`colmap_autocal.stratified.groups`): images of one
camera make and model at one focal length and image size share one K, as COLMAP's own
image reader assumes when it shares cameras by EXIF.
"""

from __future__ import annotations

from pathlib import Path

from PIL import Image, UnidentifiedImageError

from colmap_autocal.errors import AutocalError

# EXIF tag numbers (EXIF 2.32): Make and Model in IFD0, FocalLength in the Exif sub-IFD.
MAKE, MODEL, EXIF_IFD, FOCAL_LENGTH = 0x010F, 0x0110, 0x8769, 0x920A


def exif_camera(path: Path) -> tuple[str, str, float]:
    """(make, model, focal length in mm) of one image file.

    AutocalError naming the file when it is missing, not an image, or lacks one of the three tags.
    """
    if not path.is_file():
        raise AutocalError("no such image file (--group-by exif reads the images' EXIF)", path)
    try:
        with Image.open(path) as image:
            tags = image.getexif()
            exif = tags.get_ifd(EXIF_IFD)
    except (UnidentifiedImageError, OSError) as error:
        raise AutocalError(f"cannot read the image's EXIF ({error})", path) from None
    make, model, focal = tags.get(MAKE), tags.get(MODEL), exif.get(FOCAL_LENGTH)
    missing = [name for name, value in (("Make", make), ("Model", model), ("FocalLength", focal)) if value is None]
    if missing:
        raise AutocalError(
            f"the image has no EXIF {', '.join(missing)}: --group-by exif cannot tell its camera "
            "(use --group-by camera, folder or size)", path,
        )
    try:
        focal_mm = float(focal)
    except (TypeError, ValueError, ZeroDivisionError):
        raise AutocalError(f"the image's EXIF FocalLength {focal!r} is not a number", path) from None
    return str(make).strip("\x00 "), str(model).strip("\x00 "), focal_mm


def exif_camera_keys(image_path: str | Path, names: tuple[str, ...]) -> tuple[str, ...]:
    """'MAKE MODEL f=FOCALmm' of every image ``image_path / name``, in ``names`` order."""
    keys = []
    for name in names:
        make, model, focal = exif_camera(Path(image_path) / name)
        keys.append(f"{make} {model} f={focal:g}mm")
    return tuple(keys)
