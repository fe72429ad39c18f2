"""Training ET-MVSNet: the paper's recipe, time budgets, resume, NaN guard, DDP, mixed precision.

One :class:`TrainConfig` describes a run; :func:`train` runs it in a run folder:

- ``config.json``: the configuration; ``log.jsonl``: one record per logging window
  (``"kind": "train"``) and per validation (``"kind": "val"``); ``curves.png``: the curves;
- ``last.ckpt``: model, optimiser and progress (the authors' ``{"epoch", "model",
  "optimizer"}`` plus our ``"etmvs"`` metadata), rewritten at every epoch end, every
  ``save_every_minutes``, at the end and on an interruption (Ctrl-C, or SIGTERM through the
  CLI; single-process runs); ``--resume`` continues from it;
- ``model_{epoch:06d}.ckpt``: the weights at the end of each epoch (authors' naming);
- ``weights.ckpt``: the final weights alone (no optimiser state), the file to ship or to give
  ``etmvs depth --weights``.

The host never waits for the device inside a logging window: losses stay on the device until
the window closes; then one transfer checks them for NaN/inf, writes the record, and keeps a
device-side copy of the good weights. A non-finite loss restores the last good weights, saves
them as ``nan_stop.ckpt`` and stops with :class:`TrainingError` naming the step.

Launched by ``torchrun`` (``WORLD_SIZE`` > 1) it trains with DistributedDataParallel: nccl on
GPUs, gloo on CPUs; rank 0 writes the run folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from etmvs_cli.device import resolve_device
from etmvs_cli.errors import CheckpointError, InputError, TrainingError
from etmvs_cli.io.atomic import write_text_atomic
from etmvs_cli.model import load_checkpoint, save_checkpoint
from etmvs_cli.model.checkpoint import architecture_name
from etmvs_cli.model.networks import ARCHITECTURES, build_network, has_epipolar_transformer, input_layout
from etmvs_cli.model.etmvsnet import AUTHORS_DEPTH_RATIOS, AUTHORS_NDEPTHS
from etmvs_cli.training.datasets import MVSTrainingDataset, SampleOptions, open_layout
from etmvs_cli.training.loss import training_loss
from etmvs_cli.training.metrics import depth_metrics, stage_range_misses
from etmvs_cli.training.plot import plot_curves
from etmvs_cli.training.sampler import EpochSampler
from etmvs_cli.training.schedule import learning_rate
from etmvs_cli.training.self_supervised import PairedViews, PosedLayout, join_pair_batch, self_supervised_loss
from etmvs_cli.weights.record import hypotheses_problem

CHECKPOINT_FORMAT = "etmvs-train-1"


@dataclass
class TrainConfig:
    """A training run. Defaults are the paper's DTU recipe (section 6 of the reference text).

    Data: ``data`` (root), ``dataset`` (``auto``/``mvsnet``/``dtu``/``blendedmvs``),
    ``train_list``; optional validation set ``val_data``/``val_list`` (same layout kind).
    Samples: ``views`` per sample, ``height``/``width`` (``None``: stored size rounded down to
    64), ``crop`` (``scaled``: views scaled to that size; ``native``: windows of that size cut
    at the stored resolution), ``robust`` training. Optimiser: Adam ``lr``, ``warmup_steps`` from ``lr *
    warmup_start``, ``lr_decay`` at ``milestones`` (epochs), ``epochs``, ``batch_size`` per
    process. Budget: ``max_minutes`` of training (the schedule's epochs are then spread over
    whichever ends first, the epochs or the time), ``max_steps``. ``init``: weights to start
    from (fine-tuning). ``device``: auto/cpu/cuda; ``amp``: autocast (bf16 where supported,
    else fp16 with loss scaling); ``workers``: DataLoader processes. ``self_supervised``:
    posed scenes without depth (MVSNet layout) trained on with the losses of
    :mod:`etmvs_cli.training.self_supervised`, weighted by ``self_supervised_weight``: with
    ``data`` each step adds one pair of their views to the supervised batch's loss; with
    ``data`` ``None`` they are the whole training set. ``arch``: the network
    (:data:`etmvs_cli.model.networks.ARCHITECTURES`), trained with its authors' loss
    (:func:`etmvs_cli.training.loss.training_loss`). ``ndepths``, ``depth_ratios``: the depth
    hypotheses per cascade stage the network is trained and validated with.
    """

    data: str | None
    out: str = "runs/train"
    dataset: str = "auto"
    train_list: str | None = None
    val_data: str | None = None
    val_list: str | None = None
    views: int = 5
    height: int | None = None
    width: int | None = None
    robust: bool = True
    crop: str = "scaled"
    batch_size: int = 4
    epochs: int = 15
    lr: float = 1e-3
    warmup_steps: int = 500
    warmup_start: float = 1.0 / 3.0
    milestones: tuple[float, ...] = (6, 8, 10, 12)
    lr_decay: float = 0.5
    max_minutes: float | None = None
    max_steps: int | None = None
    init: str | None = None
    device: str = "auto"
    amp: bool = False
    workers: int = 4
    seed: int = 0
    log_every: int = 20
    val_every: int = 0
    val_batches: int = 25
    save_every_minutes: float = 10.0
    self_supervised: tuple[str, ...] = ()
    self_supervised_weight: float = 1.0
    ndepths: tuple[int, ...] = AUTHORS_NDEPTHS
    depth_ratios: tuple[float, ...] = AUTHORS_DEPTH_RATIOS
    arch: str = "etmvsnet"

    def validate(self) -> None:
        if not self.data and not self.self_supervised:
            raise InputError("give the training data folder, --self-supervised scenes, or both")
        if self.batch_size < 1 or self.epochs < 1 or self.log_every < 1 or self.workers < 0:
            raise InputError("--batch-size, --epochs and --log-every must be >= 1 and --workers >= 0")
        if self.lr <= 0:
            raise InputError(f"--lr must be positive, got {self.lr}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise InputError(f"--max-minutes must be positive, got {self.max_minutes}")
        if self.arch not in ARCHITECTURES:
            raise InputError(f"--arch must be one of {', '.join(ARCHITECTURES)}, got {self.arch!r}")
        problem = hypotheses_problem(self.ndepths, self.depth_ratios, architecture=self.arch)
        if problem:
            raise InputError(problem)
        if self.self_supervised and self.arch != "etmvsnet":
            raise InputError("--self-supervised trains ET-MVSNet only; leave it out for CasMVSNet")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, values: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in values.items() if k in known}
        for name in ("milestones", "self_supervised", "ndepths", "depth_ratios"):
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)


@dataclass
class TrainProgress:
    """What the progress callback gets after every logging window."""

    step: int
    total_steps: int
    epoch: float
    loss: float
    elapsed_s: float
    lr: float


@dataclass
class TrainResult:
    """A finished run: folder, steps done, why it stopped, and the mean training loss of its
    first and last logging windows."""

    run_dir: Path
    steps: int
    epochs: float
    stopped: str
    checkpoint: Path
    first_loss: float | None = None
    last_loss: float | None = None
    last_val: dict = field(default_factory=dict)
    main_process: bool = True


@dataclass
class _Distributed:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _start_distributed(device_name: str) -> tuple[_Distributed, torch.device]:
    """Join the process group when launched by torchrun; pick this process's device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = resolve_device(device_name)
    if world <= 1:
        return _Distributed(), device
    context = _Distributed(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if device.type == "cuda":
        device = torch.device("cuda", context.local_rank)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return context, device


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, (list, tuple)):
        return [_to_device(b, device) for b in batch]
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch


