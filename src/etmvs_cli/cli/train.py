"""``etmvs train``: train ET-MVSNet (the paper's recipe by default) or fine-tune a checkpoint."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import typer

from etmvs_cli.cli.app import app
from etmvs_cli.cli.common import (
    console,
    fail,
    parse_float_list,
    parse_int_list,
    parse_size,
    progress_bar,
    reports_errors,
)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Let a SIGTERM (a scheduler stopping the job) stop training as Ctrl-C does: with a checkpoint."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@app.command("train")
@reports_errors
def train_command(
    data: Path = typer.Argument(None, help="Training data folder (MVSNet layout with depth_gt/, DTU or BlendedMVS)."),
    out: Path = typer.Option(Path("runs/train"), "--out", "-o", help="Run folder: config, log, checkpoints, curves."),
    dataset: str = typer.Option("auto", "--dataset", help="Layout of the data: auto, mvsnet, dtu or blendedmvs."),
    train_list: Path = typer.Option(None, "--train-list", help="Text file naming the training scenes, one a line."),
    val_data: Path = typer.Option(None, "--val-data", help="Validation data folder (same layout kind)."),
    val_list: Path = typer.Option(None, "--val-list", help="Text file naming the validation scenes."),
    views: int = typer.Option(5, "--views", help="Views per sample: the reference and views-1 sources."),
    image_size: str = typer.Option(None, "--image-size",
                                   help="Training size HEIGHTxWIDTH, multiples of 64 (default: the stored size "
                                        "rounded down to 64)."),
    crop: str = typer.Option("scaled", "--crop",
                             help="How views reach --image-size: 'scaled' (scaled down to it, centre-cropped to its "
                                  "shape) or 'native' (a window of that size cut at the stored resolution, at a "
                                  "random place per sample; the centre for validation): the network then sees the "
                                  "disparities and texture scale of the larger stored images at the cost of the "
                                  "smaller size."),
    batch_size: int = typer.Option(4, "--batch-size", "-b", help="Samples per step (per process)."),
    epochs: int = typer.Option(None, "--epochs",
                               help="Epochs (default 15); the learning-rate milestones are in epochs."),
    lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate."),
    warmup_steps: int = typer.Option(500, "--warmup-steps", help="Linear warm-up from lr/3 over this many steps."),
    milestones: str = typer.Option("6,8,10,12", "--milestones", help="Epochs at which the rate is multiplied by --lr-decay."),
    lr_decay: float = typer.Option(0.5, "--lr-decay", help="Factor applied at each milestone."),
    max_minutes: float = typer.Option(None, "--max-minutes",
                                      help="Stop training after this many minutes (the run's total); the schedule "
                                           "is spread over whichever ends first, epochs or time."),
    max_steps: int = typer.Option(None, "--max-steps", help="Stop after this many optimiser steps."),
    init: Path = typer.Option(None, "--init", help="Start from this checkpoint (authors' format or ours): fine-tuning."),
    resume_dir: Path = typer.Option(None, "--resume", help="Continue the run in this folder from its last.ckpt."),
    device: str = typer.Option(None, "--device",
                               help="auto, cpu or cuda (torchrun: each process its own GPU); default auto, with "
                                    "--resume the run's own."),
    amp: bool = typer.Option(False, "--amp", help="Mixed precision (bf16 autocast where supported, else fp16)."),
    workers: int = typer.Option(None, "--workers", "-j",
                                help="DataLoader worker processes; default 4, with --resume the run's own."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sample order and augmentations."),
    robust: bool = typer.Option(True, "--robust/--no-robust",
                                help="Robust training: random sources, random scene scale, colour jitter."),
    log_every: int = typer.Option(20, "--log-every", help="Steps per log record (and per NaN check)."),
    val_every: int = typer.Option(0, "--val-every", help="Validate every N steps (0: at each epoch end)."),
    val_batches: int = typer.Option(25, "--val-batches", help="Batches per validation."),
    self_supervised: list[Path] = typer.Option(
        [], "--self-supervised",
        help="A posed scene without depth (MVSNet layout: images/, cams/, pair.txt, as etmvs sfm writes it) to "
             "train on with photometric, smoothness and multi-view consistency losses. Repeatable. With DATA, "
             "each step adds one pair of its views to the supervised loss; without DATA, it is all the training."),
    self_supervised_weight: float = typer.Option(1.0, "--self-supervised-weight",
                                                 help="Weight of the self-supervised loss against the supervised one."),
    arch: str = typer.Option("etmvsnet", "--arch",
                             help="The network: etmvsnet (cross entropy on every stage), casmvsnet or casmvsnet+et "
                                  "(CasMVSNet's smooth L1 on every stage's depth, weights 0.5,1,2)."),
    ndepths: str = typer.Option(None, "--ndepths",
                                help="Depth hypotheses per cascade stage, coarsest first, to train and validate with "
                                     "(default: the authors' training setting, 8,8,4,4 for ET-MVSNet, 48,32,8 for "
                                     "CasMVSNet)."),
    depth_ratios: str = typer.Option(None, "--depth-ratios",
                                     help="The refined ranges, as etmvs depth --depth-ratios (default: 0.5,0.5,0.5,0.5 "
                                          "for ET-MVSNet, 4,2,1 for CasMVSNet)."),
) -> None:
    """Train a depth network on depth ground truth with its authors' loss, Adam with warm-up and step decay."""
    from etmvs_cli.training.trainer import TrainConfig, TrainProgress, resume, train
    from etmvs_cli.weights.record import Hypotheses

    size = parse_size(image_size, "--image-size")
    height, width = size if size else (None, None)
    bar = progress_bar()
    task = None

    def on_progress(info: TrainProgress) -> None:
        nonlocal task
        if task is None:
            task = bar.add_task("training", total=info.total_steps)
        bar.update(task, completed=info.step,
                   description=f"training  loss {info.loss:.3f}  lr {info.lr:.2e}  epoch {info.epoch:.2f}")

    with bar, _sigterm_as_interrupt():
        if resume_dir is not None:
            overrides = {"epochs": epochs, "max_minutes": max_minutes,
                         "max_steps": max_steps, "device": device, "workers": workers, "amp": amp or None}
            result = resume(resume_dir, overrides, on_progress)
        else:
            if data is None and not self_supervised:
                fail("give the training data folder, --self-supervised scenes (or --resume RUN_DIR)")
            config = TrainConfig(
                data=str(data) if data else None, out=str(out), dataset=dataset, train_list=str(train_list) if train_list else None,
                val_data=str(val_data) if val_data else None, val_list=str(val_list) if val_list else None,
                views=views, height=height, width=width, crop=crop, robust=robust, batch_size=batch_size,
                epochs=15 if epochs is None else epochs, lr=lr,
                warmup_steps=warmup_steps, milestones=tuple(parse_float_list(milestones, "--milestones")),
                lr_decay=lr_decay, max_minutes=max_minutes, max_steps=max_steps,
                init=str(init) if init else None, device=device or TrainConfig.device, amp=amp,
                workers=TrainConfig.workers if workers is None else workers, seed=seed,
                log_every=log_every, val_every=val_every, val_batches=val_batches,
                self_supervised=tuple(str(p) for p in self_supervised),
                self_supervised_weight=self_supervised_weight,
                arch=arch,
                ndepths=tuple(parse_int_list(ndepths, "--ndepths") or ()) if ndepths else Hypotheses.authors(arch).ndepths,
                depth_ratios=(tuple(parse_float_list(depth_ratios, "--depth-ratios")) if depth_ratios
                              else Hypotheses.authors(arch).depth_ratios))
            result = train(config, on_progress)
    if not result.main_process:
        return
    if result.first_loss is not None:
        console.print(f"{result.steps} steps ({result.epochs:.2f} epochs, stopped: {result.stopped}); loss "
                      f"{result.first_loss:.4f} -> {result.last_loss:.4f}; run folder {result.run_dir}")
    if result.last_val:
        v = result.last_val
        console.print(f"validation: loss {v.get('loss', float('nan')):.4f}, within 1% "
                      f"{v.get('within_1pct', float('nan')):.3f}, mean relative error {v.get('rel_error', float('nan')):.4f}")
    console.print(f"weights: {result.run_dir / 'weights.ckpt'}")
    if result.stopped == "interrupted":
        console.print(f"[yellow]interrupted[/] at step {result.steps}: continue with "
                      f"etmvs train --resume {result.run_dir}")
        raise typer.Exit(130)
