"""What every command shares: console, error reporting, option parsing."""

from __future__ import annotations

import errno
import functools
import logging
import os
import sys
from collections.abc import Callable
from typing import TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from etmvs_cli.errors import EtmvsError, InputError
from etmvs_cli.geometry.cameras import InputScale

console = Console(stderr=True, highlight=False, soft_wrap=True)
F = TypeVar("F", bound=Callable)


def fail(message: str) -> None:
    """Print one red line and exit with status 1."""
    console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)  # shown as written, [x] and all
    raise typer.Exit(1)


#: What to do about an operating-system error, by errno.
_OS_ADVICE = {
    errno.ENOSPC: "no space left on the device; free some space or write to another disk, then run the "
                  "command again (finished files are kept)",
    errno.EDQUOT: "disk quota exceeded; free some space or write to another disk, then run the command again",
    errno.EACCES: "permission denied; choose a folder you may write to, or change its permissions",
    errno.EPERM: "operation not permitted; choose a folder you may write to, or change its permissions",
    errno.EROFS: "the file system is read-only; choose an output folder on a writable disk",
    errno.EEXIST: "a file has this name where a folder is needed; remove it or choose another path",
    errno.ENOTDIR: "a file stands where a folder is needed on this path; remove it or choose another path",
    errno.EISDIR: "this is a folder where a file is needed; choose a file name",
    errno.ENOENT: "no such file or folder (was it moved or deleted while the command ran?)",
    errno.ENAMETOOLONG: "the path is too long for the file system; choose a shorter one",
    errno.EMFILE: "too many open files; raise the limit (ulimit -n) and run the command again",
    errno.EIO: "input/output error; the disk may be failing or full",
}


def describe_os_error(exc: OSError) -> str:
    """One line for an operating-system error: the path at fault and what to do about it."""
    path = exc.filename2 if exc.errno == errno.EEXIST and exc.filename2 else exc.filename
    if exc.errno is None and path is None:
        return str(exc)
    advice = _OS_ADVICE.get(exc.errno, exc.strerror or str(exc))
    return f"{os.fsdecode(path)}: {advice}" if path is not None else advice


class _WarningLine(logging.Handler):
    """Prints the library's warnings (logger ``etmvs_cli``) as one yellow line each."""

    def emit(self, record: logging.LogRecord) -> None:
        console.print(f"[yellow]warning:[/] {escape(record.getMessage())}", soft_wrap=True)


def _warnings_to_console() -> logging.Handler:
    logger = logging.getLogger("etmvs_cli")
    handler = _WarningLine(logging.WARNING)
    logger.addHandler(handler)
    if logger.level == logging.NOTSET:
        logger.setLevel(logging.WARNING)
    return handler


def reports_errors(func: F) -> F:
    """Turn the library's typed errors, operating-system errors (disk full, permission denied,
    ...) and a Ctrl-C into one line and a non-zero exit; print the library's warnings."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        handler = _warnings_to_console()
        try:
            return func(*args, **kwargs)
        except EtmvsError as exc:
            fail(str(exc))
        except OSError as exc:
            fail(describe_os_error(exc))
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/]: files already finished are kept, nothing is left half-written")
            sys.exit(130)
        finally:
            logging.getLogger("etmvs_cli").removeHandler(handler)

    return wrapper  # type: ignore[return-value]


def parse_int_list(value: str | None, option: str) -> list[int] | None:
    """``"0,3,7"`` -> ``[0, 3, 7]``; ``None`` or ``""`` -> ``None``."""
    if value is None or not value.strip():
        return None
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        fail(f"{option}: expected comma-separated integers, got {value!r}")


def parse_float_list(value: str, option: str) -> list[float]:
    try:
        return [float(v) for v in value.split(",") if v.strip()]
    except ValueError:
        fail(f"{option}: expected comma-separated numbers, got {value!r}")


def parse_per_stage(given: str | None, parse, option: str) -> tuple | None:
    """A per-stage option (``--ndepths``, ``--depth-ratios``) parsed by ``parse``; ``None`` when
    it was not given, so that the weights' card decides."""
    if given is None:
        return None
    values = parse(given, option)
    if not values:
        fail(f"{option}: no value given")
    return tuple(values)


