"""A video instead of photos: the frames chosen from it for structure from motion.

A phone clip holds far more frames than structure from motion wants (30 per second, each almost
the same view as the last), many of them blurred by the camera's motion, and some stretches
where the camera stood still. The frames are chosen in two passes over the video:

1. **Measure** (one sequential decode): per frame, its *sharpness* (the variance of the Laplacian
   of the grey frame, scaled down to at most :data:`SHARPNESS_SIZE` pixels on its long side, so
   that the measure does not depend on the resolution and costs little on a 4K clip) and a small
   grey *thumbnail* (:data:`THUMBNAIL_WIDTH` pixels wide) for the near-duplicate test. Only these
   are kept, never the frames: a few kilobytes a frame.
2. **Choose** (:func:`choose_frames`, no decoding): the timeline is cut into as many equal
   windows as frames are wanted, and each window gives its sharpest frame, unless that frame is a
   near-duplicate of the frame chosen before it (the camera stood still); then the window's next
   sharpest frames are tried, and the window gives none if they are all duplicates.
3. **Write** (a second sequential decode up to the last chosen frame): the chosen frames at full
   resolution as JPEGs ``frame_00000.jpg``, ... numbered in time order, then ``frames.json``
   (:meth:`FrameSelection.to_json`), each file written atomically. Seeking
   (``CAP_PROP_POS_FRAMES``) is not used: with some codecs it lands on a nearby key frame instead.

Cost: the first pass decodes every frame, O(frames x pixels) (a 1080p clip of one minute decodes
in some seconds), plus O(frames x 640 x 360) for the measures; the second pass decodes again up
to the last chosen frame; the choice itself is O(frames x thumbnail). Memory: the thumbnails,
about 2-3 KB a frame (a 10-minute clip at 60 fps: under 100 MB).

Orientation: phone videos store their pixels landscape with a rotation in the container's
metadata. OpenCV's FFmpeg backend turns the frames upright when ``CAP_PROP_ORIENTATION_AUTO`` is
on; it is set on here, and the rotation the file asked for is recorded as
:attr:`FrameSelection.rotation_deg`. The JPEGs, ``width`` and ``height`` are the upright frames, so
the photo convention of :mod:`etmvs_cli.poses.images` (stored = upright) holds for them.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path, write_text_atomic

#: File suffixes taken for videos (compared in lower case).
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")
#: The fewest frames structure from motion can work with.
MIN_FRAMES = 3
#: The file beside the frames that lists them (:meth:`FrameSelection.to_json`).
FRAMES_JSON = "frames.json"
#: Frames per second of video chosen by default, and the bounds of that default count.
DEFAULT_FRAMES_PER_SECOND = 2.0
DEFAULT_FRAMES_MIN, DEFAULT_FRAMES_MAX = 30, 200
#: The long side (pixels) frames are scaled down to before their sharpness is measured.
SHARPNESS_SIZE = 640
#: The width (pixels) of the grey thumbnails the near-duplicate test compares.
THUMBNAIL_WIDTH = 64
#: A window's other frames stand in for its duplicate pick only when at least this sharp, as a
#: fraction of the window's sharpest frame: a blurred frame helps structure from motion less than
#: none at all.
MIN_RELATIVE_SHARPNESS = 0.5
#: The frame rate assumed where neither the container nor the frames' time stamps give one.
ASSUMED_FPS = 30.0

_FRAME_NAME = re.compile(r"^frame_\d{5}\.jpg$")


def is_video(path: str | Path) -> bool:
    """Whether ``path`` is a file with a video suffix (:data:`VIDEO_SUFFIXES`, any case)."""
    path = Path(path)
    return path.suffix.lower() in VIDEO_SUFFIXES and path.is_file()


def frame_name(rank: int) -> str:
    """The file name of the ``rank``-th chosen frame (0-based, in time order)."""
    return f"frame_{rank:05d}.jpg"


@dataclass
class FrameOptions:
    """How frames are chosen from a video.

    ``frames``: how many to choose (at most; near-duplicates are left out), or ``None`` for
    :func:`default_frame_count`. ``still_difference``: the mean absolute grey difference (0-255,
    between thumbnails :data:`THUMBNAIL_WIDTH` pixels wide) under which a frame counts as a
    near-duplicate of the frame chosen before it; 0 keeps every window's pick. Consecutive frames
    of a moving hand-held camera differ by tens of grey levels at this size, a re-encoded
    identical frame by well under one. ``jpeg_quality``: 1-100 for the written frames.
    """

    frames: int | None = None
    still_difference: float = 2.0
    jpeg_quality: int = 95

    def validate(self) -> None:
        if self.frames is not None:
            if isinstance(self.frames, bool) or not isinstance(self.frames, (int, np.integer)):
                raise InputError(f"--frames must be a whole number, got {self.frames!r}")
            if self.frames < MIN_FRAMES:
                raise InputError(
                    f"--frames must be at least {MIN_FRAMES} (structure from motion needs that many), "
                    f"got {self.frames}"
                )
        if not (isinstance(self.still_difference, (int, float)) and math.isfinite(self.still_difference)
                and self.still_difference >= 0):
            raise InputError(f"--still-difference must be a grey difference >= 0, got {self.still_difference!r}")
        if (isinstance(self.jpeg_quality, bool) or not isinstance(self.jpeg_quality, (int, np.integer))
                or not 1 <= self.jpeg_quality <= 100):
            raise InputError(f"--jpeg-quality must be a whole number from 1 to 100, got {self.jpeg_quality!r}")


def default_frame_count(duration_s: float, decoded: int) -> int:
    """How many frames to choose from a clip of ``duration_s`` seconds that decoded ``decoded``
    frames: :data:`DEFAULT_FRAMES_PER_SECOND` per second, within
    [:data:`DEFAULT_FRAMES_MIN`, :data:`DEFAULT_FRAMES_MAX`], and never more than ``decoded``."""
    wanted = round(DEFAULT_FRAMES_PER_SECOND * duration_s) if math.isfinite(duration_s) and duration_s > 0 else 0
    return max(0, min(int(decoded), max(DEFAULT_FRAMES_MIN, min(DEFAULT_FRAMES_MAX, wanted))))


@dataclass
class ChosenFrame:
    """One written frame: its file ``name``, its ``index`` among the decoded frames (0-based),
    its time stamp ``time_s`` in the video and its ``sharpness`` (variance of the Laplacian)."""

    name: str
    index: int
    time_s: float
    sharpness: float


@dataclass
class FrameSelection:
    """The frames chosen from ``video``: its frame rate ``fps``, the number of frames it
    ``decoded`` to, its ``duration_s``, the upright frame size ``width`` x ``height``, the chosen
    ``frames`` in time order, how many windows were ``still_skipped`` (their frames all
    near-duplicates of the frame before; ``len(frames) + still_skipped`` is the target count) and
    the ``rotation_deg`` the video's metadata asked for (0, 90, 180 or 270; 0 where unknown)."""

    video: Path
    fps: float
    decoded: int
    duration_s: float
    width: int
    height: int
    frames: list[ChosenFrame] = field(default_factory=list)
    still_skipped: int = 0
    rotation_deg: int = 0

    @property
    def names(self) -> list[str]:
        return [frame.name for frame in self.frames]

    def to_json(self) -> dict:
        """What ``frames.json`` holds (and the run's summary records)."""
        return {
            "video": str(self.video),
            "fps": round(self.fps, 6),
            "decoded": self.decoded,
            "duration_s": round(self.duration_s, 6),
            "width": self.width,
            "height": self.height,
            "rotation_deg": self.rotation_deg,
            "still_skipped": self.still_skipped,
            "frames": [
                {**asdict(frame), "time_s": round(frame.time_s, 6), "sharpness": round(frame.sharpness, 3)}
                for frame in self.frames
            ],
        }

    @classmethod
    def from_json(cls, data: dict) -> FrameSelection:
        """The selection :meth:`to_json` wrote."""
        frames = [ChosenFrame(str(f["name"]), int(f["index"]), float(f["time_s"]), float(f["sharpness"]))
                  for f in data["frames"]]
        return cls(Path(data["video"]), float(data["fps"]), int(data["decoded"]), float(data["duration_s"]),
                   int(data["width"]), int(data["height"]), frames, int(data.get("still_skipped", 0)),
                   int(data.get("rotation_deg", 0)))


