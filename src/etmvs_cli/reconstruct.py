"""Photos to a point cloud and a mesh in one resumable workspace.

Stages, in order: ``poses`` (structure from motion, or poses imported by ``etmvs import``),
``views`` (view selection and depth ranges, the MVSNet-layout scene), ``depth`` (ET-MVSNet depth
maps), ``fusion`` (one coloured point cloud), ``mesh`` (Poisson surface, cleaned) and ``model``
(the mesh decimated and textured from the photos). Workspace layout::

    WS/summary.json          what was found and made, seconds per stage, the state of each stage
    WS/frames/               for a video: the frames chosen from it and frames.json (their times)
    WS/sfm/                  the structure-from-motion run (see :mod:`etmvs_cli.poses.sfm`)
    WS/poses.npz             the posed images every later stage starts from
    WS/scene/                images/, cams/, pair.txt, views.json (MVSNet layout)
    WS/cameras.log           the camera trajectory, Tanks and Temples' .log (``etmvs eval-tnt``)
    WS/depth/                depth_est/, confidence/, cams/, images/, preview/, pair.txt
    WS/fused.ply             the fused cloud (and fused.stats.json)
    WS/mesh.ply              the mesh
    WS/model/                model.obj + model.mtl + model.png, model.glb (textured, decimated)
    WS/contact_sheet.png     the depth previews side by side
    WS/report.html           one page: the summary, the pictures and the model in a 3D view

A stage that finished is skipped by the next run (its outputs must still be there); an
interrupted depth stage resumes at the first view without outputs. ``from_stage`` redoes a stage
and every stage after it. A stage that fails leaves the stages before it done and itself marked
``failed`` in ``summary.json``. Every run ends by writing ``report.html`` anew.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from etmvs_cli.diagnostics import depth_range_notes, describe_flat_views, flat_views, low_keep_notes
from etmvs_cli.errors import InputError
from etmvs_cli.geometry.cameras import InputScale
from etmvs_cli.io.atomic import write_text_atomic
from etmvs_cli.io.lock import folder_lock
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.scene_writer import SceneOptions
from etmvs_cli.poses.video import FrameOptions, is_video
from etmvs_cli.run import ClusterOptions

STAGES = ("poses", "views", "depth", "fusion", "mesh", "model")
SUMMARY_VERSION = 1
#: The contact sheet shows at most this many depth previews, evenly spread over the views.
CONTACT_SHEET_VIEWS = 24


@dataclass
class DepthStageOptions:
    """What the depth stage passes to :func:`etmvs_cli.depth.run_depth`."""

    weights: Path | None = None
    device: str = "auto"
    num_views: int = 5
    max_width: int = 1152
    max_height: int = 864
    adapt_minutes: float = 0.0
    #: None: the weights' card decides (:func:`etmvs_cli.depth.resolve_hypotheses`)
    ndepths: tuple[int, ...] | None = None
    depth_ratios: tuple[float, ...] | None = None
    #: None: the weights' card decides (:class:`etmvs_cli.depth.DepthOptions`)
    input_scale: InputScale | None = None
    #: the network: auto (what the checkpoint holds), etmvsnet, casmvsnet or casmvsnet+et
    arch: str = "auto"
    #: what runs the network: torch, onnxruntime, openvino or auto (maps equal within rounding,
    #: so not a setting that makes a finished depth stage stale)
    backend: str = "torch"
    cluster: ClusterOptions = field(default_factory=ClusterOptions)

    def settings(self) -> dict:
        weights = None if self.weights is None else str(Path(self.weights).resolve())
        given = {name: list(value) for name, value in (("ndepths", self.ndepths), ("depth_ratios", self.depth_ratios))
                 if value is not None}
        return {"weights": weights, "num_views": self.num_views, "max_width": self.max_width,
                "max_height": self.max_height, **({"adapt_minutes": self.adapt_minutes} if self.adapt_minutes else {}),
                **({"arch": self.arch} if self.arch != "auto" else {}), **given,
                **({"input_scale": self.input_scale.factor} if self.input_scale is not None else {})}


@dataclass
class FusionStageOptions:
    """What the fusion stage passes to :func:`etmvs_cli.fusion.fuse_workspace`."""

    conf: float | None = None
    method: str = "dynamic"
    device: str = "auto"
    cluster: ClusterOptions = field(default_factory=ClusterOptions)
    sky: bool = True

    def settings(self) -> dict:
        return {"conf": self.conf, "method": self.method, "sky": self.sky}


@dataclass
class MeshStageOptions:
    """The mesh stage: on or off, the Poisson octree depth (``None``: the mesher's default) and
    the clean-up (:class:`etmvs_cli.surface.clean.CleanOptions`)."""

    enabled: bool = True
    depth: int | None = None
    far_spacings: float = 4.0
    min_piece_share: float = 0.01

    def mesher_options(self):
        from etmvs_cli.fusion.mesh import MeshOptions

        depth = {} if self.depth is None else {"depth": self.depth}
        return MeshOptions(**depth, far_spacings=self.far_spacings, min_piece_share=self.min_piece_share)

    def settings(self) -> dict:
        return {"depth": self.depth, "far_spacings": self.far_spacings, "min_piece_share": self.min_piece_share}


@dataclass
class ModelStageOptions:
    """The model stage: on or off, the face budget, the texture's size and the photos blended
    per face (:class:`etmvs_cli.surface.texture.TextureOptions`)."""

    enabled: bool = True
    faces: int = 200_000
    texture_size: int = 4096
    texture_views: int = 16

    def model_options(self):
        from etmvs_cli.surface.model import ModelOptions
        from etmvs_cli.surface.texture import TextureOptions

        candidates = max(TextureOptions.candidates, self.texture_views)
        return ModelOptions(faces=self.faces, texture=TextureOptions(size=self.texture_size, candidates=candidates,
                                                                     blend_views=self.texture_views))

    def settings(self) -> dict:
        return {"faces": self.faces, "texture_size": self.texture_size, "texture_views": self.texture_views}


@dataclass
class PipelineOptions:
    sfm: SfmOptions = field(default_factory=SfmOptions)
    frames: FrameOptions = field(default_factory=FrameOptions)
    scene: SceneOptions = field(default_factory=SceneOptions)
    depth: DepthStageOptions = field(default_factory=DepthStageOptions)
    fusion: FusionStageOptions = field(default_factory=FusionStageOptions)
    mesh: MeshStageOptions = field(default_factory=MeshStageOptions)
    model: ModelStageOptions = field(default_factory=ModelStageOptions)


class Progress:
    """What the pipeline tells about its progress; the default says nothing.

    ``begin(stage, total)`` as a stage starts (``total`` steps, ``None`` when unknown),
    ``update(stage, done, total, note)`` as it goes, ``end(stage, outcome)`` with ``outcome``
    one of ``done``, ``skipped``, ``failed``; ``note(message)`` for one-line remarks.
    """

    def begin(self, stage: str, total: int | None) -> None: ...

    def update(self, stage: str, done: int | None = None, total: int | None = None, note: str = "") -> None: ...

    def end(self, stage: str, outcome: str) -> None: ...

    def note(self, message: str) -> None: ...


class Workspace:
    """The paths of a reconstruction workspace and its ``summary.json``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise InputError("the workspace must be a folder, but a file has this name", self.root)

    frames_dir = property(lambda self: self.root / "frames")
    sfm_dir = property(lambda self: self.root / "sfm")
    poses_path = property(lambda self: self.root / "poses.npz")
    scene_dir = property(lambda self: self.root / "scene")
    depth_dir = property(lambda self: self.root / "depth")
    cloud_path = property(lambda self: self.root / "fused.ply")
    trajectory_path = property(lambda self: self.root / "cameras.log")
    mesh_path = property(lambda self: self.root / "mesh.ply")
    contact_sheet_path = property(lambda self: self.root / "contact_sheet.png")
    cloud_preview_path = property(lambda self: self.root / "cloud_preview.png")
    mesh_preview_path = property(lambda self: self.root / "mesh_preview.png")
    model_dir = property(lambda self: self.root / "model")
    model_glb_path = property(lambda self: self.root / "model" / "model.glb")
    model_obj_path = property(lambda self: self.root / "model" / "model.obj")
    report_path = property(lambda self: self.root / "report.html")
    summary_path = property(lambda self: self.root / "summary.json")

    def relative(self, path: Path) -> str:
        """``path`` as ``summary.json`` records it: relative to the workspace folder."""
        return path.relative_to(self.root).as_posix()

    def stage_outputs(self, stage: str) -> list[Path]:
        """The files whose presence says a finished stage is still usable."""
        return {
            "poses": [self.poses_path],
            "views": [self.scene_dir / "pair.txt", self.scene_dir / "views.json"],
            "depth": [self.depth_dir / "pair.txt"],
            "fusion": [self.cloud_path],
            "mesh": [self.mesh_path],
            "model": [self.model_glb_path, self.model_obj_path],
        }[stage]

    def stage_folders(self, stage: str) -> list[Path]:
        """What a stage writes, removed before the stage is redone from scratch."""
        return {
            "poses": [self.frames_dir, self.sfm_dir, self.poses_path, self.root / "import"],
            "views": [self.scene_dir, self.trajectory_path],
            "depth": [self.depth_dir, self.contact_sheet_path],
            "fusion": [self.cloud_path, self.cloud_path.with_suffix(".stats.json"), self.cloud_preview_path],
            "mesh": [self.mesh_path, self.mesh_preview_path],
            "model": [self.model_dir],
        }[stage]

    def load_summary(self) -> dict:
        if not self.summary_path.is_file():
            return {"version": SUMMARY_VERSION, "stages": {}}
        try:
            summary = json.loads(self.summary_path.read_text())
        except (OSError, ValueError):
            raise InputError("summary.json is not readable JSON; remove it to start this workspace afresh",
                             self.summary_path) from None
        summary.setdefault("stages", {})
        return summary

    def save_summary(self, summary: dict) -> None:
        """Write ``summary.json`` atomically, the headline entries first and ``stages`` last."""
        first = ["version", "images", "registered", "left_out", "sparse_points", "views", "points", "mesh",
                 "model", "outputs", "seconds"]
        ordered = {k: summary[k] for k in first if k in summary}
        ordered.update((k, v) for k, v in summary.items() if k not in ordered and k != "stages")
        ordered["stages"] = summary.get("stages", {})
        self.root.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.summary_path, json.dumps(ordered, indent=1, default=str) + "\n")