#: ``etmvs depth`` and ``etmvs reconstruct``: the network and its depth hypotheses, by default the weights' card's.
BACKEND_OPT = typer.Option(
    "torch", "--backend",
    help="What runs the network: torch; onnxruntime or openvino (ET-MVSNet only: the weights exported to ONNX "
         "once, kept in ~/.cache/etmvs/graphs or $ETMVS_CACHE; the maps equal torch's within rounding; "
         "pip install 'etmvs[onnx]' / 'etmvs[openvino]'); auto: the fastest installed for the device (OpenVINO on "
         "the CPU, else torch). --weights may also name a graph made by etmvs export.")
ARCH_OPT = typer.Option(
    "auto", "--arch",
    help="The network the weights are for: auto (what the checkpoint holds), etmvsnet, casmvsnet (CasMVSNet, "
         "Gu et al. 2020, the authors' checkpoints load) or casmvsnet+et (CasMVSNet with the Epipolar Transformer).")
INPUT_SCALE_OPT = typer.Option(
    "auto", "--input-scale",
    help="How much each photo is enlarged before the network (always within --max-width and --max-height): "
         "auto (what the weights' card recommends; the bundled weights: in 2-view estimates, photos with a long "
         "side under 1,024 pixels to 1,024, at most twice; see docs/benchmarks.md), or a factor such as 2 or 0.5.")


def parse_input_scale(given: str) -> InputScale | None:
    """``--input-scale``: ``None`` for ``auto`` (the weights' card decides), else a fixed factor."""
    if given.strip().lower() == "auto":
        return None
    try:
        factor = float(given)
    except ValueError:
        raise InputError(f"--input-scale must be auto or a number, got {given!r}") from None
    if not 0.1 <= factor <= 4.0:
        raise InputError(f"--input-scale must be from 0.1 to 4, got {given}")
    return InputScale(factor)


NDEPTHS_OPT = typer.Option(
    None, "--ndepths",
    help="Depth hypotheses per cascade stage, coarsest first. Default: what the weights' card recommends "
         "(the bundled weights: 16,16,4,4), else the authors' DTU setting: 8,8,4,4 for ET-MVSNet, 48,32,8 for "
         "CasMVSNet (multiples of 8).")
DEPTH_RATIOS_OPT = typer.Option(
    None, "--depth-ratios",
    help="Half-width of each refined search range in hypothesis intervals of the stage before it; value i sets "
         "stage i+2's range (the authors' indexing, so the last value is unused). Default: the weights' card "
         "(the bundled weights: 0.75,0.5,0.5,0.5), else 0.5,0.5,0.5,0.5. For CasMVSNet: each stage's plane "
         "spacing in intervals of the range / 192, the first unused (the authors' 4,2,1).")


MESH_FAR_OPT = typer.Option(
    4.0, "--mesh-far", help="Remove mesh faces farther than this many median point spacings from every fused point: "
                            "the sky and background bubbles Poisson invents (0: keep them).")
MESH_MIN_PIECE_OPT = typer.Option(
    0.01, "--mesh-min-piece", help="Remove disconnected mesh pieces with fewer faces than this share of the largest "
                                   "piece (0: keep them).")


def progress_bar() -> Progress:
    """A rich progress bar on stderr with count, elapsed and remaining time."""
    return Progress(
        TextColumn("[bold blue]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


def parse_size(value: str | None, option: str) -> tuple[int, int] | None:
    """``"512x640"`` (height x width) -> ``(512, 640)``; ``None`` or ``""`` -> ``None``."""
    if value is None or not value.strip():
        return None
    parts = value.lower().replace(",", "x").split("x")
    try:
        height, width = (int(p) for p in parts)
    except ValueError:
        fail(f"{option}: expected HEIGHTxWIDTH such as 512x640, got {value!r}")
    if height < 1 or width < 1:
        fail(f"{option}: both sides must be positive, got {value!r}")
    return height, width
