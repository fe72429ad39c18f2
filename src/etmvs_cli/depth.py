"""Depth maps for a whole scene: the model over every reference view, resumable, atomic writes.

Output layout (the reference test layout, read by ``etmvs fuse`` and third-party tools)::

    OUT/depth_est/%08d.pfm     final-stage depth, network input resolution
    OUT/confidence/%08d.pfm    final-stage confidence, same size
    OUT/cams/%08d_cam.txt      cam file with intrinsics at depth-map resolution
    OUT/images/%08d.jpg        the resized reference image
    OUT/preview/%08d.png       image | depth | confidence, for people
    OUT/pair.txt               copied from the scene
    OUT/masks/%08d.png         where the view has a mask: it at depth-map resolution (no depth
                               and zero confidence where it is black)
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch

from etmvs_cli.backends.runtimes import BACKENDS, GRAPH_BACKENDS, GraphRuntime, resolve_backend
from etmvs_cli.device import resolve_device
from etmvs_cli.diagnostics import diagnose_view, flat_share
from etmvs_cli.errors import InputError
from etmvs_cli.geometry.cameras import InputScale
from etmvs_cli.io.atomic import atomic_path, remove_temporaries
from etmvs_cli.io.lock import folder_lock
from etmvs_cli.io.mvsnet import CamFile, write_cam, write_pfm
from etmvs_cli.masks import write_mask
from etmvs_cli.model.networks import ARCHITECTURES, build_network, input_layout
from etmvs_cli.preview import depth_preview, write_image
from etmvs_cli.run import ClusterOptions, ViewJob, map_views
from etmvs_cli.scene import Scene, ViewSet
from etmvs_cli.weights import default_weights
from etmvs_cli.weights.record import (
    Hypotheses,
    card_of,
    checkpoint_hypotheses,
    hypotheses_problem,
    read_card,
    weights_record,
    write_weights_record,
)

NUM_PLANES = 192
#: final: the last stage's probability (DTU); product: the product of the four stages'
#: (the authors' Tanks and Temples scripts, except on Lighthouse)
CONFIDENCES = ("final", "product")


@dataclass
class DepthOptions:
    """What ``etmvs depth`` takes; the defaults are the DTU test preset."""

    weights: Path | None = None
    num_views: int = 5
    max_width: int = 1152
    max_height: int = 864
    views: list[int] | None = None
    device: str = "auto"
    interval_scale: float = 1.06
    #: None: what the weights' card recommends, else the authors' (:func:`resolve_hypotheses`)
    ndepths: tuple[int, ...] | None = None
    depth_ratios: tuple[float, ...] | None = None
    #: how photos are enlarged before the network; None: what the weights' card recommends
    #: (:func:`etmvs_cli.weights.record.checkpoint_input_scale`), else not at all
    input_scale: InputScale | None = None
    overwrite: bool = False
    adapt_minutes: float = 0.0
    confidence: str = "final"
    #: a folder of masks for the scene's views (:func:`scene_masks`); None: the scene's own masks/
    masks: Path | None = None
    masks_partial: bool = False
    #: the network: ``auto`` (what the checkpoint holds), or one of ``ARCHITECTURES``
    arch: str = "auto"
    #: what runs it: ``torch``, ``onnxruntime``, ``openvino``, or ``auto`` (:func:`resolve_backend`)
    backend: str = "torch"
    #: the exported graph the ONNX backends run (set by :func:`resolve_graph`)
    graph: Path | None = None
    cluster: ClusterOptions = field(default_factory=ClusterOptions)

    def validate(self) -> None:
        self.cluster.validate()
        if self.num_views < 2:
            raise InputError(f"--num-views must be at least 2 (a reference and a source), got {self.num_views}")
        if self.max_width < 64 or self.max_height < 64:
            raise InputError("--max-width and --max-height must be at least 64")
        if self.interval_scale <= 0:
            raise InputError(f"--interval-scale must be positive, got {self.interval_scale}")
        if self.arch not in ("auto", *ARCHITECTURES):
            raise InputError(f"--arch must be auto or one of {', '.join(ARCHITECTURES)}, got {self.arch!r}")
        problem = hypotheses_problem(self.ndepths, self.depth_ratios, architecture=self.arch) \
            if self.arch != "auto" else None  # with auto, checked once the checkpoint tells the network
        if problem:
            raise InputError(problem)
        if self.adapt_minutes < 0:
            raise InputError(f"--adapt must be a number of minutes, 0 or more, got {self.adapt_minutes}")
        if self.confidence not in CONFIDENCES:
            raise InputError(f"--confidence must be one of {', '.join(CONFIDENCES)}, got {self.confidence!r}")
        if self.backend not in ("auto", *BACKENDS):
            raise InputError(f"--backend must be auto or one of {', '.join(BACKENDS)}, got {self.backend!r}")


def resolve_weights(weights: Path | None) -> Path:
    """The checkpoint to use: ``weights`` if given, else the bundled one."""
    if weights is not None:
        if not Path(weights).is_file():
            raise InputError("no such checkpoint file", weights)
        return Path(weights)
    bundled = default_weights()
    if bundled is None:
        raise InputError(
            "no weights given and this installation bundles none: pass --weights PATH "
            "(an ET-MVSNet checkpoint, e.g. the authors' DTU model)"
        )
    return bundled


def resolve_architecture(options: DepthOptions, weights: Path, content=None) -> str:
    """The network ``weights`` are run with: ``options.arch``, or for ``auto`` what the
    checkpoint holds (:func:`etmvs_cli.model.checkpoint.checkpoint_architecture`; ``content``:
    the loaded checkpoint, when already read)."""
    if options.arch != "auto":
        return options.arch
    from etmvs_cli.model.checkpoint import checkpoint_architecture

    return checkpoint_architecture(weights, content)


def resolve_hypotheses(options: DepthOptions, weights: Path, card: dict | None = None,
                       architecture: str = "etmvsnet") -> Hypotheses:
    """The hypotheses a run uses: each of ``options.ndepths`` / ``options.depth_ratios`` given,
    else what the card of ``weights`` recommends (``card``, when already read), else the
    authors' DTU setting of ``architecture``. :class:`InputError` when the given ones do not fit
    the architecture."""
    problem = hypotheses_problem(options.ndepths, options.depth_ratios, architecture=architecture)
    if problem:
        raise InputError(problem)
    if options.ndepths is not None and options.depth_ratios is not None:  # no need to open the checkpoint
        return Hypotheses(tuple(options.ndepths), tuple(options.depth_ratios))
    card = read_card(weights) if card is None else card
    recommended = checkpoint_hypotheses(card, weights, architecture) or Hypotheses.authors(architecture)
    return Hypotheses(tuple(options.ndepths or recommended.ndepths),
                      tuple(options.depth_ratios or recommended.depth_ratios))


def is_graph_file(weights: Path) -> bool:
    """Whether ``--weights`` names an exported ONNX graph rather than a checkpoint."""
    return Path(weights).suffix.lower() == ".onnx"


def resolve_record(options: DepthOptions, weights: Path) -> tuple[str, Hypotheses, dict]:
    """The architecture (:func:`resolve_architecture`) and hypotheses (:func:`resolve_hypotheses`)
    a run uses, and the ``weights.json`` record of its maps, from one read of the checkpoint
    (or of an exported graph's metadata); :class:`CheckpointError` when the card is malformed."""
    from etmvs_cli.model.checkpoint import read_checkpoint_file

    if is_graph_file(weights):
        return _graph_record(options, weights)

    content = read_checkpoint_file(weights)
    architecture = resolve_architecture(options, weights, content)
    card = card_of(content)
    hypotheses = resolve_hypotheses(options, weights, card, architecture)
    return architecture, hypotheses, weights_record(weights, hypotheses, card, architecture, options.input_scale)


def _graph_record(options: DepthOptions, weights: Path) -> tuple[str, Hypotheses, dict]:
    """:func:`resolve_record` of an exported graph: ET-MVSNet with the hypotheses fixed in it."""
    from etmvs_cli.backends.onnx_export import read_graph_info

    info = read_graph_info(weights)
    if options.arch not in ("auto", "etmvsnet"):
        raise InputError(f"an exported graph is ET-MVSNet's, not {options.arch}'s (leave --arch at auto)", weights)
    for given, fixed, name in ((options.ndepths, info.hypotheses.ndepths, "--ndepths"),
                               (options.depth_ratios, info.hypotheses.depth_ratios, "--depth-ratios")):
        if given is not None and tuple(given) != tuple(fixed):
            raise InputError(f"{name} {','.join(f'{v:g}' for v in given)} differs from the graph's "
                             f"{','.join(f'{v:g}' for v in fixed)}, fixed when it was exported "
                             "(export again with etmvs export --ndepths/--depth-ratios)", weights)
    return "etmvsnet", info.hypotheses, weights_record(weights, info.hypotheses, info.card, "etmvsnet",
                                                       options.input_scale)


def resolve_graph(options: DepthOptions, weights: Path, architecture: str, hypotheses: Hypotheses,
                  on_export: Callable[[], None] | None = None) -> DepthOptions:
    """``options`` with the backend resolved (:func:`resolve_backend` for the device) and, for
    an ONNX backend, the graph it runs: ``weights`` itself when it is one, else the checkpoint's
    graph exported once into the cache (:func:`etmvs_cli.backends.onnx_export.cached_graph`)."""
    backend = resolve_backend(options.backend, resolve_device(options.device).type, graph_only=is_graph_file(weights))
    if backend not in GRAPH_BACKENDS:
        if is_graph_file(weights):
            raise InputError("an ONNX graph runs with --backend onnxruntime or openvino, not torch", weights)
        return replace(options, backend=backend, graph=None)
    if architecture != "etmvsnet":
        raise InputError(f"--backend {backend} runs ET-MVSNet weights only; these are {architecture}'s "
                         "(use --backend torch)", weights)
    if is_graph_file(weights):
        return replace(options, backend=backend, graph=Path(weights))
    from etmvs_cli.backends.onnx_export import cached_graph

    return replace(options, backend=backend, graph=cached_graph(weights, hypotheses, on_export))


def output_paths(out_dir: Path, view: int) -> dict[str, Path]:
    """Where the outputs of ``view`` go."""
    return {
        "depth": out_dir / "depth_est" / f"{view:08d}.pfm",
        "confidence": out_dir / "confidence" / f"{view:08d}.pfm",
        "cam": out_dir / "cams" / f"{view:08d}_cam.txt",
        "image": out_dir / "images" / f"{view:08d}.jpg",
        "preview": out_dir / "preview" / f"{view:08d}.png",
    }


def scene_masks(scene: Scene, mask_dir: Path | None = None, partial: bool = False) -> dict[int, Path]:
    """View -> its mask file, each checked (:func:`etmvs_cli.masks.load_mask`) against its image.

    Without ``mask_dir``: the scene's own ``masks/%08d.png`` (the views stage writes them from
    ``--masks``), where there are any. With it: a mask named like the view's image file
    (``00000000.jpg.png``, ``00000000.png``) or like the photo it came from (``views.json``), see
    :func:`etmvs_cli.masks.find_masks`; every view must have one unless ``partial``.
    """
    from PIL import Image

    from etmvs_cli.masks import load_mask, mask_candidates

    images = {view: scene.image_path(view) for view in scene.view_ids}
    if mask_dir is None:
        found = {view: scene.root / "masks" / f"{view:08d}.png" for view in images}
    else:
        mask_dir = Path(mask_dir)
        if not mask_dir.is_dir():
            raise InputError("no such mask folder (--masks takes a folder of PNG masks, one per view)", mask_dir)
        originals = {}
        if (scene.root / "views.json").is_file():
            from etmvs_cli.poses.scene_writer import read_views

            originals = {int(v["id"]): v["name"] for v in read_views(scene.root).get("views", [])}
        found = {}
        for view, image in images.items():
            names = [originals[view], image.name] if view in originals else [image.name]
            candidates = [path for name in names for path in mask_candidates(mask_dir, name)]
            found[view] = next((path for path in candidates if path.is_file()), candidates[0])
        missing = [view for view, path in found.items() if not path.is_file()]
        if len(missing) == len(images) or (missing and not partial):
            raise InputError(f"no mask for {len(missing)} of {len(images)} views, first view {missing[0]} "
                             f"(expected {found[missing[0]].name}); give every view a mask, or --masks-partial",
                             mask_dir)
    found = {view: path for view, path in found.items() if path.is_file()}
    for view, path in found.items():
        with Image.open(images[view]) as image:
            load_mask(path, image.size)
    return found


def apply_mask(depth: np.ndarray, confidence: np.ndarray, mask_path: Path) -> np.ndarray:
    """Zero ``depth`` and ``confidence`` (H, W), in place, where the mask at ``mask_path`` (any
    size; resized to (H, W), nearest pixel) is black; returns the (H, W) bool mask."""
    from etmvs_cli.masks import load_mask, resize_mask

    keep = resize_mask(load_mask(mask_path), *depth.shape)
    depth[~keep] = 0.0
    confidence[~keep] = 0.0
    return keep


def view_is_done(out_dir: Path, view: int) -> bool:
    return all(p.is_file() for p in output_paths(out_dir, view).values())


def load_model(options: DepthOptions, device: torch.device) -> torch.nn.Module | GraphRuntime:
    """The network (:func:`resolve_architecture`) with the chosen weights and hypotheses
    (:func:`resolve_hypotheses`) on ``device``, prepared for inference (batch norm folded); for
    an ONNX backend, ``options.graph`` opened by it (:func:`resolve_graph` sets both)."""
    from etmvs_cli.model import load_checkpoint

    if options.backend in GRAPH_BACKENDS:
        from etmvs_cli.backends.runtimes import open_graph

        if options.graph is None:
            raise InputError(f"--backend {options.backend} needs the graph resolved first (resolve_graph)")
        return open_graph(options.backend, options.graph, device.type)
    from etmvs_cli.model.inference import prepare_for_inference

    weights = resolve_weights(options.weights)
    architecture = resolve_architecture(options, weights)
    hypotheses = resolve_hypotheses(options, weights, architecture=architecture)
    model = build_network(architecture, hypotheses.ndepths, hypotheses.depth_ratios)
    model = load_checkpoint(weights, model=model)
    return prepare_for_inference(model).to(device)


def predict(
    model: torch.nn.Module | GraphRuntime, views: ViewSet, device: torch.device, confidence: str = "final"
) -> tuple[np.ndarray, np.ndarray]:
    """Final-stage ``(depth, confidence)``, both (H, W) float32, for one view set; ``confidence``
    "product" multiplies the stages' confidences (each at the input resolution)."""
    return predict_with_flatness(model, views, device, confidence)[:2]


def predict_with_flatness(model: torch.nn.Module | GraphRuntime, views: ViewSet, device: torch.device,
                          confidence: str = "final") -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`predict`, and the share of pixels whose first-stage probability volume is nearly flat
    (:func:`etmvs_cli.diagnostics.flat_share`). ``model``: a network, or a graph in a runtime."""
    if isinstance(model, GraphRuntime):
        from etmvs_cli.model.graph import graph_inputs

        out = model.run(graph_inputs(views.images, views.proj_matrices, views.depth_min, views.depth_max,
                                     model.line_round_to))
        kept = out.confidence.prod(0) if confidence == "product" else out.confidence[-1]
        return out.depth, np.ascontiguousarray(kept), flat_share(torch.from_numpy(out.probability1))
    images = torch.from_numpy(views.images).unsqueeze(0).to(device)
    projections = [torch.from_numpy(p).unsqueeze(0).to(device) for p in views.proj_matrices]
    depth_min = torch.tensor([views.depth_min], dtype=torch.float32, device=device)
    depth_max = torch.tensor([views.depth_max], dtype=torch.float32, device=device)
    with torch.inference_mode():
        stages = model(images, projections, depth_min, depth_max)
    final = stages[-1]
    if confidence == "product":
        kept = torch.stack([s.confidence[0] for s in stages]).prod(0)
    else:
        kept = final.confidence[0]
    return final.depth[0].cpu().numpy(), kept.cpu().numpy(), flat_share(stages[0].probability)


def write_view_outputs(out_dir: Path, views: ViewSet, depth: np.ndarray, confidence: np.ndarray,
                       flat: float | None = None) -> None:
    """Write the five per-view files of ``views.view_ids[0]``, each atomically; with ``flat`` (see
    :func:`predict_with_flatness`) check and diagnose the view first (:func:`diagnose_view`)."""
    paths = output_paths(out_dir, views.view_ids[0])
    if flat is not None:
        diagnose_view(out_dir, views.view_ids[0], depth, confidence, flat, views.depth_min, views.depth_max,
                      views.cam_path or paths["cam"])
    write_pfm(paths["depth"], depth)
    write_pfm(paths["confidence"], confidence)
    interval = (views.depth_max - views.depth_min) / (NUM_PLANES - 1)
    write_cam(
        paths["cam"],
        CamFile(views.extrinsic, views.intrinsic, views.depth_min, interval, NUM_PLANES, views.depth_max),
    )
    image_rgb = views.images[0].transpose(1, 2, 0)
    image_u8 = np.clip(image_rgb * 255 + 0.5, 0, 255).astype(np.uint8)
    write_image(paths["image"], image_u8[:, :, ::-1])
    write_image(paths["preview"], depth_preview(image_u8, depth, confidence))


def run_depth(
    scene_dir: str | Path,
    out_dir: str | Path,
    options: DepthOptions,
    on_view: Callable[[int, bool], None] | None = None,
    on_start: Callable[[int], None] | None = None,
    on_export: Callable[[], None] | None = None,
) -> list[int]:
    """:func:`_run_depth_locked` holding the lock of ``out_dir``: a second run on the same folder
    stops at once with a message naming the first (:func:`etmvs_cli.io.lock.folder_lock`). The
    temporaries a killed run left there are removed first, and those of a worker killed during
    this run (its views redone by another) once every view is written."""
    with folder_lock(out_dir, "etmvs depth"):
        remove_temporaries(out_dir)
        written = _run_depth_locked(scene_dir, out_dir, options, on_view, on_start, on_export)
        remove_temporaries(out_dir)
        return written


def _run_depth_locked(
    scene_dir: str | Path,
    out_dir: str | Path,
    options: DepthOptions,
    on_view: Callable[[int, bool], None] | None = None,
    on_start: Callable[[int], None] | None = None,
    on_export: Callable[[], None] | None = None,
) -> list[int]:
    """Estimate depth for the chosen views of an MVSNet-layout scene.

    Views whose five outputs already exist are skipped unless ``options.overwrite``.
    ``on_start(total)`` is called once with the number of views, ``on_view(view, skipped)``
    after each, ``on_export()`` before the checkpoint is exported for an ONNX backend.
    Returns the ids of the views written in this call.
    """
    options.validate()
    scene = Scene(scene_dir)
    out_dir = Path(out_dir)
    views = options.views if options.views is not None else scene.view_ids
    missing = [v for v in views if v not in scene.pairs]
    if missing:
        raise InputError(f"--views names view(s) {missing} that pair.txt does not list", scene.root / "pair.txt")
    masks = scene_masks(scene, options.masks, options.masks_partial)
    todo = [v for v in views if options.overwrite or not view_is_done(out_dir, v)]
    if todo and options.adapt_minutes > 0:
        if is_graph_file(resolve_weights(options.weights)):
            raise InputError("--adapt fine-tunes a checkpoint, not an exported graph", options.weights)
        if resolve_architecture(options, resolve_weights(options.weights)) != "etmvsnet":
            raise InputError("--adapt fine-tunes ET-MVSNet weights only; leave it out for CasMVSNet")
        from etmvs_cli.training.adapt import adapt_to_scene

        adapted = adapt_to_scene(scene.root, resolve_weights(options.weights), out_dir, options.adapt_minutes,
                                 options.device, overwrite=options.overwrite)
        options = replace(options, weights=adapted.weights)
    if todo:  # every worker gets the same, resolved hypotheses
        weights = resolve_weights(options.weights)
        # a malformed card or a checkpoint of the wrong network fails before any output
        architecture, hypotheses, record = resolve_record(options, weights)
        options = replace(options, arch=architecture, ndepths=hypotheses.ndepths, depth_ratios=hypotheses.depth_ratios,
                          input_scale=InputScale(**record["input_scale"]))
        options = resolve_graph(options, weights, architecture, hypotheses, on_export)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "pair.txt") as tmp:
        shutil.copyfile(scene.root / "pair.txt", tmp)
    if todo:
        write_weights_record(out_dir, record)
    if on_start is not None:
        on_start(len(views))
    for view in views:
        if view not in todo and on_view is not None:
            on_view(view, True)
    masks = {view: path.resolve() for view, path in masks.items()}
    job = ViewJob(setup=partial(_DepthWorker.start, scene.root.resolve(), out_dir.resolve(), options, masks),
                  work=_DepthWorker.estimate, device=options.device)
    written = []
    for view in map_views(job, todo, options.cluster):
        written.append(view)
        if on_view is not None:
            on_view(view, False)
    return written


@dataclass
class _DepthWorker:
    """What one worker holds: the scene, the network on its device, where the outputs go."""

    scene: Scene
    model: torch.nn.Module
    device: torch.device
    out_dir: Path
    options: DepthOptions
    masks: dict[int, Path]

    @classmethod
    def start(cls, scene_dir: Path, out_dir: Path, options: DepthOptions, masks: dict[int, Path]) -> _DepthWorker:
        device = resolve_device(options.device)
        return cls(Scene(scene_dir), load_model(options, device), device, out_dir, options, masks)

    def estimate(self, view: int) -> int:
        """Depth and confidence of ``view``, its five files written; returns ``view``."""
        options = self.options
        view_set = self.scene.load_views(
            view, options.num_views, options.max_width, options.max_height, NUM_PLANES, options.interval_scale,
            input_layout(options.arch), options.input_scale or InputScale(),
        )
        depth, confidence, flat = predict_with_flatness(self.model, view_set, self.device, options.confidence)
        keep = apply_mask(depth, confidence, self.masks[view]) if view in self.masks else None
        write_view_outputs(self.out_dir, view_set, depth, confidence, flat)
        if keep is not None:
            write_mask(self.out_dir / "masks" / f"{view:08d}.png", keep)
        return view