def _remove(paths: list[Path]) -> None:
    for path in paths:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def stage_is_done(ws: Workspace, summary: dict, stage: str) -> bool:
    record = summary["stages"].get(stage, {})
    return record.get("status") == "done" and all(p.exists() for p in ws.stage_outputs(stage))


def _differences(old: dict, new: dict) -> list[str]:
    return [f"{key} {old.get(key)!r} -> {new.get(key)!r}" for key in sorted(set(old) | set(new))
            if old.get(key) != new.get(key)]


@dataclass
class _Run:
    """One pipeline run: where, with what, and the summary it keeps up to date."""

    ws: Workspace
    images_dir: Path | None
    options: PipelineOptions
    progress: Progress
    summary: dict
    overwrite_depth: bool = False
    folder: object = None  # the scanned photos (sfm.ImageFolder), once checked
    masks: dict | None = None  # their masks (sfm.read_photo_masks), once checked
    frames_seconds: float = 0.0  # choosing a video's frames

    def save(self) -> None:
        self.ws.save_summary(self.summary)


def _stage_settings(run: _Run, stage: str) -> dict:
    options = run.options
    if stage == "poses":
        sfm = {k: v for k, v in asdict(options.sfm).items() if k not in ("num_threads", "verbose")}
        sfm["masks"] = None if options.sfm.masks is None else str(Path(options.sfm.masks).resolve())
        video = {"frames": asdict(options.frames)} if run.images_dir is not None and is_video(run.images_dir) else {}
        return {"source": "sfm", "images_dir": str(run.images_dir.resolve()) if run.images_dir else None, **sfm,
                **video}
    if stage == "views":
        return asdict(options.scene)
    if stage == "depth":
        return options.depth.settings()
    if stage == "fusion":
        return options.fusion.settings()
    if stage == "mesh":
        return options.mesh.settings()
    return options.model.settings()