def _autocast(device: torch.device, enabled: bool) -> tuple[contextlib.AbstractContextManager, bool]:
    """(autocast context, whether loss scaling is needed)."""
    if not enabled:
        return contextlib.nullcontext(), False
    if device.type == "cuda":
        if torch.cuda.is_bf16_supported():
            return torch.autocast("cuda", dtype=torch.bfloat16), False
        return torch.autocast("cuda", dtype=torch.float16), True
    return torch.autocast("cpu", dtype=torch.bfloat16), False


def _forward(model: torch.nn.Module, batch: dict) -> list:
    return model(batch["images"], batch["proj_matrices"], batch["depth_min"], batch["depth_max"],
                 epipolar_labels=batch.get("epipolar_labels"))


def _sample_options(config: TrainConfig, robust: bool) -> SampleOptions:
    return SampleOptions(num_views=config.views, height=config.height, width=config.width, robust=robust,
                         colour_jitter=0.5 if robust else 0.0, seed=config.seed, crop=config.crop,
                         layout=input_layout(config.arch), epipolar_labels=has_epipolar_transformer(config.arch))


def _dataset(config: TrainConfig, root: str, list_file: str | None, robust: bool) -> MVSTrainingDataset:
    return MVSTrainingDataset(open_layout(config.dataset, root, list_file), _sample_options(config, robust))


