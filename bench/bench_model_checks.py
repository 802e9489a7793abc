"""The model checks read_model runs before pycolmap (io/validate.py) beside pycolmap's own read of the same model.

    python bench/bench_model_checks.py                        # 300 images, 20000 points, ~6 M points2D
    python bench/bench_model_checks.py --frames 100 --points 5000

pycolmap's synthetic dataset is written as a text and as a binary model; for each, the
time of pycolmap.Reconstruction(folder) and of the checks (text: check_text_model,
binary: check_binary_model), their ratio, and the checks' peak Python memory (measured
in a second pass under tracemalloc, which slows allocation, so not timed).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

import pycolmap

from colmap_autocal.io.validate import check_binary_model, check_text_model


def parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300, help="images of the synthetic model")
    parser.add_argument("--points", type=int, default=20000, help="3D points (each seen by every image)")
    return parser.parse_args()


def seconds(call) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def main() -> None:
    args = parse()
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, args.frames
    options.num_points3D = args.points
    pycolmap.set_random_seed(1)
    model = pycolmap.synthesize_dataset(options)
    observations = sum(len(image.points2D) for image in model.images.values())
    print(f"{model.num_reg_images()} images, {model.num_points3D()} points, {observations} points2D")
    with tempfile.TemporaryDirectory(prefix="bench-model-checks-") as work:
        for kind, write, check in (("text", model.write_text, check_text_model),
                                   ("binary", model.write_binary, check_binary_model)):
            folder = Path(work) / kind
            folder.mkdir()
            write(str(folder))
            megabytes = sum(p.stat().st_size for p in folder.iterdir()) / 1e6
            read = seconds(lambda: pycolmap.Reconstruction(str(folder)))
            checked = seconds(lambda: check(folder))
            tracemalloc.start()
            check(folder)
            peak = tracemalloc.get_traced_memory()[1] / 1e6
            tracemalloc.stop()
            print(f"{kind:>6} model {megabytes:6.0f} MB: pycolmap read {read:6.2f} s, checks {checked:6.2f} s "
                  f"({checked / read:.2f}x the read), checks' peak Python memory {peak:.1f} MB")


if __name__ == "__main__":
    main()