# --- the stages -------------------------------------------------------------------------------


def _run_poses(run: _Run) -> dict:
    from etmvs_cli.poses.colmap import read_colmap_model
    from etmvs_cli.poses.images import scan_images
    from etmvs_cli.poses.sfm import SFM_STEPS, run_sfm

    if run.images_dir is None:
        raise InputError("structure from motion needs the folder of photos")
    video = is_video(run.images_dir)
    steps = ["frames", *SFM_STEPS] if video else list(SFM_STEPS)
    run.progress.begin("poses", len(steps))
    sfm_options, frames = run.options.sfm, None
    if video:
        frames = _choose_frames(run, steps)
        folder = scan_images(run.ws.frames_dir)
        if sfm_options.matcher == "auto":  # frames in time order: neighbours in time, plus loop closures
            sfm_options = replace(sfm_options, matcher="sequential")
    else:
        folder = run.folder or scan_images(run.images_dir)
    if folder.unreadable:
        run.progress.note(f"poses: skipping {len(folder.unreadable)} unreadable image(s): "
                          f"{', '.join(folder.unreadable[:5])}")

    def on_step(name: str) -> None:
        run.progress.update("poses", done=steps.index(name), total=len(steps), note=name)

    result = run_sfm(folder.root, run.ws.sfm_dir, sfm_options, on_step=on_step, folder=folder, masks=run.masks,
                     undistort_images=False)
    model = read_colmap_model(result.model_dir, result.image_dir, source="sfm")
    model.mask_dir, model.lens_model = result.mask_dir, result.lens_model
    model.save(run.ws.poses_path)
    run.progress.update("poses", done=len(steps), total=len(steps))
    if result.left_out:
        run.progress.note(f"poses: {len(result.left_out)} of {len(result.images)} images did not register: "
                          f"{', '.join(result.left_out[:8])}{' ...' if len(result.left_out) > 8 else ''}")
    details = result.to_json()
    run.summary["georeference"] = result.georeference
    sfm = run.options.sfm
    if result.georeference.get("gps_photos") or sfm.georeference == "gps" or sfm.scale_distance is not None:
        for note in result.notes:
            run.progress.note(f"poses: {note}")
    if frames is not None:
        details["video"] = {key: value for key, value in frames.to_json().items() if key != "frames"}
        details["video"].update(chosen=len(frames.frames), seconds=round(run.frames_seconds, 3))
        run.summary["video"] = details["video"]
    run.summary.update(images=len(result.images), registered=len(result.registered),
                       left_out=result.left_out, sparse_points=result.points)
    return details