def choose_frames(
    sharpness: np.ndarray,
    thumbnails: np.ndarray,
    target: int,
    still_difference: float,
    min_relative_sharpness: float = MIN_RELATIVE_SHARPNESS,
) -> tuple[list[int], int]:
    """The frames to keep: their indices (increasing) and how many windows gave none as still.

    ``sharpness``: (T,) per frame, higher is sharper. ``thumbnails``: (T, h, w) grey, any real
    dtype (the decoder keeps uint8; float32 works the same), compared as mean absolute
    differences. The timeline is cut into ``min(target, T)`` windows of (nearly) equal length;
    each gives its sharpest frame, unless that frame differs from the frame chosen before it by
    less than ``still_difference``: then the window's next sharpest frames are tried (those at
    least ``min_relative_sharpness`` times as sharp as its sharpest), and the window gives none
    (counted as still) when every one is a near-duplicate. Hence ``len(indices) + still`` equals
    the number of windows.
    """
    sharpness = np.asarray(sharpness, dtype=np.float64)
    thumbnails = np.asarray(thumbnails)
    count = sharpness.shape[0]
    if sharpness.ndim != 1 or thumbnails.ndim != 3 or thumbnails.shape[0] != count:
        raise ValueError(f"sharpness must be (T,) and thumbnails (T, h, w); got {sharpness.shape}, {thumbnails.shape}")
    if target < 1:
        raise ValueError(f"target must be at least 1, got {target}")
    windows = min(int(target), count)
    if windows == 0:
        return [], 0
    # integer edges: every window holds at least one frame since count >= windows
    edges = (np.arange(windows + 1) * count) // windows
    chosen: list[int] = []
    still = 0
    last: np.ndarray | None = None
    for start, stop in itertools.pairwise(edges):
        order = start + np.argsort(-sharpness[start:stop], kind="stable")
        floor = sharpness[order[0]] * min_relative_sharpness
        pick = None
        for index in order:
            if index != order[0] and sharpness[index] < floor:
                break
            candidate = thumbnails[index].astype(np.float32)
            if last is None or float(np.abs(candidate - last).mean()) >= still_difference:
                pick, last = int(index), candidate
                break
        if pick is None:
            still += 1
        else:
            chosen.append(pick)
    return chosen, still


