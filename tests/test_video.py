"""Frames on the autopilot clock: video + frames.csv, image folders, rate selection, damage."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion.errors import InputError
from fusion.types import CameraFrame
from logs.video import (
    ImageFolderSource,
    UnreadableFrame,
    VideoFileSource,
    open_frame_source,
    read_frame_times,
    select_by_rate,
)

W, H = 64, 48


def _image(k: int) -> np.ndarray:
    """Frame ``k``: grey level 20 k (identifiable after JPEG compression) with a white square."""
    img = np.full((H, W, 3), 20 * k, np.uint8)
    img[10:20, 10:20] = 255
    return img


def _level(img: np.ndarray) -> int:
    """Recover ``k`` from a decoded frame's background level."""
    return int(round(float(np.median(img[30:, 30:])) / 20.0))


def _video(path: Path, n: int = 10, corrupt: int | None = None) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10, (W, H))
    for k in range(n):
        writer.write(_image(k))
    writer.release()
    if corrupt is not None:  # wipe one frame's JPEG data (keep the container intact)
        data = bytearray(path.read_bytes())
        soi = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
        data[soi[corrupt]:soi[corrupt + 1] - 8] = bytes(soi[corrupt + 1] - 8 - soi[corrupt])
        path.write_bytes(bytes(data))
    return path


def _times(path: Path, rows: list[tuple[int, float]], header: str = "frame_index,t_s") -> Path:
    path.write_text(header + "\n" + "".join(f"{i},{t}\n" for i, t in rows))
    return path