def _cycle(loader: DataLoader, sampler: EpochSampler):
    """The batches of ``loader`` forever, a new epoch of ``sampler`` each pass."""
    epoch = 0
    while True:
        sampler.set_epoch(epoch)
        yield from loader
        epoch += 1


def _loader(dataset: MVSTrainingDataset, sampler: EpochSampler, config: TrainConfig, device: torch.device,
            drop_last: bool) -> DataLoader:
    workers = config.workers
    # its own generator, so that starting an epoch does not draw from the global RNG that dropout
    # uses (a resumed run then repeats the uninterrupted one exactly)
    return DataLoader(dataset, batch_size=config.batch_size, sampler=sampler, num_workers=workers,
                      pin_memory=device.type == "cuda", drop_last=drop_last, persistent_workers=workers > 0,
                      prefetch_factor=4 if workers > 0 else None,
                      generator=torch.Generator().manual_seed(config.seed))


@torch.no_grad()
def validate(model: torch.nn.Module, loader: DataLoader, device: torch.device, amp: bool,
             max_batches: int) -> dict[str, float]:
    """Loss per stage and depth metrics of the last stage (pixel-weighted over batches)."""
    module = model.module if hasattr(model, "module") else model
    was_training = module.training
    module.eval()
    sums: dict[str, float] = {}
    pixels = 0
    batches = 0
    autocast, _ = _autocast(device, amp)
    for batch in loader:
        if batches >= max_batches:
            break
        batch = _to_device(batch, device)
        with autocast:
            outputs = _forward(module, batch)
        total, per_stage = training_loss(architecture_name(module))(outputs, batch["depth"], batch["mask"])
        misses = stage_range_misses(outputs, batch["depth"], batch["mask"])
        metrics = depth_metrics(outputs[-1].depth.float(), batch["depth"][-1], batch["mask"][-1])
        count = int(metrics.pop("valid_pixels", 0))
        values = {"loss": float(total), **{f"loss_stage{s + 1}": float(v) for s, v in enumerate(per_stage)},
                  **{f"range_miss_stage{s + 1}": float(v) for s, v in enumerate(misses)}}
        for key, value in values.items():
            sums[key] = sums.get(key, 0.0) + value
        if count:
            for key, value in metrics.items():
                sums["px:" + key] = sums.get("px:" + key, 0.0) + value * count
        pixels += count
        batches += 1
    module.train(was_training)
    out = {k: v / max(batches, 1) for k, v in sums.items() if not k.startswith("px:")}
    out.update({k[3:]: v / max(pixels, 1) for k, v in sums.items() if k.startswith("px:")})
    out["batches"] = batches
    return out


