"""``etmvs synth``: render many procedural scenes, in parallel, into a training data set.

Scene ``i`` of a run with seed ``s`` is drawn from ``numpy.random.default_rng([s, i])`` alone,
so it is the same scene whatever the worker count, and runs with other seeds never repeat it.

Layouts:

- ``mvsnet`` (default): ``OUT/scene_{i:05d}/images/%08d.jpg``, ``cams/%08d_cam.txt``,
  ``pair.txt``, ``depth_gt/%08d.pfm`` (or ``.npy``, float32 or float16) and ``masks/%08d.png``
  (255 = valid depth),
  plus ``scene.json``; ``OUT/scenes.txt`` lists the finished scenes.
- ``dtu``: the MVSNet preprocessed DTU training layout (see :mod:`..datasets.dtu`): one shared
  camera rig for every scan, ``Cameras/train/%08d_cam.txt`` (intrinsics for a quarter of the
  image size, as in DTU), ``Cameras/pair.txt``, ``Rectified/scan{n}_train/rect_{v+1:03d}_{l}_r5000.png``
  under 7 lights, ``Depths_raw/scan{n}/depth_map_{v:04d}.pfm`` and ``depth_visual_{v:04d}.png``
  at twice the image size plus the DTU crop margins (``1200 x 1600`` for ``512 x 640`` images),
  masks on the foreground objects only; ``OUT/scenes.txt`` lists ``scan{n}``.

A scene whose ``scene.json`` exists is skipped, so an interrupted run resumes.
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path, write_failed, write_text_atomic
from etmvs_cli.io.mvsnet import CamFile, write_cam, write_pair, write_pfm
from etmvs_cli.training.synth.photos import find_photos
from etmvs_cli.training.synth.pairs import back_project, rank_sources
from etmvs_cli.training.synth.render import Renderer, draw_lighting, surface_is_foreground
from etmvs_cli.training.synth.rigs import Camera, dtu_rig, make_rig
from etmvs_cli.training.synth.scene import add_backdrop, build_scene
from etmvs_cli.training.synth.textures import TextureStyle

LAYOUTS = ("mvsnet", "dtu")
#: ``npy16`` stores half floats (relative precision 5e-4, a tenth of the size once compressed).
DEPTH_FORMATS = ("pfm", "npy", "npy16")
RIG_CHOICES = ("mixed", "dtu", "handheld", "ring")
DTU_LIGHTS = 7
#: The DTU training loader halves the raw depth and crops 44 rows and 80 columns on each side
#: (600 x 800 -> 512 x 640); synthetic DTU folders keep the same proportions.
DTU_CROP_FRACTION = (44 / 512, 80 / 640)
#: Planes of the training depth range, and the interval scale, of the DTU recipe.
DTU_PLANES, DTU_INTERVAL_SCALE = 192, 1.06
#: DTU's shared rig is built for this nominal scene (centre, radius) in scene units.
DTU_NOMINAL_CENTRE, DTU_NOMINAL_RADIUS = np.array([0.0, 0.0, 50.0]), 140.0


@dataclass
class SynthOptions:
    """What ``etmvs synth`` renders. ``views`` = 0 means 20 (``mvsnet``) or 49 (``dtu``)."""

    scenes: int = 100
    views: int = 0
    height: int = 512
    width: int = 640
    seed: int = 0
    rig: str = "mixed"
    layout: str = "mvsnet"
    supersample: int = 2
    lighting_jitter: float = 0.15
    texture_size: int = TextureStyle.size
    weak_texture_share: float = TextureStyle.weak_share
    texture_sources: tuple[str, ...] = ()
    photo_share: float = TextureStyle.photo_share
    depth_format: str = "pfm"
    jpeg_quality: int = 95
    workers: int = 1
    overwrite: bool = False

    def validate(self) -> None:
        if self.layout not in LAYOUTS:
            raise InputError(f"--layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if self.rig not in RIG_CHOICES:
            raise InputError(f"--rig must be one of {', '.join(RIG_CHOICES)}, got {self.rig!r}")
        if self.depth_format not in DEPTH_FORMATS:
            raise InputError(f"--depth-format must be one of {', '.join(DEPTH_FORMATS)}, got {self.depth_format!r}")
        if self.scenes < 1 or self.height < 8 or self.width < 8 or self.supersample < 1 or self.workers < 1:
            raise InputError("--scenes, --supersample and --workers must be >= 1 and the image at least 8 x 8")
        if self.views_per_scene < 2:
            raise InputError("--views must be at least 2")
        if not 0.0 <= self.weak_texture_share <= 1.0:
            raise InputError(f"--weak-textures must be a share in [0, 1], got {self.weak_texture_share}")
        if not 0.0 <= self.photo_share <= 1.0:
            raise InputError(f"--photo-share must be a share in [0, 1], got {self.photo_share}")
        find_photos(self.texture_sources)

    @property
    def views_per_scene(self) -> int:
        return self.views or (49 if self.layout == "dtu" else 20)

    @property
    def texture_style(self) -> TextureStyle:
        return TextureStyle(self.texture_size, self.weak_texture_share, find_photos(self.texture_sources),
                            self.photo_share)


@dataclass
class SceneSummary:
    """One rendered scene: its folder name, views, and share of pixels with depth."""

    name: str
    views: int
    valid_fraction: float
    skipped: bool = False


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of scene ``index`` for ``seed`` (independent streams per pair)."""
    return np.random.default_rng([seed, index])


