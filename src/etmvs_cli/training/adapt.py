"""Adapting weights to one scene: a bounded self-supervised fine-tune on its own views.

``etmvs depth --adapt MINUTES`` (and ``reconstruct``) fine-tunes a copy of the weights on the
posed scene it is about to estimate, with the photometric, smoothness and multi-view
consistency losses of :mod:`etmvs_cli.training.self_supervised` (no depth is needed), for at
most ``MINUTES`` of training, then estimates the depth maps with the copy. The copy is kept in
the depth output folder (``adapted.ckpt``, the authors' format, with a card naming the weights
it came from and keeping their recommended fusion threshold), the run beside it (``adapt/``),
and what it did in ``adapt.json``. A second run on the same folder reuses the copy.

The photometric loss alone lets the weights drift: on a scene with large textureless areas it
can be lowered by depths that are wrong. Each step therefore also takes the supervised depth
loss on an *anchor*: a few synthetic scenes (``etmvs synth``) rendered at the adaptation size,
part of whose surfaces are textured with the scene's own photos, so that the weights are held
to what they knew while they meet the scene's appearance (``anchor_scenes=0`` turns it off).

Cost: rendering the anchor (about a second a scene at 256 x 320, before the minutes start),
then per step one forward and backward pass over a pair of reference views (with their
sources) and one over an anchor sample, at :func:`adapt_size`; steps per minute do not depend
on the number of photos, and with more photos each view is simply visited fewer times.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import write_text_atomic
from etmvs_cli.scene import Scene, read_image_rgb
from etmvs_cli.training.export import export_weights
from etmvs_cli.weights.record import read_card

ADAPTED_WEIGHTS = "adapted.ckpt"
ADAPT_RECORD = "adapt.json"
ADAPT_RUN = "adapt"
#: Longest side of the views during adaptation (pixels): small enough for a few CPU minutes.
ADAPT_LONGEST_SIDE = 320
ADAPT_LR = 1e-4
ADAPT_ANCHOR = "adapt_anchor"
#: Synthetic scenes in the anchor, views per scene, and the share of their surfaces textured
#: with the scene's photos (the rest procedural, as in training).
ADAPT_ANCHOR_SCENES = 8
ADAPT_ANCHOR_VIEWS = 6
ADAPT_ANCHOR_PHOTO_SHARE = 0.6


@dataclass
class AdaptResult:
    """The adapted copy, the steps and seconds it took (training; ``anchor_seconds``: rendering
    its anchor before), the loss of the first and last logging windows, and the anchor's size;
    ``reused``: an earlier run's copy was found and kept."""

    weights: Path
    minutes: float
    steps: int
    seconds: float
    first_loss: float | None
    last_loss: float | None
    anchor_scenes: int = 0
    anchor_seconds: float = 0.0
    reused: bool = False

    def record(self) -> dict:
        return {"weights": str(self.weights), "minutes": self.minutes, "steps": self.steps,
                "seconds": round(self.seconds, 1), "first_loss": self.first_loss, "last_loss": self.last_loss,
                "anchor_scenes": self.anchor_scenes, "anchor_seconds": round(self.anchor_seconds, 1)}


def adapt_size(scene: Scene, longest: int = ADAPT_LONGEST_SIDE) -> tuple[int, int]:
    """``(height, width)``, multiples of 64, of the scene's first image scaled so that its
    longer side is about ``longest``."""
    height, width = read_image_rgb(scene.image_path(scene.view_ids[0])).shape[:2]
    scale = longest / max(height, width)
    return max(64, round(height * scale / 64) * 64), max(64, round(width * scale / 64) * 64)