def _choose_frames(run: _Run, steps: list[str]):
    """The frames of the video ``run.images_dir``, chosen into ``WS/frames`` (:mod:`etmvs_cli.poses.video`)."""
    from etmvs_cli.poses.video import extract_frames

    run.progress.update("poses", done=0, total=len(steps), note="frames")
    started = time.perf_counter()
    selection = extract_frames(run.images_dir, run.ws.frames_dir, run.options.frames,
                               progress=lambda done, total: run.progress.update(
                                   "poses", note=f"frames: {done:,} of {total:,} decoded" if total else
                                   f"frames: {done:,} decoded"))
    run.frames_seconds = time.perf_counter() - started
    if selection.still_skipped:
        run.progress.note(f"poses: {selection.still_skipped} stretch(es) of the video where the camera stood still "
                          "gave no frame")
    return selection



def _run_views(run: _Run) -> dict:
    from etmvs_cli.io.trajectory import trajectory_from_extrinsics, write_log
    from etmvs_cli.poses.model import SparseModel
    from etmvs_cli.poses.scene_writer import write_scene

    model = SparseModel.load(run.ws.poses_path)
    run.progress.begin("views", model.num_views)
    report = write_scene(model, run.ws.scene_dir, run.options.scene,
                         on_view=lambda done, total: run.progress.update("views", done=done, total=total))
    if report.left_out:
        run.progress.note(f"views: {len(report.left_out)} image(s) left out: "
                          + "; ".join(f"{k} ({v})" for k, v in list(report.left_out.items())[:4]))
    run.summary.update(views=len(report.views))
    run.summary.setdefault("outputs", {})["scene"] = run.ws.relative(run.ws.scene_dir)
    notes = depth_range_notes(model, run.options.scene, report)
    for note in notes:
        run.progress.note(note)
    write_log(run.ws.trajectory_path, trajectory_from_extrinsics(
        model.names, model.extrinsics, [*model.names, *run.summary.get("left_out", [])]))
    run.summary["outputs"]["trajectory"] = run.ws.relative(run.ws.trajectory_path)
    return {"views": len(report.views), "left_out": report.left_out, "depth_range_notes": notes}


def _run_depth(run: _Run) -> dict:
    from etmvs_cli.depth import DepthOptions, run_depth
    from etmvs_cli.training.adapt import read_adapt_record
    from etmvs_cli.weights.record import read_weights_record

    opts = run.options.depth
    options = DepthOptions(weights=opts.weights, num_views=opts.num_views, max_width=opts.max_width,
                           max_height=opts.max_height, device=opts.device, overwrite=run.overwrite_depth,
                           adapt_minutes=opts.adapt_minutes, ndepths=opts.ndepths, depth_ratios=opts.depth_ratios,
                           input_scale=opts.input_scale, arch=opts.arch, backend=opts.backend, cluster=opts.cluster)
    state = {"done": 0, "total": None}

    def on_start(total: int) -> None:
        state["total"] = total
        run.progress.begin("depth", total)

    def on_view(view: int, skipped: bool) -> None:
        state["done"] += 1
        run.progress.update("depth", done=state["done"], total=state["total"])

    def on_export() -> None:
        run.progress.note(f"depth: exporting the weights to ONNX for --backend {opts.backend} "
                          "(once per checkpoint and hypotheses; kept in the cache)")

    written = run_depth(run.ws.scene_dir, run.ws.depth_dir, options, on_view=on_view, on_start=on_start,
                        on_export=on_export)
    write_contact_sheet(run.ws.depth_dir / "preview", run.ws.contact_sheet_path)
    flat = flat_views(run.ws.depth_dir)
    if flat:
        run.summary["flat_views"] = {str(view): share for view, share in flat.items()}
        run.progress.note(f"depth: {describe_flat_views(flat)}")
    used = read_weights_record(run.ws.depth_dir)
    if used is not None:
        run.summary["weights"] = {key: used.get(key) for key in ("name", "hypotheses", "fusion_conf", "fusion_rule")}
    adapted = read_adapt_record(run.ws.depth_dir) if opts.adapt_minutes > 0 else None
    if adapted is not None:
        run.summary["adapt"] = adapted | {"weights": run.ws.relative(Path(adapted["weights"]))}
    run.summary.setdefault("outputs", {}).update(depth=run.ws.relative(run.ws.depth_dir),
                                                 contact_sheet=run.ws.relative(run.ws.contact_sheet_path))
    return {"views_written": len(written), "views": state["total"]}