def _draw_kind_and_rig(rng: np.random.Generator, rig: str) -> tuple[str, str]:
    if rig == "dtu":
        return "object", "dtu"
    if rig == "handheld":
        return ("object" if rng.random() < 0.5 else "room"), "handheld"
    if rig == "ring":
        return "turntable", "ring"
    pick = rng.random()
    return ("object", "dtu") if pick < 0.4 else ("object", "handheld") if pick < 0.7 else ("room", "handheld")


def _depth_line(rng: np.random.Generator, depth: np.ndarray, fallback: tuple[float, float]) -> tuple[float, float]:
    """``(depth_min, depth_interval)`` of a cam file: the view's depths with a random margin, so
    that the ranges are not always tight; the interval makes the 192-plane, x1.06 range end at
    the far bound (what :func:`etmvs_cli.geometry.cameras.depth_range` reads back)."""
    valid = depth[depth > 0]
    near, far = (float(valid.min()), float(valid.max())) if valid.size else fallback
    near *= rng.uniform(0.75, 0.95)
    far *= rng.uniform(1.05, 1.3)
    return near, (far - near) / ((DTU_PLANES - 1) * DTU_INTERVAL_SCALE)


def camera_artefacts(rng: np.random.Generator, image: np.ndarray, jpeg_quality: int) -> tuple[np.ndarray, int]:
    """A view's lens and codec as a real capture has them: ``image`` (H, W, 3) slightly out of
    focus a third of the time (Gaussian, sigma 0.3-1 px), and the JPEG quality to save it at,
    between 60 and ``jpeg_quality``. Used with photographic textures only, so procedural data
    sets keep their bytes."""
    if rng.random() < 1 / 3:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.0))
    return image, int(rng.integers(min(60, jpeg_quality), jpeg_quality + 1))


def _write_image(path: Path, image: np.ndarray, jpeg_quality: int) -> None:
    """Write an (H, W, 3) RGB float image in [0, 1] as 8-bit JPEG or PNG (by suffix)."""
    pixels = np.round(image * 255.0).astype(np.uint8)[..., ::-1]
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix == ".jpg" else []
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), pixels, params):
            raise InputError("cannot write image", path)


def _write_mask(path: Path, mask: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), mask.astype(np.uint8) * 255):
            raise write_failed(path)


def _write_depth(folder: Path, view: int, depth: np.ndarray, depth_format: str) -> None:
    if depth_format == "pfm":
        write_pfm(folder / f"{view:08d}.pfm", depth)
        return
    with atomic_path(folder / f"{view:08d}.npy") as tmp:
        np.save(tmp, depth.astype(np.float16 if depth_format == "npy16" else np.float32))