def test_video_frames_carry_autopilot_time_and_their_own_pixels(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.avi")
    times = _times(tmp_path / "frames.csv", [(k, 100.0 + 0.1 * k) for k in range(10)])
    src = VideoFileSource(video, times, video_offset_s=2.5, expected_size=(W, H))
    frames = list(src.frames())
    assert [f.frame_index for f in frames] == list(range(10))
    # t_autopilot = t_camera - offset (camera clock minus autopilot clock)
    np.testing.assert_allclose([f.t_s for f in frames], [97.5 + 0.1 * k for k in range(10)])
    assert [_level(f.image) for f in frames] == list(range(10))
    r = src.report
    assert (r.timed, r.selected, r.delivered, r.unreadable, r.missing, r.untimed) == (
        10, 10, 10, 0, 0, 0)
    assert r.warnings == ()


def test_rate_selection_keeps_first_frame_of_each_bin_and_skips_without_decoding(
        tmp_path: Path) -> None:
    video = _video(tmp_path / "v.avi")
    times = _times(tmp_path / "frames.csv", [(k, 0.1 * k) for k in range(10)])
    frames = list(VideoFileSource(video, times).frames(rate_hz=5.0))
    assert [f.frame_index for f in frames] == [0, 2, 4, 6, 8]
    assert [_level(f.image) for f in frames] == [0, 2, 4, 6, 8]
    t = np.arange(30) / 30.0
    assert select_by_rate(t, 5.0).sum() == 5
    assert select_by_rate(t, 0.0).all()
    assert select_by_rate(np.arange(5) * 0.5, 5.0).all()  # slower video than the rate: keep all


def test_corrupt_frame_is_counted_and_reported_never_a_crash(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.avi", corrupt=4)
    times = _times(tmp_path / "frames.csv", [(k, 0.1 * k) for k in range(10)])
    src = VideoFileSource(video, times)
    out = list(src.frames(include_unreadable=True))
    bad = [f for f in out if isinstance(f, UnreadableFrame)]
    good = [f for f in out if isinstance(f, CameraFrame)]
    assert [b.frame_index for b in bad] == [4]
    assert bad[0].t_s == pytest.approx(0.4)
    assert [f.frame_index for f in good] == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    assert [_level(f.image) for f in good] == [0, 1, 2, 3, 5, 6, 7, 8, 9]  # no index slip
    assert src.report.unreadable == 1 and "unreadable" in src.report.warnings[0]
    assert len(list(src.frames())) == 9  # without placeholders


def test_rows_past_the_end_are_missing_and_frames_without_rows_untimed(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.avi", n=6)
    times = _times(tmp_path / "frames.csv", [(1, 1.0), (3, 3.0), (7, 7.0), (8, 8.0)])
    src = VideoFileSource(video, times)
    assert [f.frame_index for f in src.frames()] == [1, 3]
    r = src.report
    assert (r.delivered, r.missing, r.untimed, r.unreadable) == (2, 2, 4, 0)
    assert any("past the end" in w for w in r.warnings)


def test_wrong_frame_size_counts_as_unreadable(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.avi", n=3)
    times = _times(tmp_path / "frames.csv", [(k, float(k)) for k in range(3)])
    out = list(VideoFileSource(video, times, expected_size=(640, 480)).frames(
        include_unreadable=True))
    assert all(isinstance(f, UnreadableFrame) and f.detail.startswith("size 64x48") for f in out)


def test_image_folder_with_index_and_file_tables_and_a_broken_image(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(5):
        cv2.imwrite(str(folder / f"img_{k:03d}.png"), _image(k))
    (folder / "img_002.png").write_bytes(b"\x89PNG not really")
    _times(folder / "frames.csv", [(k, 10.0 + k) for k in range(5)])
    src = open_frame_source(folder, video_offset_s=-1.0)
    assert isinstance(src, ImageFolderSource)
    out = list(src.frames(include_unreadable=True))
    assert [(type(f).__name__, f.frame_index) for f in out] == [
        ("CameraFrame", 0), ("CameraFrame", 1), ("UnreadableFrame", 2), ("CameraFrame", 3),
        ("CameraFrame", 4)]
    assert out[0].t_s == pytest.approx(11.0)  # t_camera - (-1)
    assert src.report.unreadable == 1
    table = tmp_path / "by_name.csv"
    table.write_text("file,t_s\nimg_001.png,5.0\nimg_004.png,6.5\n")
    frames = list(ImageFolderSource(folder, table).frames())
    assert [(f.frame_index, f.t_s, _level(f.image)) for f in frames] == [(1, 5.0, 1), (4, 6.5, 4)]
    assert ImageFolderSource(folder, table).report.timed == 2


@pytest.mark.parametrize(("text", "message"), [
    ("index,time\n0,1.0\n", "header"),
    ("frame_index,t_s\n0,1.0\n1,0.5\n", ":3: time 0.5 s is not after"),
    ("frame_index,t_s\n0,1.0\n0,2.0\n", ":3: frame_index 0 is not increasing"),
    ("frame_index,t_s\n0,nan\n", "not finite"),
    ("frame_index,t_s\n0,abc\n", "malformed"),
    ("frame_index,t_s\n", "no frame times"),
])
def test_bad_frame_times_give_one_line_errors_naming_file_and_line(
        tmp_path: Path, text: str, message: str) -> None:
    p = tmp_path / "frames.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        read_frame_times(p)
    assert "\n" not in str(info.value) and str(p) in str(info.value)


def test_unusable_video_inputs_are_clear_errors(tmp_path: Path) -> None:
    times = _times(tmp_path / "frames.csv", [(0, 0.0)])
    with pytest.raises(InputError, match="video file not found"):
        VideoFileSource(tmp_path / "none.mp4", times)
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"\x00" * 1000)
    with pytest.raises(InputError, match="cannot open"):
        VideoFileSource(garbage, times)
    with pytest.raises(InputError, match="needs its frame times"):
        open_frame_source(_video(tmp_path / "v.avi", n=2))
    with pytest.raises(InputError, match="--video-offset"):
        VideoFileSource(tmp_path / "v.avi", times, video_offset_s=float("nan"))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no images"):
        ImageFolderSource(empty)
