"""Camera poses from a folder of photos with pycolmap: upright copies where EXIF asks, SIFT,
matching of the chosen pairs, incremental or global mapping, guided matching where images are
left out, merging of partial models, undistortion to pinhole cameras.

Output layout under ``SFM_DIR``::

    images/                  the photos stored upright, when one of them has an EXIF orientation
                             that turns it (:func:`etmvs_cli.poses.images.upright_folder`)
    database.db              features and verified matches (COLMAP database)
    pairs.txt                the last image pairs given to the matcher
    models/<k>/              every model the mapper produced
    grown/                   the largest model grown after the guided pass (start/, grown/)
    sparse/                  the model kept: the largest, with the partial models merged in
    undistorted/images/      the registered images, undistorted to pinhole cameras
    undistorted/sparse/      the kept model with those pinhole cameras (COLMAP binary)
    masks/                   with --masks: the photos' masks, upright, as COLMAP reads them (NAME.png)
    undistorted/masks/       with --masks: the masks undistorted like the images (NAME.png)
"""

from __future__ import annotations

import contextlib
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from etmvs_cli.errors import ReconstructionError
from etmvs_cli.poses.colmap import colmap_logging
from etmvs_cli.poses.features import (
    camera_groups,
    extract_features,
    match_pairs,
    read_descriptors,
    share_cameras,
    verified_pairs,
)
from etmvs_cli.poses.images import MIN_IMAGES, ImageFolder, scan_images, upright_folder
from etmvs_cli.poses.mapping import (
    choose_mapper,
    continue_mapping,
    map_images,
    merge_models,
    refine_principal_points,
)
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.pairs import candidate_pairs, choose_matcher
from etmvs_cli.poses.undistortion import Undistorter, write_undistorted

#: The steps of a run, in order (``upright`` only where a photo's EXIF orientation turns it).
#: ``guided`` (a second, guided matching pass over the pairs of the images the first model left
#: out, then the model grown) only where the first model leaves images out.
#: ``refinement``: a last bundle adjustment that frees the principal points
#: (:func:`etmvs_cli.poses.mapping.refine_principal_points`). ``georeference``: the model turned
#: upright and, where GPS allows, put in metres (:mod:`etmvs_cli.poses.georeference`).
SFM_STEPS = ("upright", "features", "matching", "mapping", "guided", "merging", "refinement", "georeference",
             "undistortion")


@dataclass
class SfmResult:
    """What :func:`run_sfm` produced.

    ``images``: the readable input images; ``registered``/``left_out``: names; ``points``: sparse
    points of the kept model; ``models``: how many models the mapper made and ``merged`` how
    many of them were joined into the kept one; ``matcher``, ``mapper`` and ``camera_model``
    used; ``candidate_pairs`` chosen for matching, ``guided_pairs`` matched again with guidance
    and ``matched_pairs`` with verified matches in the end;
    ``focal_lengths`` of the kept model's cameras; ``model_dir``/``image_dir``: the undistorted
    pinhole model and images, or without ``undistort_images`` the photos as mapped, which the
    cameras of ``lens_model`` (the kept model) undistort (:mod:`etmvs_cli.poses.undistortion`); ``mask_dir``: their undistorted masks (``NAME.png``), with
    ``masked`` photos having one; ``peak_threshold`` and ``thresholds`` (of the mapper):
    ``default`` or the lower ones for weak data (:func:`etmvs_cli.poses.features.extract_features`,
    :func:`etmvs_cli.poses.mapping.map_images`); ``refinement``: whether the principal points were
    freed (:func:`etmvs_cli.poses.mapping.refine_principal_points`); ``georeference``: what turned and scaled the model (its
    record) and ``notes`` for the user; ``seconds``: per step.
    """

    images: list[str]
    registered: list[str]
    left_out: list[str]
    points: int
    models: int
    merged: int
    matcher: str
    mapper: str
    candidate_pairs: int
    guided_pairs: int
    matched_pairs: int
    camera_model: str
    focal_lengths: list[float]
    model_dir: Path
    image_dir: Path
    unreadable: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    mask_dir: Path | None = None
    masked: int = 0
    lens_model: Path | None = None
    georeference: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    peak_threshold: str = "default"
    thresholds: str = "default"
    refinement: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "images": len(self.images),
            "registered": len(self.registered),
            "left_out": self.left_out,
            "unreadable": self.unreadable,
            "sparse_points": self.points,
            "models": self.models,
            "merged": self.merged,
            "matcher": self.matcher,
            "mapper": self.mapper,
            "candidate_pairs": self.candidate_pairs,
            "guided_pairs": self.guided_pairs,
            "matched_pairs": self.matched_pairs,
            "camera_model": self.camera_model,
            "focal_lengths": [round(f, 3) for f in self.focal_lengths],
            **({"masked_photos": self.masked} if self.mask_dir is not None else {}),
            "georeference": self.georeference,
            "peak_threshold": self.peak_threshold,
            "mapper_thresholds": self.thresholds,
            "principal_point_refinement": self.refinement,
            "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
        }