def render_mvsnet_scene(out: Path, index: int, options: SynthOptions) -> SceneSummary:
    """Render scene ``index`` into ``out/scene_{index:05d}`` in the MVSNet layout."""
    name = f"scene_{index:05d}"
    folder = out / name
    if (folder / "scene.json").exists() and not options.overwrite:
        info = json.loads((folder / "scene.json").read_text())
        return SceneSummary(name, info["views"], info["valid_fraction"], skipped=True)
    rng = scene_rng(options.seed, index)
    kind, rig = _draw_kind_and_rig(rng, options.rig)
    scene = build_scene(rng, kind, options.texture_style)
    cameras = make_rig(rng, rig, scene.centre, scene.radius, options.views_per_scene, options.height, options.width)
    if kind == "object" and rng.random() < 0.4:
        add_backdrop(rng, scene, np.stack([c.centre for c in cameras]), options.texture_style)
    renderer = Renderer(scene, threads=1)
    depths = []
    fallback = (max(1e-3, float(np.linalg.norm(cameras[0].centre - scene.centre) - 2 * scene.radius)),
                float(np.linalg.norm(cameras[0].centre - scene.centre) + 2 * scene.radius))
    for view, camera in enumerate(cameras):
        depth, _ = renderer.depth(camera)
        image = renderer.images(camera, [draw_lighting(rng, scene, options.lighting_jitter)], rng,
                                options.supersample)[0]
        quality = options.jpeg_quality
        if options.texture_sources:
            image, quality = camera_artefacts(rng, image, quality)
        depth_min, interval = _depth_line(rng, depth, fallback)
        _write_image(folder / "images" / f"{view:08d}.jpg", image, quality)
        write_cam(folder / "cams" / f"{view:08d}_cam.txt",
                  CamFile(camera.extrinsic, camera.intrinsic, depth_min, interval))
        _write_depth(folder / "depth_gt", view, depth, options.depth_format)
        _write_mask(folder / "masks" / f"{view:08d}.png", depth > 0)
        depths.append(depth)
    points = [back_project(c, d, 2000) for c, d in zip(cameras, depths)]
    write_pair(folder / "pair.txt", rank_sources(cameras, points, depths))
    valid = float(np.mean([np.mean(d > 0) for d in depths]))
    info = {"seed": options.seed, "index": index, "kind": kind, "rig": rig, "views": len(cameras),
            "height": options.height, "width": options.width, "valid_fraction": valid}
    write_text_atomic(folder / "scene.json", json.dumps(info, indent=1) + "\n")
    return SceneSummary(name, len(cameras), valid)


def dtu_margins(height: int, width: int) -> tuple[int, int]:
    """Rows and columns the DTU loader crops on each side of the halved raw depth."""
    return int(round(height * DTU_CROP_FRACTION[0])), int(round(width * DTU_CROP_FRACTION[1]))


def raw_depth_camera(camera: Camera) -> Camera:
    """The camera of a DTU raw depth map for ``camera``'s image: twice the size of the image
    plus the crop margins, so that halving with nearest-neighbour (keeping even pixels) and
    centre-cropping gives back exactly ``camera``'s pixel grid."""
    margin_y, margin_x = dtu_margins(camera.height, camera.width)
    intrinsic = camera.intrinsic.copy()
    intrinsic[0, 2] += margin_x
    intrinsic[1, 2] += margin_y
    intrinsic[:2] *= 2.0
    return Camera(intrinsic, camera.extrinsic, 2 * (camera.height + 2 * margin_y), 2 * (camera.width + 2 * margin_x))


def dtu_shared_rig(options: SynthOptions) -> list[Camera]:
    """The one rig of a synthetic DTU folder (DTU scans all share their 49 camera positions)."""
    rng = np.random.default_rng([options.seed, 2**31 - 1])
    return dtu_rig(rng, DTU_NOMINAL_CENTRE, DTU_NOMINAL_RADIUS, options.views_per_scene, options.height,
                   options.width)


def dtu_depth_bounds(cameras: list[Camera]) -> tuple[float, float]:
    """The shared training range: every camera's distance to the nominal scene, +- 1.6 radii."""
    distances = [np.linalg.norm(c.centre - DTU_NOMINAL_CENTRE) for c in cameras]
    return min(distances) - 1.6 * DTU_NOMINAL_RADIUS, max(distances) + 1.6 * DTU_NOMINAL_RADIUS


