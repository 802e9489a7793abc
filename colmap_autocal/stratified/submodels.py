"""Folders of sub-models (COLMAP's ``sparse/0``, ``sparse/1``, ...): each upgraded on its own.

COLMAP's mappers write one model per connected part of the view graph.  They share no
points and, in general, no frame, so each is calibrated separately, with its own
certificate; ``largest`` keeps only the one with the most registered images (COLMAP's
own habit of reading ``sparse/0`` is not that: the mapper numbers models by order of
creation, not size).  A sub-model that cannot be upgraded (too small, degenerate
motion) is reported with its message and the others go on.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.validate import check_model_files
from colmap_autocal.stratified.upgrade import StageProgress, UpgradeOptions, UpgradeResult, upgrade_model

logger = logging.getLogger(__name__)

MODEL_STEMS = ("cameras", "images", "points3D")


def is_model_folder(path: Path) -> bool:
    """A COLMAP model folder: cameras, images and points3D, binary or text."""
    return any(all((path / f"{stem}.{ext}").is_file() for stem in MODEL_STEMS) for ext in ("bin", "txt"))


def submodel_folders(path: str | Path) -> tuple[Path, ...]:
    """The numbered sub-model folders of ``path`` (0/, 1/, ... in numeric order); () when ``path`` is a model itself."""
    path = Path(path)
    if not path.is_dir() or is_model_folder(path):
        return ()
    children = [child for child in path.iterdir() if child.name.isdigit() and child.is_dir() and is_model_folder(child)]
    return tuple(sorted(children, key=lambda child: int(child.name)))


@dataclass(frozen=True, eq=False)
class SubmodelResult:
    """One sub-model's upgrade, or why it has none."""

    name: str  # the folder's name, "0", "1", ...
    input_path: Path
    num_images: int  # registered images of the input
    result: UpgradeResult | None
    error: str = ""


def registered_images(path: Path) -> int:
    """Registered images of the model at ``path`` (AutocalError when pycolmap cannot read it)."""
    check_model_files(path)  # a forged count would make pycolmap allocate without bound (io/validate.py)
    try:
        return int(pycolmap.Reconstruction(str(path)).num_reg_images())
    except Exception as error:  # pycolmap raises ValueError/RuntimeError with C++ prefixes
        raise AutocalError(f"cannot read a COLMAP model here ({error})", path) from error


def upgrade_submodels(
    input_path: str | Path,
    output_dir: str | Path,
    options: UpgradeOptions = UpgradeOptions(),
    *,
    largest: bool = False,
    progress: StageProgress | None = None,
) -> tuple[SubmodelResult, ...]:
    """Upgrade every sub-model of ``input_path`` (or the largest) into ``output_dir/<name>``.

    AutocalError when the folder holds no sub-model or none could be upgraded.
    """
    folders = submodel_folders(input_path)
    if not folders:
        raise AutocalError("no sub-model folders (0/, 1/, ...) holding COLMAP models here", input_path)
    if largest:
        sizes = {folder: registered_images(folder) for folder in folders}
        folders = (max(folders, key=lambda folder: sizes[folder]),)
    results = upgrade_folders(folders, output_dir, options, progress)
    if all(r.result is None for r in results):
        raise AutocalError(
            "no sub-model could be upgraded: " + "; ".join(f"{r.name}: {r.error}" for r in results), input_path
        )
    return results


def upgrade_folders(
    folders: tuple[Path, ...], output_dir: str | Path, options: UpgradeOptions, progress: StageProgress | None = None
) -> tuple[SubmodelResult, ...]:
    """Each model folder upgraded into ``output_dir/<its name>``; a failure is recorded, not raised."""
    results = []
    for folder in folders:
        size = registered_images(folder)
        logger.info("sub-model %s: %d registered images", folder.name, size)
        try:
            result = upgrade_model(folder, Path(output_dir) / folder.name, options, progress)
        except AutocalError as error:
            logger.warning("sub-model %s not upgraded: %s", folder.name, error)
            results.append(SubmodelResult(folder.name, folder, size, None, str(error)))
            continue
        results.append(SubmodelResult(folder.name, folder, size, result))
    return tuple(results)


def sibling_submodels(model_path: str | Path) -> tuple[Path, ...]:
    """The other sub-models next to ``model_path`` (a mapper's ``sparse/<k>``); () when it has none."""
    model_path = Path(model_path)
    return tuple(f for f in submodel_folders(model_path.parent) if f.resolve() != model_path.resolve())


def submodel_entry(sub: SubmodelResult) -> dict:
    """The report's line for one sub-model: size, certificate, K of each camera, output or error."""
    result = sub.result
    return {
        "name": sub.name,
        "input": str(sub.input_path),
        "registered_images": sub.num_images,
        "certified": bool(result is not None and result.certified),
        "K": None if result is None else [K.tolist() for K in result.K_written],
        "output": None if result is None else str(result.output_path),
        "error": sub.error,
    }