def _registered_names(reconstruction) -> set[str]:
    return {reconstruction.images[i].name for i in reconstruction.reg_image_ids()}


def read_photo_masks(folder: ImageFolder, options: SfmOptions) -> dict[str, np.ndarray]:
    """Photo name -> (H, W) bool mask, upright like the photo (:func:`etmvs_cli.masks.read_mask`),
    for the photos of ``folder`` (as scanned, before any upright copy) that have one in
    ``options.masks``. Raises :class:`InputError` naming the mask at fault."""
    from etmvs_cli.masks import find_masks, read_mask

    found = find_masks(options.masks, folder.names, options.masks_partial)
    return {name: read_mask(path, folder.sizes[name], folder.orientations.get(name, 1)) for name, path in found.items()}


def write_extraction_masks(masks: dict[str, np.ndarray], folder: ImageFolder, out_dir: Path) -> Path:
    """COLMAP's ``NAME.png`` masks in ``out_dir`` for every photo of ``folder`` (all white where a
    photo has none, so that extraction reads one for each)."""
    from etmvs_cli.masks import write_mask

    for name in folder.names:
        width, height = folder.sizes[name]
        write_mask(out_dir / f"{name}.png", masks.get(name, np.ones((height, width), dtype=bool)))
    return out_dir


def undistort_masks(masks: dict[str, np.ndarray], undistorter: Undistorter, out_dir: Path) -> int:
    """The masks of the registered photos resampled to their undistorted pinhole images (the
    nearest pixel, the photos' remap tables), written as ``out_dir/NAME.png``; returns how many."""
    from etmvs_cli.masks import write_mask

    written = 0
    for name in undistorter.names:
        if name in masks:
            keep = undistorter.undistort(name, masks[name].astype(np.uint8), nearest=True).astype(bool)
            write_mask(out_dir / f"{name}.png", keep)
            written += 1
    return written


def orient_model(reconstruction, photo_dir: Path, options: SfmOptions):
    """Turn ``reconstruction`` (a ``pycolmap.Reconstruction``, in place) upright and, where the
    photos in ``photo_dir`` carry GPS that fixes the scale, into metres east-north-up
    (:func:`etmvs_cli.poses.georeference.georeference`); returns the
    :class:`~etmvs_cli.poses.georeference.Georeference`."""
    import pycolmap

    from etmvs_cli.poses.georeference import georeference, read_gps_folder

    images = sorted((image for image in reconstruction.images.values() if image.has_pose), key=lambda i: i.name)
    names = [image.name for image in images]
    poses = np.stack([image.cam_from_world().matrix() for image in images])
    gps = read_gps_folder(photo_dir, names) if options.georeference != "none" else {}
    result = georeference(names, poses[:, :, :3], poses[:, :, 3], gps, options.georeference, options.scale_distance)
    similarity = result.similarity
    reconstruction.transform(pycolmap.Sim3d(similarity.scale, pycolmap.Rotation3d(similarity.rotation),
                                            similarity.translation))
    return result


@contextlib.contextmanager
def _pycolmap_errors(seconds: dict[str, float]) -> Iterator[None]:
    """Turn an error raised inside pycolmap into a :class:`ReconstructionError` naming the step."""
    try:
        yield
    except (ValueError, RuntimeError) as exc:
        step = next(reversed(seconds), "start")
        first_line = (str(exc).strip().splitlines() or [exc.__class__.__name__])[0]
        raise ReconstructionError(f"structure from motion failed during {step}: {first_line}") from exc


