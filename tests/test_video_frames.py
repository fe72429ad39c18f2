"""Frames chosen from a video (``etmvs_cli.poses.video``): real clips written with OpenCV from the
TUM fr1/plant frames (19 hand-held 640x480 frames at 10 per second), decoded by OpenCV again."""

from __future__ import annotations

import itertools
import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import SHARED

from etmvs_cli.errors import InputError
from etmvs_cli.poses.video import (
    FRAMES_JSON,
    MIN_FRAMES,
    FrameOptions,
    FrameSelection,
    choose_frames,
    default_frame_count,
    extract_frames,
    is_video,
)

TUM_RGB = SHARED / "data" / "tum_fr1_plant" / "rgb"
#: (fourcc, container) pairs tried in turn for the test clips: mp4v in .mp4 first, the pair a
#: phone clip is closest to (inter-frame coded, in an MP4 container), then intra-only MJPG in .avi.
CODECS = (("mp4v", ".mp4"), ("MJPG", ".avi"))
#: Mean absolute difference (0-255) a frame may change by through the codec and the JPEG.
CODEC_LOSS = 10.0


@pytest.fixture(scope="module")
def tum_frames() -> list[np.ndarray]:
    """The 19 TUM frames, (480, 640, 3) uint8 BGR each, in time order."""
    if not TUM_RGB.is_dir():
        pytest.skip("../shared/data/tum_fr1_plant is absent")
    frames = [cv2.imread(str(path)) for path in sorted(TUM_RGB.glob("*.png"))]
    assert len(frames) == 19 and all(f is not None and f.shape == (480, 640, 3) for f in frames)
    return frames


def _write_clip(path: Path, fourcc: str, frames: list[np.ndarray], fps: float = 10.0) -> bool:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    if not writer.isOpened():
        return False
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path.is_file() and path.stat().st_size > 0


def _read_clip(path: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def _difference(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float32) - b.astype(np.float32)).mean())


@pytest.fixture(scope="module")
def codec(tum_frames, tmp_path_factory) -> tuple[str, str]:
    """The first of :data:`CODECS` whose clips this OpenCV build writes and reads back intact."""
    folder = tmp_path_factory.mktemp("codec")
    tried = []
    for fourcc, suffix in CODECS:
        path = folder / f"probe_{fourcc}{suffix}"
        if not _write_clip(path, fourcc, tum_frames[:4]):
            tried.append(f"{fourcc}{suffix}: the writer does not open")
            continue
        back = _read_clip(path)
        if len(back) == 4 and all(_difference(a, b) < CODEC_LOSS for a, b in zip(back, tum_frames[:4], strict=True)):
            return fourcc, suffix
        tried.append(f"{fourcc}{suffix}: {len(back)} of 4 frames read back")
    pytest.fail("no video codec round-trips in this OpenCV build: " + "; ".join(tried))


@pytest.fixture
def make_clip(codec, tmp_path):
    def make(name: str, frames: list[np.ndarray], fps: float = 10.0) -> Path:
        path = tmp_path / f"{name}{codec[1]}"
        assert _write_clip(path, codec[0], frames, fps), f"cannot write {path}"
        return path

    return make


@pytest.fixture(scope="module")
def moving_clip(codec, tum_frames, tmp_path_factory) -> Path:
    """The 19 TUM frames as a 10 fps clip."""
    path = tmp_path_factory.mktemp("moving") / f"plant{codec[1]}"
    assert _write_clip(path, codec[0], tum_frames)
    return path


def _jpegs(folder: Path) -> list[Path]:
    return sorted(folder.glob("frame_*.jpg"))


def test_every_frame_of_a_moving_clip_is_chosen(moving_clip, tum_frames, tmp_path):
    out = tmp_path / "frames"
    calls = []
    selection = extract_frames(moving_clip, out, progress=lambda done, total: calls.append((done, total)))

    assert (selection.decoded, selection.width, selection.height, selection.rotation_deg) == (19, 640, 480, 0)
    assert selection.fps == pytest.approx(10.0)
    assert selection.duration_s == pytest.approx(1.9, abs=0.05)
    # consecutive frames of this hand-held clip differ by tens of grey levels: none is a duplicate
    assert [f.index for f in selection.frames] == list(range(19))
    assert selection.still_skipped == 0
    assert calls and calls[-1][0] == calls[-1][1]

    listed = json.loads((out / FRAMES_JSON).read_text())
    assert listed == selection.to_json()
    assert FrameSelection.from_json(listed).to_json() == listed
    times = np.array([f["time_s"] for f in listed["frames"]])
    assert times[0] == pytest.approx(0.0, abs=1e-6)
    assert np.all(np.abs(np.diff(times) - 0.1) < 0.005)

    names = [f["name"] for f in listed["frames"]]
    assert [p.name for p in _jpegs(out)] == names == sorted(names)
    assert sorted(p.name for p in out.iterdir()) == sorted([*names, FRAMES_JSON])
    for rank, path in enumerate(_jpegs(out)):
        image = cv2.imread(str(path))
        assert image.shape == (480, 640, 3)
        own = _difference(image, tum_frames[rank])
        assert own < CODEC_LOSS, f"{path.name} differs from its source frame by {own:.1f}"
        # and it is that frame, not a neighbour
        for other in (rank - 1, rank + 1):
            if 0 <= other < 19:
                assert own < _difference(image, tum_frames[other]) - 5