@dataclass
class _Measures:
    """What the first pass keeps: per frame (T frames) ``sharpness`` (T,), grey ``thumbnails``
    (T, h, w) uint8 and ``times_ms`` (T,) from ``CAP_PROP_POS_MSEC``; the container's ``fps``
    (``nan`` where not given), the upright frame ``size`` (width, height) and ``rotation_deg``."""

    sharpness: np.ndarray
    thumbnails: np.ndarray
    times_ms: np.ndarray
    fps: float
    size: tuple[int, int]
    rotation_deg: int


def _open(video: Path) -> cv2.VideoCapture:
    """The video opened with frames turned upright; :class:`InputError` when OpenCV cannot open it."""
    backend = cv2.CAP_FFMPEG if cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG) else cv2.CAP_ANY
    capture = cv2.VideoCapture(str(video), backend)
    if not capture.isOpened():
        capture.release()
        raise InputError("cannot read video: OpenCV cannot open it (not a video file, or damaged)", video)
    # The FFmpeg backend takes this property only after opening (as an open() parameter it
    # refuses the whole file); it is on by default in OpenCV 4.5+, set anyway to be sure.
    capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return capture


def _grey(frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 2:
        return frame
    code = cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(frame, code)


def _rotation(capture: cv2.VideoCapture) -> int:
    value = capture.get(cv2.CAP_PROP_ORIENTATION_META)
    if not math.isfinite(value) or value < 0:  # -1: the backend does not know
        return 0
    return round(value) % 360


def _measure(video: Path, progress: Callable[[int, int | None], None] | None) -> _Measures:
    """The first pass (see the module doc)."""
    capture = _open(video)
    try:
        fps = capture.get(cv2.CAP_PROP_FPS)
        # some containers give their time base (90000) or nothing instead of the frame rate
        fps = fps if math.isfinite(fps) and 0 < fps < 1000 else math.nan
        estimate = capture.get(cv2.CAP_PROP_FRAME_COUNT)
        total = 2 * int(estimate) if math.isfinite(estimate) and estimate > 0 else None
        rotation = _rotation(capture)
        sharpness, thumbnails, times_ms = [], [], []
        size = scale = thumb_size = None
        while True:
            ok, frame = capture.read()
            if not ok or frame is None or frame.size == 0:
                break
            times_ms.append(capture.get(cv2.CAP_PROP_POS_MSEC))
            grey = _grey(frame)
            if size is None:
                height, width = grey.shape
                size = (width, height)
                scale = min(1.0, SHARPNESS_SIZE / max(width, height))
                thumb_size = (THUMBNAIL_WIDTH, max(1, round(THUMBNAIL_WIDTH * height / width)))
            if scale < 1.0:
                grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            sharpness.append(float(cv2.Laplacian(grey, cv2.CV_32F).var()))
            # a fixed thumbnail size, whatever the frame size (a stream may change it midway)
            thumbnails.append(cv2.resize(grey, thumb_size, interpolation=cv2.INTER_AREA))
            if progress is not None and len(sharpness) % 16 == 0:
                progress(len(sharpness), total)
    finally:
        capture.release()
    if not sharpness:
        raise InputError("cannot read video: it opens but decodes no frame (damaged, or a codec this OpenCV "
                         "build lacks)", video)
    return _Measures(np.asarray(sharpness), np.stack(thumbnails), np.asarray(times_ms, dtype=np.float64),
                     fps, size, rotation)


def _time_stamps(times_ms: np.ndarray, fps: float) -> tuple[np.ndarray, float]:
    """Per frame (T,) time stamps in seconds, and the frame rate: the decoder's time stamps when
    they are sane (finite, >= 0, increasing), else index / fps."""
    count = times_ms.shape[0]
    sane = bool(np.all(np.isfinite(times_ms)) and times_ms[0] >= 0 and np.all(np.diff(times_ms) > 0))
    if sane and count > 1 and not math.isfinite(fps):
        fps = (count - 1) / ((times_ms[-1] - times_ms[0]) / 1000.0)
    if not math.isfinite(fps):
        fps = ASSUMED_FPS
    if sane:
        return times_ms / 1000.0, fps
    return np.arange(count) / fps, fps


def _write(video: Path, out_dir: Path, chosen: list[int], quality: int, done: int,
           progress: Callable[[int, int | None], None] | None) -> None:
    """The second pass: decode up to the last chosen frame, writing the chosen ones as JPEGs
    ``frame_00000.jpg``, ... (removed again if the pass fails)."""
    wanted = {index: frame_name(rank) for rank, index in enumerate(chosen)}
    last = chosen[-1]
    total = done + last + 1
    written: list[Path] = []
    capture = _open(video)
    try:
        for index in range(last + 1):
            if index not in wanted:
                ok = capture.grab()  # decodes, but skips the conversion to BGR
            else:
                ok, frame = capture.read()
                ok = ok and frame is not None and frame.size > 0
            if not ok:
                raise InputError(f"cannot read video: frame {index} decoded in the first pass but not in the "
                                 "second (was the file changed meanwhile?)", video)
            if index in wanted:
                encoded, data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
                if not encoded:
                    raise InputError(f"cannot encode frame {index} as JPEG", video)
                target = out_dir / wanted[index]
                with atomic_path(target) as tmp:
                    tmp.write_bytes(data.tobytes())
                written.append(target)
            if progress is not None and (index + 1) % 16 == 0:
                progress(done + index + 1, total)
    except BaseException:
        for path in written:
            path.unlink(missing_ok=True)
        raise
    finally:
        capture.release()
    if progress is not None:
        progress(total, total)


def extract_frames(
    video: str | Path,
    out_dir: str | Path,
    options: FrameOptions | None = None,
    progress: Callable[[int, int | None], None] | None = None,
) -> FrameSelection:
    """Choose frames from ``video`` and write them to ``out_dir`` (see the module doc).

    Writes ``out_dir/frame_00000.jpg``, ... (name order = time order) and then
    ``out_dir/frames.json`` (:meth:`FrameSelection.to_json`); frames a former run left there
    under such names are removed, and ``frames.json`` is written last, so that its presence marks
    a complete set. Nothing is written until the choice has succeeded.

    ``progress(done, total)`` is called as frames decode, counting both passes (``total`` is
    ``None`` while the frame count is unknown, and exact from the second pass on).

    Raises :class:`InputError` for a missing file, one OpenCV cannot open or that decodes no
    frame, bad ``options``, and a video that gives fewer than :data:`MIN_FRAMES` usable frames.
    """
    video = Path(video)
    options = options or FrameOptions()
    options.validate()
    if not video.exists():
        raise InputError("no such file (give a video file or the folder that holds the photos)", video)
    if not video.is_file():
        raise InputError("not a video file", video)
    measures = _measure(video, progress)
    decoded = measures.sharpness.shape[0]
    times_s, fps = _time_stamps(measures.times_ms, measures.fps)
    duration_s = float(times_s[-1] - times_s[0] + 1.0 / fps)
    target = default_frame_count(duration_s, decoded) if options.frames is None else min(options.frames, decoded)
    chosen, still = choose_frames(measures.sharpness, measures.thumbnails, target, options.still_difference)
    if len(chosen) < MIN_FRAMES:
        skipped = f", {still} more left out as the camera stood still" if still else ""
        raise InputError(
            f"the video gives only {len(chosen)} usable frame(s) (of {decoded} decoded{skipped}); structure "
            f"from motion needs at least {MIN_FRAMES} frames that see the object from different places: film "
            "it while moving around it (10-60 seconds)",
            video,
        )
    width, height = measures.size
    selection = FrameSelection(
        video=video,
        fps=float(fps),
        decoded=decoded,
        duration_s=duration_s,
        width=width,
        height=height,
        frames=[ChosenFrame(frame_name(rank), index, float(times_s[index]), float(measures.sharpness[index]))
                for rank, index in enumerate(chosen)],
        still_skipped=still,
        rotation_deg=measures.rotation_deg,
    )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / FRAMES_JSON).unlink(missing_ok=True)  # the old list no longer describes the folder
    _write(video, out_dir, chosen, options.jpeg_quality, decoded, progress)
    keep = set(selection.names)
    for path in out_dir.iterdir():
        if _FRAME_NAME.match(path.name) and path.name not in keep and path.is_file():
            path.unlink()
    write_text_atomic(out_dir / FRAMES_JSON, json.dumps(selection.to_json(), indent=1) + "\n")
    return selection
