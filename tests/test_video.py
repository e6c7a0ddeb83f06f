import av
import numpy as np
import pytest

from embodiedgpt.processing.video import decode_video, keyframe_indices, read_image, read_video


def write_mp4(path, frames):
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_keyframe_indices_are_segment_centres():
    assert keyframe_indices(16, 8) == [1, 3, 5, 7, 9, 11, 13, 15]
    assert keyframe_indices(3, 8) == [0, 0, 0, 1, 1, 2, 2, 2]
    with pytest.raises(ValueError, match="no frames"):
        keyframe_indices(0)


def test_read_video_decodes_mp4_keyframes(tmp_path):
    frames = np.stack([np.full((32, 32, 3), 8 * t, np.uint8) for t in range(24)])
    write_mp4(tmp_path / "clip.mp4", frames)
    clip = read_video(tmp_path / "clip.mp4", 8)
    assert clip.shape == (8, 32, 32, 3) and clip.dtype == np.uint8
    brightness = clip.reshape(8, -1).mean(axis=1)
    expected = [8 * i for i in keyframe_indices(24, 8)]
    np.testing.assert_allclose(brightness, expected, atol=6)


def test_decode_video_stops_at_its_limit(tmp_path):
    frames = np.stack([np.full((32, 32, 3), 8 * t, np.uint8) for t in range(24)])
    write_mp4(tmp_path / "clip.mp4", frames)
    whole, first = decode_video(tmp_path / "clip.mp4"), decode_video(tmp_path / "clip.mp4", limit=5)
    assert whole.shape == (24, 32, 32, 3) and first.shape == (5, 32, 32, 3)
    np.testing.assert_array_equal(first, whole[:5])
    assert len(decode_video(tmp_path / "clip.mp4", limit=100)) == 24


def test_read_released_npy_clip_layout(tmp_path):
    clip = np.random.default_rng(0).integers(0, 256, (8, 3, 16, 16), dtype=np.uint8)
    np.save(tmp_path / "EGO_1.npy", clip)
    frames = read_video(tmp_path / "EGO_1.npy")
    np.testing.assert_array_equal(frames, clip.transpose(0, 2, 3, 1))


def test_bad_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="video not found"):
        read_video(tmp_path / "missing.mp4")
    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    with pytest.raises(ValueError, match="cannot decode video"):
        read_video(tmp_path / "broken.mp4")
    np.save(tmp_path / "flat.npy", np.zeros((8, 16)))
    with pytest.raises(ValueError, match="expected \\(T, 3, H, W\\)"):
        read_video(tmp_path / "flat.npy")
    (tmp_path / "bad.png").write_bytes(b"png?")
    with pytest.raises(ValueError, match="cannot read image"):
        read_image(tmp_path / "bad.png")