def test_a_still_camera_gives_no_repeats(make_clip, tum_frames, tmp_path):
    clip = make_clip("still", [frame for frame in tum_frames for _ in range(5)])
    selection = extract_frames(clip, tmp_path / "frames")

    target = default_frame_count(selection.duration_s, 95)
    assert selection.decoded == 95 and target == 30
    assert len(selection.frames) + selection.still_skipped == target
    assert selection.still_skipped > 0
    sources = [f.index // 5 for f in selection.frames]
    assert len(set(sources)) == len(sources), f"a TUM frame was chosen twice: {sources}"
    assert 17 <= len(sources) <= 19
    thumbs = [cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (64, 48), interpolation=cv2.INTER_AREA)
              for p in _jpegs(tmp_path / "frames")]
    assert min(_difference(a, b) for a, b in itertools.pairwise(thumbs)) > FrameOptions().still_difference

    # without the duplicate test, every window gives its frame, repeats included
    kept = extract_frames(clip, tmp_path / "all", FrameOptions(still_difference=0.0))
    assert len(kept.frames) == target and kept.still_skipped == 0
    assert len({f.index // 5 for f in kept.frames}) < target


def test_the_sharp_frames_are_chosen_over_blurred_ones(make_clip, tum_frames, tmp_path):
    frames = []
    for frame in tum_frames:
        frames += [frame, cv2.GaussianBlur(frame, (0, 0), 4)]
    clip = make_clip("blur", frames)
    selection = extract_frames(clip, tmp_path / "frames", FrameOptions(frames=19))

    indices = [f.index for f in selection.frames]
    assert indices == list(range(0, 38, 2)), f"blurred frames chosen: {[i for i in indices if i % 2]}"
    for path, source in zip(_jpegs(tmp_path / "frames"), tum_frames, strict=True):
        assert _difference(cv2.imread(str(path)), source) < CODEC_LOSS


def test_a_target_count_spreads_over_the_clip(moving_clip, tmp_path):
    out = tmp_path / "frames"
    extract_frames(moving_clip, out)
    assert len(_jpegs(out)) == 19
    # a second run into the same folder leaves none of the first run's frames behind
    selection = extract_frames(moving_clip, out, FrameOptions(frames=5))

    assert len(selection.frames) == 5 and len(_jpegs(out)) == 5
    assert len(json.loads((out / FRAMES_JSON).read_text())["frames"]) == 5
    edges = [k * 19 // 5 for k in range(6)]  # the windows [0, 3), [3, 7), [7, 11), [11, 15), [15, 19)
    windows = [int(np.searchsorted(edges, f.index, side="right")) - 1 for f in selection.frames]
    assert windows == [0, 1, 2, 3, 4]
    times = [f.time_s for f in selection.frames]
    assert times == sorted(times)
    assert times[-1] - times[0] >= 0.6 * selection.duration_s


def test_rotation_metadata_turns_the_frames_upright(codec, tum_frames, tmp_path):
    if codec[1] != ".mp4":
        pytest.skip("the rotation is written into an MP4 track header")
    clip = tmp_path / "portrait.mp4"
    assert _write_clip(clip, codec[0], tum_frames[:6])
    data = bytearray(clip.read_bytes())
    at = data.find(b"tkhd")
    assert at > 0
    # tkhd: version/flags, then times and ids (5 x 4 bytes in version 0, 8-byte times in version 1),
    # 8 reserved, layer, group, volume, 2 reserved; then the 3x3 display matrix (16.16 and 2.30)
    matrix = at + 4 + 4 + (20 if data[at + 4] == 0 else 32) + 8 + 8
    assert struct.unpack(">9i", data[matrix:matrix + 36]) == (0x10000, 0, 0, 0, 0x10000, 0, 0, 0, 0x40000000)
    data[matrix:matrix + 36] = struct.pack(">9i", 0, 0x10000, 0, -0x10000, 0, 0, 0, 0, 0x40000000)
    clip.write_bytes(bytes(data))

    selection = extract_frames(clip, tmp_path / "frames")
    assert (selection.rotation_deg, selection.width, selection.height) == (90, 480, 640)
    image = cv2.imread(str(_jpegs(tmp_path / "frames")[0]))
    assert image.shape == (640, 480, 3)
    assert _difference(image, cv2.rotate(tum_frames[selection.frames[0].index], cv2.ROTATE_90_CLOCKWISE)) < CODEC_LOSS


def _distinct_thumbnails(count: int) -> np.ndarray:
    """(count, 6, 8) float32 thumbnails each a flat grey 20 levels from the next."""
    return np.repeat(np.arange(count, dtype=np.float32)[:, None, None] * 20.0, 48, axis=1).reshape(count, 6, 8)


def test_choose_frames_takes_the_sharpest_frame_of_each_window():
    rng = np.random.default_rng(0)
    sharpness = rng.uniform(1, 100, 12)
    chosen, still = choose_frames(sharpness, _distinct_thumbnails(12), 3, 2.0)
    assert chosen == [int(np.argmax(sharpness[i:i + 4])) + i for i in (0, 4, 8)]
    assert still == 0
    # windows of unequal length still cover every frame once: 10 frames in 4 windows
    chosen, _ = choose_frames(np.arange(10.0), _distinct_thumbnails(10), 4, 2.0)
    assert chosen == [1, 4, 6, 9]


def test_choose_frames_skips_near_duplicates():
    thumbs = _distinct_thumbnails(4)
    thumbs[2] = thumbs[0] + 0.5  # frame 2 repeats frame 0
    # the sharpest of window [2, 3] repeats the frame chosen before: its next sharpest stands in
    assert choose_frames(np.array([10.0, 1, 10, 9]), thumbs, 2, 2.0) == ([0, 3], 0)
    # unless that one is much blurrier: then the window gives none
    assert choose_frames(np.array([10.0, 1, 10, 4]), thumbs, 2, 2.0) == ([0], 1)
    # a still stretch: windows [2, 3] and [4, 5] all repeat frame 0
    thumbs = _distinct_thumbnails(8)
    thumbs[1:6] = thumbs[0]
    chosen, still = choose_frames(np.ones(8), thumbs, 4, 2.0)
    assert (chosen, still) == ([0, 6], 2)
    # a zero threshold keeps every pick
    assert choose_frames(np.ones(8), thumbs, 4, 0.0) == ([0, 2, 4, 6], 0)


def test_choose_frames_with_more_windows_than_frames():
    assert choose_frames(np.ones(5), _distinct_thumbnails(5).astype(np.uint8), 50, 2.0) == ([0, 1, 2, 3, 4], 0)
    assert choose_frames(np.zeros(0), np.zeros((0, 6, 8), np.float32), 10, 2.0) == ([], 0)
    with pytest.raises(ValueError):
        choose_frames(np.ones(5), _distinct_thumbnails(4), 3, 2.0)
    with pytest.raises(ValueError):
        choose_frames(np.ones(5), _distinct_thumbnails(5), 0, 2.0)


def test_default_frame_count():
    assert default_frame_count(1.9, 19) == 19
    assert default_frame_count(60.0, 1800) == 120
    assert default_frame_count(5.0, 150) == 30
    assert default_frame_count(600.0, 18000) == 200
    assert default_frame_count(float("nan"), 100) == 30


def test_options_and_suffixes(tmp_path):
    FrameOptions().validate()
    FrameOptions(frames=MIN_FRAMES, still_difference=0.0, jpeg_quality=100).validate()
    for bad in (FrameOptions(frames=2), FrameOptions(frames=True), FrameOptions(still_difference=-1.0),
                FrameOptions(still_difference=float("nan")), FrameOptions(jpeg_quality=0)):
        with pytest.raises(InputError):
            bad.validate()
    (tmp_path / "clip.MOV").write_bytes(b"")
    (tmp_path / "notes.txt").write_bytes(b"")
    (tmp_path / "folder.mp4").mkdir()
    assert is_video(tmp_path / "clip.MOV")
    assert not is_video(tmp_path / "notes.txt")
    assert not is_video(tmp_path / "folder.mp4")
    assert not is_video(tmp_path / "missing.mp4")


def test_unreadable_videos_are_input_errors(make_clip, tum_frames, tmp_path):
    out = tmp_path / "frames"
    out.mkdir()
    text = tmp_path / "notes.mp4"
    text.write_text("not a video at all\n" * 100)
    with pytest.raises(InputError, match="cannot read video") as error:
        extract_frames(text, out)
    assert error.value.path == str(text)

    with pytest.raises(InputError, match="no such file") as error:
        extract_frames(tmp_path / "missing.mp4", out)
    assert error.value.path == str(tmp_path / "missing.mp4")

    short = make_clip("short", tum_frames[:2])
    with pytest.raises(InputError, match=f"only 2 usable frame.*at least {MIN_FRAMES}") as error:
        extract_frames(short, out)
    assert error.value.path == str(short)
    # three identical frames: one usable frame
    still = make_clip("still3", [tum_frames[0]] * 3)
    with pytest.raises(InputError, match="only 1 usable frame"):
        extract_frames(still, tmp_path / "never")
    assert list(out.iterdir()) == [] and not (tmp_path / "never").exists()