def _run_fusion(run: _Run) -> dict:
    from etmvs_cli.fusion import FusionOptions, fuse_workspace

    opts = run.options.fusion
    options = FusionOptions(method=opts.method, conf=opts.conf, device=opts.device, cluster=opts.cluster, sky=opts.sky)
    run.progress.begin("fusion", None)
    options.validate()
    result = fuse_workspace(run.ws.depth_dir, run.ws.cloud_path, options,
                            progress=lambda done, total, _stats: run.progress.update("fusion", done=done, total=total),
                            comments=_frame_comments(run))
    points = int(len(result.points))
    if result.outside_masks:
        run.progress.note(f"fusion: {result.outside_masks:,} points outside the masks left out")
    if result.sky_points is not None:
        run.progress.note(f"fusion: {result.sky_points:,} points on the sky of some view left out")
    notes = low_keep_notes(result.views, options.for_workspace(run.ws.depth_dir).confidence_threshold(), options.method)
    for note in notes:
        run.progress.note(note)
    run.summary.update(points=points)
    run.summary.setdefault("outputs", {})["cloud"] = run.ws.relative(run.ws.cloud_path)
    if write_cloud_preview(run.ws.depth_dir, result.points, result.colors, run.ws.cloud_preview_path):
        run.summary["outputs"]["cloud_preview"] = run.ws.relative(run.ws.cloud_preview_path)
    masked = {} if result.outside_masks is None else {"outside_masks": result.outside_masks}
    if result.sky_points is not None:
        masked["sky_points"] = result.sky_points
    return {"points": points, **masked, "low_keep_notes": notes}


def _run_mesh(run: _Run) -> dict:
    from etmvs_cli.fusion.mesh import mesh_from_ply
    from etmvs_cli.masks import depth_mask_views

    run.progress.begin("mesh", 1)
    masks = depth_mask_views(run.ws.depth_dir)
    if run.options.fusion.sky:
        from etmvs_cli.sky import read_sky_masks, sky_dir_for

        masks += read_sky_masks(sky_dir_for(run.ws.cloud_path), run.ws.depth_dir)
    result = mesh_from_ply(run.ws.cloud_path, run.ws.mesh_path, run.options.mesh.mesher_options(), masks=masks)
    comments = _frame_comments(run)
    if comments:  # open3d writes the mesh without them
        from etmvs_cli.io.ply import add_ply_comments

        add_ply_comments(run.ws.mesh_path, comments)
    run.progress.update("mesh", done=1, total=1)
    details = {"vertices": int(result.num_vertices), "faces": int(result.num_triangles),
               "stray_points": int(result.stray_points), "clean": result.clean}
    run.summary["mesh"] = details
    outputs = run.summary.setdefault("outputs", {})
    outputs["mesh"] = run.ws.relative(run.ws.mesh_path)
    if write_mesh_preview(run.ws.depth_dir, result.mesh.vertices, result.mesh.triangles, run.ws.mesh_preview_path):
        outputs["mesh_preview"] = run.ws.relative(run.ws.mesh_preview_path)
    return details


def _frame_comments(run: _Run) -> list[str]:
    """PLY header comments that say which frame the coordinates are in (the poses' georeference)."""
    from etmvs_cli.poses.georeference import describe_frame

    return describe_frame(run.summary["georeference"]) if run.summary.get("georeference") else []


def _run_model(run: _Run) -> dict:
    from etmvs_cli.surface.model import build_model

    run.progress.begin("model", None)
    extras = {"georeference": run.summary["georeference"]} if run.summary.get("georeference") else {}
    result = build_model(run.ws.mesh_path, run.ws.scene_dir, run.ws.model_dir, run.options.model.model_options(),
                         extras=extras,
                         progress=lambda done, total: run.progress.update("model", done=done, total=total,
                                                                          note="choosing photos"))
    run.summary["model"] = result.details
    run.summary.setdefault("outputs", {}).update(
        model_glb=run.ws.relative(result.paths["glb"]), model_obj=run.ws.relative(result.paths["obj"]),
        model_texture=run.ws.relative(result.paths["texture"]))
    return result.details


#: Top-level summary entries and ``outputs`` entries each stage writes (dropped when it is redone).
_SUMMARY_KEYS = {"poses": ["images", "registered", "left_out", "sparse_points", "video", "georeference"], "views": ["views"],
                 "depth": ["flat_views", "adapt"], "fusion": ["points"], "mesh": ["mesh"], "model": ["model"]}