def run_sfm(
    image_dir: str | Path,
    sfm_dir: str | Path,
    options: SfmOptions | None = None,
    on_step: Callable[[str], None] | None = None,
    folder: ImageFolder | None = None,
    masks: dict[str, np.ndarray] | None = None,
    undistort_images: bool = True,
) -> SfmResult:
    """Poses for the photos of ``image_dir``, written under ``sfm_dir`` (see the module doc).

    ``on_step(name)`` is called as each step of :data:`SFM_STEPS` begins. ``folder`` and
    ``masks`` (:func:`read_photo_masks`), where the caller has checked them already, are not read
    again. ``undistort_images``: write the undistorted photos (``undistorted/images``); without,
    the result's ``image_dir`` is the photos as mapped and ``lens_model`` the model whose cameras
    undistort them (the scene writer does it as it writes each view). Raises :class:`InputError` for unusable input and :class:`ReconstructionError` when
    fewer than 3 images register.
    """
    options = options or SfmOptions()
    options.validate()
    folder = folder or scan_images(image_dir)
    photo_dir = folder.root  # the photos as given, with their EXIF (GPS)
    if masks is None:
        masks = read_photo_masks(folder, options) if options.masks is not None else {}
    sfm_dir = Path(sfm_dir)
    database = sfm_dir / "database.db"
    matcher = choose_matcher(options, folder.names)
    seconds: dict[str, float] = {}

    def step(name: str) -> None:
        if on_step is not None:
            on_step(name)
        seconds[name] = time.perf_counter()

    def done(name: str) -> None:
        seconds[name] = time.perf_counter() - seconds[name]

    mapper = choose_mapper(options, len(folder.names))
    pair_file = sfm_dir / "pairs.txt"
    with colmap_logging(options.verbose), _pycolmap_errors(seconds):
        if folder.turned():
            step("upright")
            folder = upright_folder(folder, sfm_dir / "images", options.num_threads)
            done("upright")
        step("features")
        mask_dir = write_extraction_masks(masks, folder, sfm_dir / "masks") if masks else None
        peak_threshold = extract_features(folder, database, options, mask_dir)
        done("features")
        step("matching")
        pairs = candidate_pairs(matcher, folder.names, options, lambda: read_descriptors(database, folder.names))
        match_pairs(database, folder.names, pairs, options, options.guided == "always", pair_file)
        guided_count = len(pairs) if options.guided == "always" else 0
        share_cameras(database, camera_groups(options, folder))
        done("matching")
        step("mapping")
        models, camera_model, thresholds = map_images(database, folder, sfm_dir, options, mapper)
        done("mapping")
        registered = _registered_names(models[0]) if models else set()
        guided_pairs = [(i, j) for i, j in pairs if not {folder.names[i], folder.names[j]} <= registered]
        if options.guided == "auto" and guided_pairs:
            step("guided")
            match_pairs(database, folder.names, guided_pairs, options, True, pair_file)
            guided_count = len(guided_pairs)
            if len(registered) >= MIN_IMAGES:
                models[0] = continue_mapping(models[0], database, folder.root, sfm_dir / "grown", options)
            else:
                models, camera_model, thresholds = map_images(database, folder, sfm_dir, options, mapper)
            done("guided")
        if not models or models[0].num_reg_images() < MIN_IMAGES:
            best = models[0].num_reg_images() if models else 0
            raise ReconstructionError(
                f"structure from motion registered {best} of {len(folder.names)} images: the photos do not "
                "overlap enough or show too little texture; take more photos, each overlapping its "
                "neighbours by about two thirds, or try a larger --max-image-size"
            )
        step("merging")
        kept, joined = models[0], 0
        if options.merge_models and len(models) > 1:
            kept, joined = merge_models(models, database, folder.root, sfm_dir / "merged", options)
        done("merging")
        step("refinement")
        kept, refinement = refine_principal_points(kept, options)
        done("refinement")
        step("georeference")
        oriented = orient_model(kept, photo_dir, options)
        done("georeference")
        sparse = sfm_dir / "sparse"
        if sparse.exists():
            shutil.rmtree(sparse)
        sparse.mkdir(parents=True)
        kept.write(sparse)
        step("undistortion")
        undistorted = sfm_dir / "undistorted"
        undistorter = write_undistorted(kept, folder.root if undistort_images else None, undistorted,
                                        options.num_threads)
        masked = undistort_masks(masks, undistorter, undistorted / "masks") if masks else 0
        done("undistortion")
    registered = sorted(_registered_names(kept))
    return SfmResult(
        images=folder.names,
        registered=registered,
        left_out=sorted(set(folder.names) - set(registered)),
        points=int(kept.num_points3D()),
        models=len(models),
        merged=joined,
        matcher=matcher,
        mapper=mapper,
        candidate_pairs=len(pairs),
        guided_pairs=guided_count,
        matched_pairs=verified_pairs(database),
        camera_model=camera_model,
        focal_lengths=[float(c.mean_focal_length()) for c in kept.cameras.values()],
        model_dir=sfm_dir / "undistorted" / "sparse",
        image_dir=sfm_dir / "undistorted" / "images" if undistort_images else folder.root,
        lens_model=None if undistort_images else sparse,
        unreadable=folder.unreadable,
        seconds=seconds,
        mask_dir=sfm_dir / "undistorted" / "masks" if masks else None,
        masked=masked,
        georeference=oriented.record,
        notes=list(oriented.notes),
        peak_threshold=peak_threshold,
        thresholds=thresholds,
        refinement=refinement,
    )