class _Run:
    """The state of one training process."""

    def __init__(self, config: TrainConfig, run_dir: Path, resume: bool):
        config.validate()
        self.config = config
        self.run_dir = run_dir
        self.ctx, self.device = _start_distributed(config.device)
        torch.manual_seed(config.seed)
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        self.posed = (PairedViews(PosedLayout(config.self_supervised), _sample_options(config, robust=False))
                      if config.self_supervised else None)
        self.train_set = (_dataset(config, config.data, config.train_list, robust=config.robust) if config.data
                          else self.posed)
        self.posed_batches = None
        self.val_set = _dataset(config, config.val_data, config.val_list, robust=False) if config.val_data else None
        self.sampler = EpochSampler(len(self.train_set), config.seed, True, self.ctx.rank, self.ctx.world)
        self.steps_per_epoch = self.sampler.per_rank // config.batch_size
        if self.steps_per_epoch < 1:
            raise InputError(f"the training set has {len(self.train_set)} samples, fewer than one batch of "
                             f"{config.batch_size} per process ({self.ctx.world} processes)")
        self.model = build_network(config.arch, config.ndepths, config.depth_ratios).to(self.device)
        self.loss = training_loss(config.arch)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr, betas=(0.9, 0.999))
        self.step, self.epoch, self.epoch_step, self.elapsed_before = 0, 0, 0, 0.0
        if resume:
            self._load_resume_state()
        elif config.init:
            load_checkpoint(config.init, self.model, map_location="cpu")
        self.model.train()
        self.autocast, needs_scaling = _autocast(self.device, config.amp)
        self.scaler = torch.amp.GradScaler("cuda") if needs_scaling else None
        self.net = self.model
        if self.ctx.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=True)
        self.window: list[torch.Tensor] = []
        self.window_metrics: dict[str, float] = {}
        self.window_start = time.monotonic()
        self.good = self._snapshot()
        self.first_loss: float | None = None
        self.last_loss: float | None = None
        self.last_val: dict = {}

    # -- state -----------------------------------------------------------------------------
    def _load_resume_state(self) -> None:
        path = self.run_dir / "last.ckpt"
        if not path.is_file():
            raise InputError("--resume: the run folder has no last.ckpt to continue from", self.run_dir)
        try:
            content = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise CheckpointError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from None
        load_checkpoint(content, self.model)
        meta = content.get("etmvs", {})
        if "optimizer" in content:
            self.optimizer.load_state_dict(content["optimizer"])
        self.step = int(meta.get("step", 0))
        self.epoch = int(meta.get("next_epoch", 0))
        self.epoch_step = int(meta.get("epoch_step", 0))
        self.elapsed_before = float(meta.get("elapsed_s", 0.0))
        rng = meta.get("rng", {})
        if "cpu" in rng:
            torch.set_rng_state(rng["cpu"])
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], self.device)

    def _snapshot(self) -> tuple[dict, dict, int]:
        """Device-side copies of the weights and optimiser state (no host sync)."""
        model = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        optim = self.optimizer.state_dict()
        optim = {"state": {k: {n: (t.clone() if isinstance(t, torch.Tensor) else t) for n, t in s.items()}
                           for k, s in optim["state"].items()},
                 "param_groups": [dict(g) for g in optim["param_groups"]]}
        return model, optim, self.step

    def elapsed(self) -> float:
        return self.elapsed_before + (time.monotonic() - self.started)

    def epoch_progress(self) -> float:
        progress = self.step / self.steps_per_epoch
        if self.config.max_minutes:
            progress = max(progress, self.elapsed() / (self.config.max_minutes * 60.0) * self.config.epochs)
        return progress

    def meta(self, **extra: Any) -> dict:
        rng = {"cpu": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        return {"format": CHECKPOINT_FORMAT, "step": self.step, "next_epoch": self.epoch, "epoch_step": self.epoch_step,
                "elapsed_s": self.elapsed(), "world_size": self.ctx.world, "config": self.config.to_json(),
                "rng": rng, **extra}

    def save(self, name: str, with_optimizer: bool = True, **extra: Any) -> Path:
        """Write a checkpoint (rank 0). Its ``epoch`` is the last epoch begun, 0-based, as the
        authors' files have it; ``etmvs.next_epoch`` and ``etmvs.epoch_step`` say exactly where
        a resumed run goes on."""
        path = self.run_dir / name
        if self.ctx.main:
            kwargs = {"optimizer": self.optimizer.state_dict()} if with_optimizer else {}
            last_epoch = max(self.epoch - (0 if self.epoch_step else 1), 0)
            save_checkpoint(path, self.model, epoch=last_epoch, etmvs=self.meta(**extra), **kwargs)
        if name == "last.ckpt":
            self.last_save = time.monotonic()
        return path

    def log(self, record: dict) -> None:
        if self.ctx.main:
            with open(self.run_dir / "log.jsonl", "a") as fh:
                fh.write(json.dumps(record) + "\n")

    # -- the loop --------------------------------------------------------------------------
    def train_step(self, batch: dict, with_metrics: bool) -> None:
        """One optimiser step; ``with_metrics`` also measures this batch's depth errors for the log."""
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.config.lr, self.step, self.epoch_progress(), self.config.warmup_steps,
                                        self.config.warmup_start, self.config.milestones, self.config.lr_decay)
        if "a" in batch:  # the training set is the self-supervised pairs alone
            batch = join_pair_batch(batch)
        with self.autocast:
            outputs = _forward(self.net, batch)
        total, per_stage = self.loss(outputs, batch["depth"], batch["mask"])
        if self.posed is not None:
            posed = batch if self.train_set is self.posed else join_pair_batch(_to_device(next(self._posed()),
                                                                                       self.device))
            with self.autocast:
                posed_outputs = outputs if posed is batch else _forward(self.net, posed)
            extra, _ = self_supervised_loss(posed_outputs, posed["images"], posed["proj_matrices"],
                                            pairs=posed["images"].shape[0] // 2)
            total = total + self.config.self_supervised_weight * extra
        self.optimizer.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(total).backward()
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            total.backward()
            self.optimizer.step()
        self.window.append(torch.stack([total.detach(), *[s.detach() for s in per_stage]]).float())
        self.step += 1
        self.epoch_step += 1
        if with_metrics:
            with torch.no_grad():
                misses = stage_range_misses(outputs, batch["depth"], batch["mask"])
                metrics = depth_metrics(outputs[-1].depth.detach().float(), batch["depth"][-1], batch["mask"][-1])
            metrics.pop("valid_pixels", None)
            self.window_metrics = {**{f"range_miss_stage{s + 1}": float(m) for s, m in enumerate(misses)}, **metrics}

    def _posed(self):
        """The iterator over self-supervised pair batches (one pair each), made on first use."""
        if self.posed_batches is None:
            sampler = EpochSampler(len(self.posed), self.config.seed + 1, True, self.ctx.rank, self.ctx.world)
            loader = DataLoader(self.posed, batch_size=1, sampler=sampler, num_workers=0)
            self.posed_batches = _cycle(loader, sampler)
        return self.posed_batches

    def close_window(self) -> None:
        """Check the window's losses (one host transfer), log them, keep the good weights."""
        if not self.window:
            return
        losses = torch.stack(self.window)
        bad = (~torch.isfinite(losses)).any() | ~torch.stack(
            [torch.isfinite(p).all() for p in self.model.parameters()]).all()
        # one collective per window: any rank's trouble stops all; the logged loss is the mean over ranks
        shared = torch.cat([bad.to(torch.float32).reshape(1), losses.mean(dim=0)])
        if self.ctx.world > 1:
            dist.all_reduce(shared, op=dist.ReduceOp.SUM)
            shared[1:] /= self.ctx.world
        shared = shared.cpu()
        losses_host = losses.cpu()
        first_step = self.step - len(self.window) + 1
        if float(shared[0]) > 0:
            rows = (~torch.isfinite(losses_host)).any(dim=1).nonzero()
            bad_step = first_step + int(rows[0]) if len(rows) else self.step
            value = float(losses_host[int(rows[0]), 0]) if len(rows) else float("nan")
            model_state, optim_state, good_step = self.good
            self.model.load_state_dict(model_state)
            self.optimizer.load_state_dict(optim_state)
            self.step = good_step
            path = self.save("nan_stop.ckpt", stopped_at_step=bad_step)
            self.log({"kind": "stop", "reason": "non-finite loss", "step": bad_step, "loss": str(value)})
            raise TrainingError(f"the loss became {value} at step {bad_step}; training stopped and the last good "
                                f"weights (step {good_step}) were saved to {path}. Lower --lr, or check the data.")
        self.good = self._snapshot()
        mean = shared[1:]
        now = time.monotonic()
        record = {"kind": "train", "step": self.step, "epoch": round(self.epoch_progress(), 4),
                  "lr": self.optimizer.param_groups[0]["lr"], "loss": float(mean[0]),
                  **{f"loss_stage{s}": float(mean[s]) for s in range(1, len(mean))},
                  "samples_per_s": len(self.window) * self.config.batch_size * self.ctx.world
                  / max(now - self.window_start, 1e-9),
                  "elapsed_s": round(self.elapsed(), 2), **self.window_metrics}
        self.log(record)
        self.window_metrics = {}
        if self.first_loss is None:
            self.first_loss = float(mean[0])
        self.last_loss = float(mean[0])
        self.window = []
        self.window_start = now

    def run_validation(self) -> None:
        if self.val_set is None:
            return
        if self.ctx.main:
            sampler = EpochSampler(len(self.val_set), self.config.seed, shuffle=False)
            loader = DataLoader(self.val_set, batch_size=self.config.batch_size, sampler=sampler,
                                num_workers=min(self.config.workers, 2), pin_memory=self.device.type == "cuda",
                                generator=torch.Generator().manual_seed(self.config.seed))
            result = validate(self.model, loader, self.device, self.config.amp, self.config.val_batches)
            self.last_val = result
            self.log({"kind": "val", "step": self.step, "epoch": round(self.epoch_progress(), 4), **result})
            plot_curves(self.run_dir / "log.jsonl", self.run_dir / "curves.png")
        if self.ctx.world > 1:
            dist.barrier()

    def _run_epoch(self, loader: DataLoader, budget: float | None, total_steps: int,
                   on_progress: Callable[[TrainProgress], None] | None) -> str:
        """The rest of the current epoch: ``"finished"``, or why it stopped early."""
        config = self.config
        if config.max_steps is not None and self.step >= config.max_steps:
            return "max steps"  # a run resumed after its last step (killed while saving) has nothing left to do
        for batch in loader:
            batch = _to_device(batch, self.device)
            closes = (len(self.window) + 1 >= config.log_every or self.epoch_step + 1 >= self.steps_per_epoch
                      or (config.max_steps is not None and self.step + 1 >= config.max_steps))
            self.train_step(batch, with_metrics=closes)
            out_of_time = budget is not None and self.elapsed() >= budget
            out_of_steps = config.max_steps is not None and self.step >= config.max_steps
            if len(self.window) >= config.log_every or out_of_time or out_of_steps:
                self.close_window()
                if on_progress and self.ctx.main:
                    on_progress(TrainProgress(self.step, total_steps, self.epoch_progress(),
                                              self.last_loss or float("nan"), self.elapsed(),
                                              self.optimizer.param_groups[0]["lr"]))
            if config.val_every and self.step % config.val_every == 0:
                self.close_window()
                self.run_validation()
            if out_of_time or out_of_steps:
                return "time budget" if out_of_time else "max steps"
            if time.monotonic() - self.last_save > config.save_every_minutes * 60.0:
                self.close_window()
                self.save("last.ckpt")
        return "finished"

    def run(self, on_progress: Callable[[TrainProgress], None] | None) -> TrainResult:
        config = self.config
        self.started = self.last_save = time.monotonic()
        budget = config.max_minutes * 60.0 if config.max_minutes else None
        total_steps = config.epochs * self.steps_per_epoch
        if config.max_steps:
            total_steps = min(total_steps, config.max_steps)
        loader = _loader(self.train_set, self.sampler, config, self.device, drop_last=True)
        stopped = "finished"
        while self.epoch < config.epochs and stopped == "finished":
            self.sampler.set_epoch(self.epoch, self.epoch_step * config.batch_size)
            try:
                stopped = self._run_epoch(loader, budget, total_steps, on_progress)
            except KeyboardInterrupt:
                if self.ctx.world > 1:  # the other processes may sit in a collective: no orderly save
                    raise
                stopped = "interrupted"
                self.log({"kind": "stop", "reason": "interrupted", "step": self.step})
            self.close_window()
            if stopped == "finished":
                self.save(f"model_{self.epoch:06d}.ckpt", with_optimizer=False)
                self.epoch += 1
                self.epoch_step = 0
                if not config.val_every:
                    self.run_validation()
            self.save("last.ckpt")
        if stopped != "interrupted" and (stopped != "finished" or config.val_every):
            self.run_validation()
        self.save("weights.ckpt", with_optimizer=False)
        if self.ctx.main:
            plot_curves(self.run_dir / "log.jsonl", self.run_dir / "curves.png")
        return TrainResult(self.run_dir, self.step, self.step / self.steps_per_epoch, stopped,
                           self.run_dir / "last.ckpt", self.first_loss, self.last_loss, self.last_val, self.ctx.main)


def train(config: TrainConfig, on_progress: Callable[[TrainProgress], None] | None = None) -> TrainResult:
    """Run ``config`` in a new run folder ``config.out`` (which must not hold a run already)."""
    run_dir = Path(config.out)
    if (run_dir / "last.ckpt").exists():
        raise InputError("the run folder already holds a run; continue it with --resume, or pick another --out",
                         run_dir)
    return _execute(config, run_dir, resume=False, on_progress=on_progress)


def resume(run_dir: str | Path, overrides: dict | None = None,
           on_progress: Callable[[TrainProgress], None] | None = None) -> TrainResult:
    """Continue the run in ``run_dir`` from its ``last.ckpt``; ``overrides`` replace config
    values (e.g. ``epochs``, ``max_minutes``, ``device``, ``workers``)."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise InputError("--resume: not a run folder (config.json is missing)", run_dir)
    values = json.loads(config_path.read_text())
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    values["out"] = str(run_dir)
    config = TrainConfig.from_json(values)
    return _execute(config, run_dir, resume=True, on_progress=on_progress)


def _execute(config: TrainConfig, run_dir: Path, resume: bool,
             on_progress: Callable[[TrainProgress], None] | None) -> TrainResult:
    run = _Run(config, run_dir, resume)
    if not resume and run.ctx.main:
        # Written once the settings and the data have been checked, so that a run refused for
        # bad input leaves no folder behind that looks like a run.
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(run_dir / "config.json", json.dumps(config.to_json(), indent=1) + "\n")
    try:
        run.log({"kind": "start", "step": run.step, "resume": resume, "world_size": run.ctx.world,
                 "device": str(run.device), "workers": config.workers, "amp": config.amp, "train_samples": len(run.train_set),
                 "steps_per_epoch": run.steps_per_epoch})
        return run.run(on_progress)
    finally:
        if run.ctx.world > 1 and dist.is_initialized():
            dist.destroy_process_group()