_OUTPUT_KEYS = {"poses": [], "views": ["scene"], "depth": ["depth", "contact_sheet"],
                "fusion": ["cloud", "cloud_preview"],
                "mesh": ["mesh", "mesh_preview"], "model": ["model_glb", "model_obj", "model_texture"]}

_STAGE_FUNCTIONS: dict[str, Callable[[_Run], dict]] = {
    "poses": _run_poses, "views": _run_views, "depth": _run_depth, "fusion": _run_fusion, "mesh": _run_mesh,
    "model": _run_model,
}


def write_contact_sheet(preview_dir: Path, out_path: Path, limit: int = CONTACT_SHEET_VIEWS) -> Path | None:
    """Tile the depth previews (image | depth | confidence) of ``preview_dir`` into one PNG."""
    from etmvs_cli.preview import contact_sheet, write_image

    previews = sorted(preview_dir.glob("*.png"))
    if not previews:
        return None
    if len(previews) > limit:
        step = len(previews) / limit
        previews = [previews[int(i * step)] for i in range(limit)]
    write_image(out_path, contact_sheet(previews, columns=2, tile_width=720))
    return out_path


def _first_camera(depth_dir: Path):
    """The first view's camera and depth-map size, ``(CamFile, height, width)``; None without maps."""
    import numpy as np

    from etmvs_cli.io.mvsnet import read_cam, read_pfm

    cams = sorted((depth_dir / "cams").glob("*_cam.txt"))
    depths = sorted((depth_dir / "depth_est").glob("*.pfm"))
    if not cams or not depths:
        return None
    height, width = read_pfm(depths[0]).shape
    return read_cam(cams[0], dtype=np.float64), height, width


def write_cloud_preview(depth_dir: Path, points, colors, out_path: Path) -> Path | None:
    """The fused cloud seen from the first view's camera, as a PNG (``None`` if nothing to show)."""
    import numpy as np

    from etmvs_cli.preview import render_points, write_image

    first = _first_camera(depth_dir)
    if first is None or len(points) == 0:
        return None
    cam, height, width = first
    write_image(out_path, render_points(np.asarray(points), np.asarray(colors), cam.intrinsic, cam.extrinsic,
                                        height, width))
    return out_path


def write_mesh_preview(depth_dir: Path, vertices, triangles, out_path: Path) -> Path | None:
    """The mesh seen from the first view's camera, shaded grey, as a PNG (``None`` if nothing to show)."""
    import numpy as np

    from etmvs_cli.preview import render_mesh, write_image

    first = _first_camera(depth_dir)
    if first is None or len(triangles) == 0:
        return None
    cam, height, width = first
    write_image(out_path, render_mesh(np.asarray(vertices), np.asarray(triangles), cam.intrinsic, cam.extrinsic,
                                      height, width))
    return out_path


# --- the driver -------------------------------------------------------------------------------


def run_pipeline(
    workspace: str | Path,
    images_dir: str | Path | None,
    options: PipelineOptions | None = None,
    last_stage: str = "model",
    from_stage: str | None = None,
    progress: Progress | None = None,
) -> dict:
    """Run the stages up to ``last_stage`` in ``workspace``; returns the summary it wrote.

    ``images_dir``: the photos (only needed while the poses stage has to run). Finished stages
    are skipped unless ``from_stage`` names them or an earlier stage. Raises the library's
    typed errors; the summary then records the failed stage. A second run on the same
    workspace stops at once (:func:`etmvs_cli.io.lock.folder_lock`). Each run that gets past
    the checks ends by writing ``report.html``, also when a stage fails.
    """
    with folder_lock(Workspace(workspace).root, "etmvs reconstruct"):
        return _run_pipeline_locked(workspace, images_dir, options, last_stage, from_stage, progress)


def _run_pipeline_locked(workspace, images_dir, options, last_stage, from_stage, progress) -> dict:
    options = options or PipelineOptions()
    progress = progress or Progress()
    if last_stage not in STAGES:
        raise InputError(f"unknown stage {last_stage!r}; stages are {', '.join(STAGES)}")
    if from_stage is not None and from_stage not in STAGES:
        raise InputError(f"--from must be one of {', '.join(STAGES)}, got {from_stage!r}")
    if last_stage == "model" and not (options.model.enabled and options.mesh.enabled):
        last_stage = "mesh"
    if last_stage == "mesh" and not options.mesh.enabled:
        last_stage = "fusion"
    ws = Workspace(workspace)
    images_dir = Path(images_dir) if images_dir is not None else None
    summary = ws.load_summary()
    run = _Run(ws, images_dir, options, progress, summary)
    stages = list(STAGES[: STAGES.index(last_stage) + 1])
    if from_stage != "poses":
        _check_same_photos(run)
    _validate_before_running(run, stages, from_stage)

    first_to_run = _first_stage_to_run(run, stages, from_stage)
    try:
        _run_stages(run, stages, first_to_run, from_stage)
    except BaseException:
        _finish_summary(summary)
        run.save()
        with contextlib.suppress(Exception):  # the stage's own error is the one to report
            _write_report(run)
        raise
    _finish_summary(summary)
    run.save()
    _write_report(run)
    return summary


