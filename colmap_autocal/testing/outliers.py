"""Gross outliers for the robustness tests and bench: observations moved to random pixels."""

from __future__ import annotations

import numpy as np
import pycolmap

from colmap_autocal.stratified.upgrade import bundle_adjustment_options


def with_random_pixel_outliers(
    model: pycolmap.Reconstruction, fraction: float, rng: np.random.Generator
) -> tuple[pycolmap.Reconstruction, int]:
    """A copy of ``model`` with ``fraction`` of its observations at uniform random pixels, and their count.

    The copy is then re-adjusted with K fixed, as a mapper would leave such tracks.
    """
    model = pycolmap.Reconstruction(model)
    observations = [(i, k) for i, image in model.images.items() for k, p in enumerate(image.points2D) if p.has_point3D()]
    chosen = rng.choice(len(observations), int(round(fraction * len(observations))), replace=False)
    for c in chosen:
        image_id, k = observations[c]
        camera = model.camera(model.image(image_id).camera_id)
        model.image(image_id).points2D[k].xy = rng.uniform([0.0, 0.0], [camera.width, camera.height])
    if len(chosen):
        pycolmap.bundle_adjustment(model, bundle_adjustment_options(refine_intrinsics=False))
    return model, len(chosen)