def write_dtu_cameras(out: Path, options: SynthOptions) -> None:
    """``Cameras/train/%08d_cam.txt`` (intrinsics at a quarter of the image size) and ``Cameras/pair.txt``."""
    cameras = dtu_shared_rig(options)
    near, far = dtu_depth_bounds(cameras)
    interval = (far - near) / (DTU_PLANES * DTU_INTERVAL_SCALE)
    for view, camera in enumerate(cameras):
        quarter = camera.intrinsic.copy()
        quarter[:2] /= 4.0
        write_cam(out / "Cameras" / "train" / f"{view:08d}_cam.txt", CamFile(camera.extrinsic, quarter, near, interval))
    rng = np.random.default_rng([options.seed, 2**31 - 2])
    direction = rng.normal(size=(4000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    ball = DTU_NOMINAL_CENTRE + direction * DTU_NOMINAL_RADIUS * rng.uniform(0, 1, (4000, 1)) ** (1 / 3)
    write_pair(out / "Cameras" / "pair.txt", rank_sources(cameras, [ball] * len(cameras)))


def render_dtu_scan(out: Path, index: int, options: SynthOptions) -> SceneSummary:
    """Render scene ``index`` as DTU ``scan{index+1}`` with the shared rig and 7 lights."""
    scan = f"scan{index + 1}"
    marker = out / "Depths_raw" / scan / "scene.json"
    if marker.exists() and not options.overwrite:
        info = json.loads(marker.read_text())
        return SceneSummary(scan, info["views"], info["valid_fraction"], skipped=True)
    rng = scene_rng(options.seed, index)
    scene = build_scene(rng, "object", options.texture_style)
    cameras = dtu_shared_rig(options)
    near, far = dtu_depth_bounds(cameras)
    if rng.random() < 0.4:
        add_backdrop(rng, scene, np.stack([c.centre for c in cameras]), options.texture_style)
    renderer = Renderer(scene, threads=1)
    lights = [draw_lighting(rng, scene, 0.6) for _ in range(DTU_LIGHTS)]
    valid = []
    for view, camera in enumerate(cameras):
        raw = raw_depth_camera(camera)
        depth, surface = renderer.depth(raw)
        mask = surface_is_foreground(scene, surface) & (depth >= near) & (depth <= far)
        # per view, the 7 light settings move a little (the exposure of a real capture varies)
        view_lights = [draw_lighting(rng, scene, 0.05) for _ in range(DTU_LIGHTS)]
        for light, jitter in zip(lights, view_lights):
            light.exposure *= jitter.exposure
        images = renderer.images(camera, lights, rng, options.supersample)
        for light_index, image in enumerate(images):
            _write_image(out / "Rectified" / f"{scan}_train" / f"rect_{view + 1:03d}_{light_index}_r5000.png", image,
                         options.jpeg_quality)
        write_pfm(out / "Depths_raw" / scan / f"depth_map_{view:04d}.pfm", depth)
        _write_mask(out / "Depths_raw" / scan / f"depth_visual_{view:04d}.png", mask)
        valid.append(float(mask.mean()))
    info = {"seed": options.seed, "index": index, "kind": "object", "rig": "dtu", "views": len(cameras),
            "height": options.height, "width": options.width, "valid_fraction": float(np.mean(valid))}
    write_text_atomic(marker, json.dumps(info, indent=1) + "\n")
    return SceneSummary(scan, len(cameras), float(np.mean(valid)))


def _render_one(out: str, index: int, options: SynthOptions) -> SceneSummary:
    cv2.setNumThreads(1)
    render = render_dtu_scan if options.layout == "dtu" else render_mvsnet_scene
    return render(Path(out), index, options)


def generate(out: str | Path, options: SynthOptions,
             on_scene: Callable[[SceneSummary], None] | None = None) -> list[SceneSummary]:
    """Render ``options.scenes`` scenes into ``out`` with ``options.workers`` processes.

    ``on_scene`` is called (in this process) as each scene finishes. Returns the summaries in
    scene order and writes ``out/scenes.txt`` and ``out/synth.json``.
    """
    options.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if options.layout == "dtu":
        write_dtu_cameras(out, options)
    results: dict[int, SceneSummary] = {}
    indices = range(options.scenes)
    if options.workers == 1:
        for index in indices:
            results[index] = _render_one(str(out), index, options)
            if on_scene:
                on_scene(results[index])
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=options.workers, mp_context=context) as pool:
            futures = {pool.submit(_render_one, str(out), index, options): index for index in indices}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                if on_scene:
                    on_scene(results[futures[future]])
    summaries = [results[i] for i in indices]
    write_text_atomic(out / "scenes.txt", "".join(f"{s.name}\n" for s in summaries))
    write_text_atomic(out / "synth.json", json.dumps(asdict(options), indent=1) + "\n")
    return summaries