def _write_report(run: _Run) -> None:
    from etmvs_cli.report import write_report

    write_report(run.ws.root, run.summary)
    run.summary.setdefault("outputs", {})["report"] = run.ws.relative(run.ws.report_path)
    run.save()


def _run_stages(run: _Run, stages: list[str], first_to_run: str | None, from_stage: str | None) -> None:
    summary, progress = run.summary, run.progress
    for stage in stages:
        if first_to_run is None or STAGES.index(stage) < STAGES.index(first_to_run):
            record = summary["stages"].get(stage, {})
            changed = _differences(record.get("settings", {}), _stage_settings(run, stage))
            if changed and record.get("settings", {}).get("source", "sfm") == "sfm":
                progress.note(f"{stage}: kept from an earlier run although settings differ "
                              f"({'; '.join(changed[:3])}); --from {stage} redoes it")
            progress.end(stage, "skipped")
            continue
        _execute(run, stage, resume=(stage == first_to_run and from_stage is None))


def _finish_summary(summary: dict) -> None:
    """The top-level entries every summary has, ``None`` where a stage has not produced them."""
    summary["version"] = SUMMARY_VERSION
    for key in ("images", "registered", "points"):
        summary.setdefault(key, None)
    outputs = summary.setdefault("outputs", {})
    for key in ("cloud", "mesh"):
        outputs.setdefault(key, None)
    summary["seconds"] = {s: summary["stages"][s].get("seconds") for s in STAGES if s in summary["stages"]}


def _check_same_photos(run: _Run) -> None:
    record = run.summary["stages"].get("poses", {})
    settings = record.get("settings", {})
    recorded = settings.get("images_dir")
    if record.get("status") == "done" and settings.get("source") == "sfm" and recorded and run.images_dir is not None:
        if Path(recorded) != run.images_dir.resolve():
            raise InputError(
                f"this workspace was made from the photos in {recorded}; use another --workspace, "
                "or --from poses to start it again with these",
                run.ws.root,
            )


def _validate_before_running(run: _Run, stages: list[str], from_stage: str | None) -> None:
    """Refuse, before anything is written, what cannot work."""
    poses = run.summary["stages"].get("poses", {})
    imported = poses.get("settings", {}).get("source") == "import"
    if imported and from_stage == "poses":
        raise InputError("the poses of this workspace were imported (etmvs import); import them again "
                         "instead of --from poses", run.ws.root)
    if from_stage == "poses" or not stage_is_done(run.ws, run.summary, "poses"):
        if run.images_dir is None:
            raise InputError("no poses in this workspace yet: give the folder of photos")
        from etmvs_cli.poses.images import scan_images

        run.options.sfm.validate()
        if is_video(run.images_dir):
            run.options.frames.validate()
            if run.options.sfm.masks is not None:
                raise InputError("--masks takes masks of photos; for a video, give a folder of its frames instead",
                                 run.options.sfm.masks)
        else:
            run.folder = scan_images(run.images_dir)
        if run.options.sfm.masks is not None:
            from etmvs_cli.poses.sfm import read_photo_masks

            run.masks = read_photo_masks(run.folder, run.options.sfm)  # a wrong mask fails before anything is written
        if run.options.sfm.georeference == "gps":
            from etmvs_cli.poses.georeference import read_gps_folder

            names = run.folder.names if run.folder is not None else []
            carried = len(read_gps_folder(run.images_dir, names)) if names else 0
            if carried < 3:
                raise InputError(f"--georeference gps needs GPS in at least 3 photos; {carried} of {len(names)} "
                                 "carry it (auto keeps the model upright without)", run.images_dir)
    run.options.scene.validate()
    redo_from = STAGES.index(from_stage) if from_stage is not None else len(STAGES)
    depth_will_run = "depth" in stages and (redo_from <= STAGES.index("depth")
                                            or not stage_is_done(run.ws, run.summary, "depth"))
    if depth_will_run:
        from etmvs_cli.depth import DepthOptions, resolve_record, resolve_weights

        depth = run.options.depth
        options = DepthOptions(weights=depth.weights, ndepths=depth.ndepths, depth_ratios=depth.depth_ratios,
                               arch=depth.arch, backend=depth.backend)
        options.validate()
        resolve_record(options, resolve_weights(depth.weights))  # a malformed card fails here, not after poses
    if "fusion" in stages:
        from etmvs_cli.fusion import FusionOptions

        fusion = run.options.fusion
        FusionOptions(method=fusion.method, conf=fusion.conf, device=fusion.device).validate()
    if "mesh" in stages:
        run.options.mesh.mesher_options().validate()
    if "model" in stages:
        run.options.model.model_options().validate()
    if from_stage is not None:
        for earlier in STAGES[: STAGES.index(from_stage)]:
            if not stage_is_done(run.ws, run.summary, earlier):
                raise InputError(f"--from {from_stage} needs the {earlier} stage done first; "
                                 f"run without --from (or --from {earlier})", run.ws.root)