def render_anchor(scene: Scene, out: Path, height: int, width: int, scenes: int = ADAPT_ANCHOR_SCENES,
                  seed: int = 0) -> Path:
    """Render the anchor of :func:`adapt_to_scene` into ``out`` (MVSNet layout with depth):
    ``scenes`` synthetic scenes of :data:`ADAPT_ANCHOR_VIEWS` views at ``height x width``,
    textured partly with the photos of ``scene``. Returns ``out``."""
    from etmvs_cli.run.local import worker_count
    from etmvs_cli.training.synth.generate import SynthOptions, generate

    photos = tuple(str(path) for view in scene.view_ids if (path := scene.image_path(view)) is not None)
    options = SynthOptions(scenes=scenes, views=ADAPT_ANCHOR_VIEWS, height=height, width=width, seed=seed,
                           texture_sources=photos, photo_share=ADAPT_ANCHOR_PHOTO_SHARE, depth_format="npy16",
                           workers=min(scenes, worker_count()), overwrite=True)
    generate(out, options)
    return out


def read_adapt_record(out_dir: str | Path) -> dict | None:
    """What :func:`adapt_to_scene` recorded in ``out_dir``, or ``None``."""
    path = Path(out_dir) / ADAPT_RECORD
    return json.loads(path.read_text()) if path.is_file() else None


def adapt_to_scene(scene_dir: str | Path, weights: str | Path, out_dir: str | Path, minutes: float,
                   device: str = "auto", num_views: int = 3, overwrite: bool = False,
                   anchor_scenes: int = ADAPT_ANCHOR_SCENES) -> AdaptResult:
    """Fine-tune a copy of ``weights`` on the posed scene ``scene_dir`` for at most ``minutes``
    of training, with the supervised loss on ``anchor_scenes`` synthetic scenes beside it (0:
    the self-supervised losses alone), and write it to ``out_dir/adapted.ckpt``; see the
    module docstring."""
    from etmvs_cli.training.trainer import TrainConfig, train

    if minutes <= 0:
        raise InputError(f"--adapt must be a positive number of minutes, got {minutes}")
    out_dir = Path(out_dir)
    dest = out_dir / ADAPTED_WEIGHTS
    previous = read_adapt_record(out_dir)
    if dest.is_file() and previous is not None and not overwrite:
        return AdaptResult(dest, previous["minutes"], previous["steps"], previous["seconds"],
                           previous.get("first_loss"), previous.get("last_loss"), previous.get("anchor_scenes", 0),
                           previous.get("anchor_seconds", 0.0), reused=True)
    if anchor_scenes < 0:
        raise InputError(f"the adaptation anchor needs 0 or more scenes, got {anchor_scenes}")
    scene = Scene(scene_dir)
    height, width = adapt_size(scene)
    run_dir = out_dir / ADAPT_RUN
    if run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    rendering_started = time.monotonic()
    anchor = render_anchor(scene, out_dir / ADAPT_ANCHOR, height, width, anchor_scenes) if anchor_scenes else None
    anchor_seconds = time.monotonic() - rendering_started
    config = TrainConfig(data=str(anchor) if anchor else None, dataset="mvsnet",
                         self_supervised=(str(scene.root),), out=str(run_dir), init=str(weights),
                         views=min(num_views, max(2, len(scene.view_ids))), height=height, width=width,
                         batch_size=1, lr=ADAPT_LR, warmup_steps=0, epochs=1000, milestones=(1e9,),
                         max_minutes=minutes, device=device, workers=0, log_every=5, save_every_minutes=1e9)
    started = time.monotonic()
    result = train(config)
    card = read_card(weights)
    adapted_card = {"name": f"{card.get('name') or Path(weights).stem}, adapted to {scene.root.name}",
                    "adapted_from": str(weights), "adapt_minutes": minutes, "adapt_steps": result.steps}
    adapted_card |= {key: card[key] for key in ("fusion_conf", "fusion_rule", "hypotheses") if key in card}
    export_weights(run_dir / "weights.ckpt", dest, adapted_card)
    adapted = AdaptResult(dest, minutes, result.steps, time.monotonic() - started, result.first_loss,
                          result.last_loss, anchor_scenes, anchor_seconds)
    write_text_atomic(out_dir / ADAPT_RECORD, json.dumps(adapted.record(), indent=1) + "\n")
    return adapted
