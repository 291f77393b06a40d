"""COLMAP / GLOMAP structure from motion on a dataset folder, as a baseline for lgu-recon.

``python benchmarks/colmap_sfm.py DATASET OUT [--mapper incremental|global] [--end N] [--stride S]
[--unknown-focal]``

Runs pycolmap on the images of ``DATASET`` (``rgb.txt`` order, else the image folder's order,
see :func:`lgu_recon.eval.colmap.image_timestamps`) with the known intrinsics of its
``calib.txt``: one shared camera (PINHOLE, or OPENCV / FULL_OPENCV when the file has
distortion) whose intrinsics are fixed, never refined.  With ``--unknown-focal`` the calibration
is not read and COLMAP runs as its users run it on uncalibrated images: one shared SIMPLE_RADIAL
camera from its prior (focal 1.2 * max(W, H), principal point at the centre), focal and k1
refined by its bundle adjustments, the principal point kept (COLMAP's defaults).  Pipeline: SIFT on the CPU at most
``--max-image-size`` (1024) pixels on the longer side, sequential matching with COLMAP's
defaults (``--overlap`` 10, quadratic overlap, no loop detection; note that since COLMAP 3.12
quadratic overlap pairs image ``i`` only with ``i+1, i+2, i+4, ..., i+512``, and
``--linear-overlap`` gives the next 10 images instead), then the incremental (COLMAP) or global
(GLOMAP) mapper, seeded (``--seed``) for repeatable runs.  The model with the most registered
images is written in COLMAP's binary format to ``OUT/sparse``; ``OUT/database.db`` holds the
features and matches and ``OUT/sfm.json`` the counts and stage times.  Prints
``registered R/N images``; exit code 0, or 1 when no image was registered, 2 for bad input.

``--end N`` / ``--stride S`` select the images ``[:N:S]``, as lgu-recon's options do.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

MAPPERS = ("incremental", "global")
DEFAULT_MAX_IMAGE_SIZE = 1024
DEFAULT_OVERLAP = 10
DEFAULT_SEED = 0
MIN_MODEL_SIZE = 3
"""Smallest model kept (COLMAP's incremental default, 10, would drop every model of a short
sequence); the largest model is the result either way."""


@dataclass
class SfmResult:
    """Outcome of :func:`run_sfm`: ``registered`` of ``total`` images in the model at ``model``
    (``None`` when no model could be built), stage times in seconds."""

    dataset: str
    mapper: str
    total: int
    registered: int
    model: str | None
    num_models: int
    num_points3D: int
    camera_model: str
    camera_params: list[float] = field(default_factory=list)  # the model's camera, input pixels
    times_s: dict[str, float] = field(default_factory=dict)


def camera_for(calib) -> tuple[str, list[float]]:
    """COLMAP camera model name and parameters for a :class:`lgu_recon.io.calib.Calibration`."""
    base = [calib.fx, calib.fy, calib.cx, calib.cy]
    dist = list(calib.dist)
    if not any(k != 0.0 for k in dist):
        return "PINHOLE", base
    if len(dist) == 4:
        return "OPENCV", base + dist  # k1 k2 p1 p2
    # FULL_OPENCV: k1 k2 p1 p2 k3 k4 k5 k6 (OpenCV's order too)
    return "FULL_OPENCV", base + (dist + [0.0] * 8)[:8]


def run_sfm(
    dataset: Path,
    out: Path,
    mapper: str = "incremental",
    *,
    end: int | None = None,
    stride: int = 1,
    max_image_size: int = DEFAULT_MAX_IMAGE_SIZE,
    overlap: int = DEFAULT_OVERLAP,
    quadratic_overlap: bool = True,
    seed: int = DEFAULT_SEED,
    unknown_focal: bool = False,
    overwrite: bool = False,
    verbose: bool = False,
) -> SfmResult:
    """Run SfM on the images ``[:end:stride]`` of ``dataset`` (lgu-recon's ``--end`` and
    ``--stride``), writing into ``out``; with ``unknown_focal`` from COLMAP's own prior camera,
    refined (see the module's docstring), else with ``calib.txt``'s camera, fixed.

    Raises:
        InputError: the dataset has no (selected) images or (without ``unknown_focal``) no
            readable ``calib.txt``.
        FileExistsError: ``out`` exists and is not empty, without ``overwrite``.
    """
    import pycolmap

    from lgu_recon.errors import InputError
    from lgu_recon.eval.colmap import image_timestamps
    from lgu_recon.io.calib import read_calib
    from lgu_recon.io.calib import CALIB_FILE_NAME

    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
    dataset, out = Path(dataset), Path(out)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    names = list(image_timestamps(dataset))[:end:stride]
    if not names:
        raise InputError(f"no images of {dataset} selected (end {end}, stride {stride})")
    calib_path = dataset / CALIB_FILE_NAME
    if unknown_focal:
        camera_model, params = "SIMPLE_RADIAL", []  # COLMAP's default model and prior
    elif not calib_path.is_file():
        raise InputError(f"{calib_path} not found; the COLMAP baseline needs known intrinsics "
                         "(or pass --unknown-focal)")
    else:
        camera_model, params = camera_for(read_calib(calib_path))
    refine = unknown_focal  # COLMAP's defaults refine focal and k1; a calibration stays fixed

    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty; pass --overwrite")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    database = out / "database.db"
    work = out / "mapper"
    work.mkdir()
    if not verbose:
        pycolmap.logging.minloglevel = 2  # warnings and errors only
    pycolmap.set_random_seed(seed)
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    reader.camera_params = ",".join(f"{p:.10g}" for p in params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.use_gpu = False
    pycolmap.extract_features(
        database, dataset, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
    )
    times["features"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    pairing.quadratic_overlap = quadratic_overlap
    pairing.loop_detection = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    pycolmap.match_sequential(
        database, matching_options=matching, pairing_options=pairing,
        verification_options=verification, device=pycolmap.Device.cpu,
    )
    times["matching"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.ba_refine_focal_length = refine
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = refine
        opts.mapper.abs_pose_refine_focal_length = refine
        opts.mapper.abs_pose_refine_extra_params = refine
        opts.min_model_size = MIN_MODEL_SIZE
        opts.random_seed = seed
        opts.mapper.random_seed = seed
        opts.triangulation.random_seed = seed
        opts.image_names = names
        models = pycolmap.incremental_mapping(database, dataset, work, options=opts)
    else:
        opts = pycolmap.GlobalPipelineOptions()
        opts.min_model_size = MIN_MODEL_SIZE
        opts.random_seed = seed
        opts.image_names = names
        gm = opts.mapper
        gm.random_seed = seed
        gm.bundle_adjustment.refine_focal_length = refine
        gm.bundle_adjustment.refine_principal_point = False
        gm.bundle_adjustment.refine_extra_params = refine
        gm.bundle_adjustment.ceres.use_gpu = False
        gm.global_positioning.use_gpu = False
        models = pycolmap.global_mapping(database, dataset, work, options=opts)
    times["mapping"] = time.perf_counter() - t0

    best = max(models.values(), key=lambda rec: rec.num_reg_images(), default=None)
    sparse = out / "sparse"
    if best is not None:
        sparse.mkdir()
        best.write_binary(str(sparse))
    shutil.rmtree(work, ignore_errors=True)
    result = SfmResult(
        dataset=str(dataset),
        mapper=mapper,
        total=len(names),
        registered=best.num_reg_images() if best is not None else 0,
        model=str(sparse) if best is not None else None,
        num_models=len(models),
        num_points3D=best.num_points3D() if best is not None else 0,
        camera_model=camera_model,
        camera_params=[] if best is None else [float(v) for v in best.cameras[
            next(iter(best.cameras))].params],
        times_s={k: round(v, 3) for k, v in times.items()},
    )
    (out / "sfm.json").write_text(json.dumps(asdict(result), indent=2) + "\n", encoding="utf-8")
    return result


def main(argv: list[str] | None = None) -> int:
    from lgu_recon.errors import InputError

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path, help="dataset folder (rgb.txt + rgb/ + calib.txt)")
    ap.add_argument("out", type=Path, help="output folder (model in OUT/sparse)")
    ap.add_argument("--mapper", choices=MAPPERS, default="incremental")
    ap.add_argument("--end", type=int, help="stop before this image index (like lgu-recon)")
    ap.add_argument("--stride", type=int, default=1, help="use every N-th image")
    ap.add_argument("--max-image-size", type=int, default=DEFAULT_MAX_IMAGE_SIZE)
    ap.add_argument("--overlap", type=int, default=DEFAULT_OVERLAP)
    ap.add_argument("--linear-overlap", action="store_true",
                    help="match each image with the next OVERLAP images instead of COLMAP's "
                         "default quadratic neighbours i+1, i+2, i+4, ..., i+2^(OVERLAP-1)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--unknown-focal", action="store_true",
                    help="ignore calib.txt: COLMAP's prior SIMPLE_RADIAL camera, focal and k1 "
                         "refined (as on uncalibrated images)")
    ap.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    ap.add_argument("--verbose", action="store_true", help="COLMAP's own log on stderr")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        res = run_sfm(
            args.dataset, args.out, args.mapper, end=args.end, stride=args.stride,
            max_image_size=args.max_image_size, overlap=args.overlap,
            quadratic_overlap=not args.linear_overlap, seed=args.seed,
            unknown_focal=args.unknown_focal, overwrite=args.overwrite, verbose=args.verbose,
        )
    except (InputError, FileExistsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in res.times_s.items())
    print(f"registered {res.registered}/{res.total} images ({args.mapper}, {res.num_models} "
          f"model(s), {res.num_points3D} points; {stages}; total "
          f"{time.perf_counter() - t0:.1f} s) -> {res.model or 'no model'}")
    return 0 if res.registered else 1


if __name__ == "__main__":
    sys.exit(main())