def _first_stage_to_run(run: _Run, stages: list[str], from_stage: str | None) -> str | None:
    if from_stage is not None:
        return from_stage if STAGES.index(from_stage) <= STAGES.index(stages[-1]) else None
    for stage in stages:
        if not stage_is_done(run.ws, run.summary, stage):
            return stage
    return None


def _execute(run: _Run, stage: str, resume: bool) -> None:
    """Run one stage: clear what it and later stages made, run it, record the outcome."""
    summary, ws = run.summary, run.ws
    record = summary["stages"].get(stage, {})
    settings = _stage_settings(run, stage)
    interrupted_depth = (stage == "depth" and resume and record.get("status") in ("running", "failed")
                         and record.get("settings") == settings)
    for later in STAGES[STAGES.index(stage):]:
        if later in summary["stages"] and later != stage:
            summary["stages"][later]["status"] = "stale"
        for key in _SUMMARY_KEYS[later]:
            summary.pop(key, None)
        for key in _OUTPUT_KEYS[later]:
            summary.setdefault("outputs", {}).pop(key, None)
    if not interrupted_depth:
        _remove(ws.stage_folders(stage))
    run.overwrite_depth = not interrupted_depth
    summary["stages"][stage] = {"status": "running", "settings": settings}
    run.save()
    started = time.perf_counter()
    try:
        details = _STAGE_FUNCTIONS[stage](run)
    except BaseException as exc:
        failed = not isinstance(exc, KeyboardInterrupt)
        summary["stages"][stage].update(status="failed" if failed else "running",
                                        seconds=round(time.perf_counter() - started, 3))
        if failed:
            summary["stages"][stage]["error"] = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        run.save()
        run.progress.end(stage, "failed")
        raise
    summary["stages"][stage].update(status="done", seconds=round(time.perf_counter() - started, 3),
                                    details=details)
    run.save()
    run.progress.end(stage, "done")


def import_into_workspace(
    workspace: str | Path,
    path: str | Path,
    fmt: str = "auto",
    images_dir: str | Path | None = None,
    scene_options: SceneOptions | None = None,
    progress: Progress | None = None,
) -> dict:
    """Known poses into a workspace (``poses`` and ``views`` done), ready for the depth stage."""
    with folder_lock(Workspace(workspace).root, "etmvs import"):
        return _import_locked(workspace, path, fmt, images_dir, scene_options, progress)


def _import_locked(workspace, path, fmt, images_dir, scene_options, progress) -> dict:
    from etmvs_cli.poses.known import detect_format, import_poses

    progress = progress or Progress()
    scene_options = scene_options or SceneOptions()
    scene_options.validate()
    ws = Workspace(workspace)
    fmt = detect_format(path) if fmt == "auto" else fmt
    ws.root.mkdir(parents=True, exist_ok=True)
    summary = ws.load_summary()
    for stage in STAGES:
        summary["stages"].pop(stage, None)
        _remove(ws.stage_folders(stage))
    for key in ("images", "registered", "left_out", "sparse_points", "views", "points", "mesh", "outputs"):
        summary.pop(key, None)
    started = time.perf_counter()
    progress.begin("poses", None)
    model = import_poses(path, ws.root / "import", fmt, images_dir)
    model.save(ws.poses_path)
    summary["stages"]["poses"] = {
        "status": "done",
        "settings": {"source": "import", "format": fmt, "path": str(Path(path).resolve()),
                     "images_dir": str(model.image_dir.resolve())},
        "seconds": round(time.perf_counter() - started, 3),
        "details": {"images": model.num_views, "sparse_points": int(len(model.points))},
    }
    summary.update(images=model.num_views, registered=model.num_views, left_out=[],
                   sparse_points=int(len(model.points)))
    progress.end("poses", "done")
    run = _Run(ws, model.image_dir, PipelineOptions(scene=scene_options), progress, summary)
    _execute(run, "views", resume=False)
    summary["stages"]["views"]["settings"]["source"] = "import"
    _finish_summary(summary)
    run.save()
    return summary
