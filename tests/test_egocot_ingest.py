"""EgoCOT ingest, first cleaning, clip pairing and keyframes, on narration files and videos the tests make."""

from __future__ import annotations

import json

import numpy as np
import pytest

from embodiedgpt.egocot.cleaning import clean, drop_reason
from embodiedgpt.egocot.clips import mean_gaps, pair_clips
from embodiedgpt.egocot.keyframes import extract_keyframes, find_video, keyframe_times
from embodiedgpt.egocot.narrations import Narration, NarrationFormatError, load_narrations, normalise_caption
from embodiedgpt.processing.video import VideoWriter

EGO4D = {
    "vid_a": {
        "narration_pass_1": {
            "narrations": [
                {"timestamp_sec": 4.0, "narration_text": "#C C picks up a cup from the table"},
                {"timestamp_sec": 1.0, "narration_text": "#C C opens the drawer "},
                {"timestamp_sec": 7.0, "narration_text": "#C C walks around the kitchen"},
                {"timestamp_sec": 10.0, "narration_text": "#C C cuts the #unsure with a knife"},
            ]
        },
        "narration_pass_2": {"narrations": [{"timestamp_sec": 2.0, "narration_text": ""}]},
    },
    "vid_b": {"narration_pass_1": {"narrations": [{"timestamp_sec": 3.0, "narration_text": "#C C stirs"}]}},
}


def write_ego4d(tmp_path, data=EGO4D):
    path = tmp_path / "narration.json"
    path.write_text(json.dumps(data))
    return path


def test_ego4d_narrations_sorted_per_video_and_pass(tmp_path):
    narrations = load_narrations(write_ego4d(tmp_path))
    assert [(n.video_uid, n.source, n.timestamp) for n in narrations] == [
        ("vid_a", "narration_pass_1", 1.0),
        ("vid_a", "narration_pass_1", 4.0),
        ("vid_a", "narration_pass_1", 7.0),
        ("vid_a", "narration_pass_1", 10.0),
        ("vid_a", "narration_pass_2", 2.0),
        ("vid_b", "narration_pass_1", 3.0),
    ]
    assert narrations[0].caption == "C opens the drawer" and narrations[0].key == "vid_a:narration_pass_1:0"
    assert narrations[3].unsure and not narrations[0].unsure


def test_egoclip_csv(tmp_path):
    path = tmp_path / "egoclip.csv"
    path.write_text(
        "video_uid\tvideo_dur\tnarration_source\tnarration_ind\tnarration_time\tclip_text\n"
        "v1\t20.0\tnarration_pass_1\t1\t5.5\t#C C lifts the lid\n"
        "v1\t20.0\tnarration_pass_1\t0\t2.5\t#C C opens the pot\n"
    )
    narrations = load_narrations(path)
    assert [n.caption for n in narrations] == ["C opens the pot", "C lifts the lid"]
    assert narrations[0].video_duration == 20.0


def test_malformed_narration_files_are_named(tmp_path):
    bad = tmp_path / "narration.json"
    bad.write_text("{not json")
    with pytest.raises(NarrationFormatError, match="not JSON"):
        load_narrations(bad)
    with pytest.raises(NarrationFormatError, match=r"vid_a.*bad narration"):
        load_narrations(write_ego4d(tmp_path, {"vid_a": {"narration_pass_1": {"narrations": [{"x": 1}]}}}))
    with pytest.raises(FileNotFoundError, match="narration file not found"):
        load_narrations(tmp_path / "missing.json")


@pytest.mark.parametrize(
    ("raw", "expected"),
    [("#C C opens a drawer", "C opens a drawer"), ("#c  C  cuts   bread.", "C cuts bread"), ("#O X waves", "X waves")],
)
def test_normalise_caption(raw, expected):
    assert normalise_caption(raw) == expected


def test_first_cleaning_reasons_and_report(tmp_path):
    narrations = load_narrations(write_ego4d(tmp_path))
    kept, dropped, report = clean(narrations)
    assert [n.caption for n in kept] == ["C opens the drawer", "C picks up a cup from the table"]
    assert sorted(reason for _, reason in dropped) == ["missing", "no_interaction", "unsure", "very_short"]
    assert report.total == 6 and report.kept == 2
    assert report.percentages()["missing"] == pytest.approx(100 / 6)
    custom = Narration("v", 0, 0.0, "#C C opens the fridge")
    assert drop_reason(custom) is None and drop_reason(custom, phrases=["opens the fridge"]) == "no_interaction"


def test_clip_windows_match_the_formula():
    narrations = [Narration("v1", i, t, "#C C x y") for i, t in enumerate([0.0, 2.0, 6.0])] + [
        Narration("v2", 0, 1.0, "#C C x y"),
        Narration("v2", 1, 9.0, "#C C x y"),
        Narration("v3", 0, 5.0, "#C C x y", video_duration=5.2),
    ]
    gaps = mean_gaps(narrations)
    assert gaps == {("v1", "narration_pass_1"): 3.0, ("v2", "narration_pass_1"): 8.0}
    clips, alpha = pair_clips(narrations)
    assert alpha == pytest.approx(5.5)  # mean of 3 and 8; v3 has a single narration
    half_v1 = 3.0 / (2 * 5.5)
    assert clips[1].start == pytest.approx(2.0 - half_v1) and clips[1].end == pytest.approx(2.0 + half_v1)
    assert clips[0].start == 0.0  # clipped at the start of the video
    assert clips[5].end == pytest.approx(5.2) and clips[5].start == pytest.approx(5.0 - 0.5)  # b = a for v3
    fixed, used = pair_clips(narrations, alpha=4.9)
    assert used == 4.9 and fixed[3].end == pytest.approx(1.0 + 8.0 / 9.8)
    with pytest.raises(ValueError, match="alpha cannot be computed"):
        pair_clips([Narration("v", 0, 1.0, "x")])


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """10 fps, 10 s; frame k has brightness 2k, so a frame's time can be read off its pixels."""
    folder = tmp_path_factory.mktemp("videos")
    with VideoWriter(folder / "vid_a.mp4", 10, (32, 48)) as writer:
        for k in range(100):
            writer.write(np.full((32, 48, 3), 2 * k, np.uint8))
    return folder


def test_keyframes_are_the_frames_shown_at_the_keyframe_times(video):
    frames = extract_keyframes(find_video(video, "vid_a"), 3.0, 4.6, size=16)
    assert frames.shape == (8, 3, 16, 16) and frames.dtype == np.uint8
    expected = [2 * np.floor(10 * t + 1e-6) for t in keyframe_times(3.0, 4.6)]
    np.testing.assert_allclose(frames.reshape(8, -1).mean(axis=1), expected, atol=2)


def test_keyframes_past_the_end_repeat_the_last_frame(video):
    frames = extract_keyframes(video / "vid_a.mp4", 9.5, 12.0, size=8)
    assert frames.reshape(8, -1).mean(axis=1)[-1] == pytest.approx(198, abs=2)


def test_missing_and_corrupt_videos(video, tmp_path):
    with pytest.raises(FileNotFoundError, match="no video for vid_z"):
        find_video(video, "vid_z")
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="cannot decode"):
        extract_keyframes(broken, 0.0, 1.0)
    with pytest.raises(ValueError, match="end before start"):
        keyframe_times(2.0, 1.0)
