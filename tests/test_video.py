"""Tests of issue #11, depth from your own video: keyframe extraction (data.py video), its bad-input errors,
the depth video (train.py --predict FILE.mp4), training on folders and the one command (--data video)."""
import dataclasses
import os

import cv2
import numpy as np
import pytest
import torch

import data
import gasmono
import poses
import train

H, W = 64, 96  # tiny renders: a 16-frame room renders in ~1.5 s
FRAMES = 16
FPS = 10
BLURRED_FRAME = 6  # the frame of `video` replaced by a blurred copy
BLUR_KERNEL = (15, 15)  # a Gaussian blur that removes the texture's detail
MIN_KEPT = data.MIN_KEPT_FRAMES


def write_video(path, frames, fps=FPS):
    """RGB frames (F,H,W,3) -> an .mp4 written by cv2.VideoWriter, as a user's camera would."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frames.shape[2], frames.shape[1]))
    for rgb in frames:
        writer.write(np.ascontiguousarray(rgb[..., ::-1]))
    writer.release()
    return str(path)


def decoded(path):
    """Every frame of a video as OpenCV decodes it, RGB (F,H,W,3)."""
    return np.stack([rgb for _, _, rgb in data.VideoFrames(path)])


@pytest.fixture(scope="module")
def room():
    return data.render_sequence([0, 0], FRAMES, H, W)


@pytest.fixture(scope="module")
def video(room, tmp_path_factory):
    """A synthetic room rendered to an .mp4, one frame blurred."""
    frames = room.images.copy()
    frames[BLURRED_FRAME] = cv2.GaussianBlur(frames[BLURRED_FRAME], BLUR_KERNEL, 0)
    return write_video(tmp_path_factory.mktemp("video") / "room.mp4", frames)


def test_extraction_keeps_sharp_frames_and_records_their_source(video, tmp_path):
    keyframes, dest = data.extract_video(video, tmp_path, min_motion=0.0)
    assert keyframes.read == FRAMES and keyframes.skipped == {"blurred": 1}
    rows = data.read_frames_txt(dest / data.FRAMES_TXT)
    assert [index for _, index, _ in rows] == [i for i in range(FRAMES) if i != BLURRED_FRAME]
    np.testing.assert_allclose([t for _, _, t in rows], [i / FPS for _, i, _ in rows], atol=1e-6)
    source = decoded(video)
    for name, index, _ in rows:  # each jpg is the frame frames.txt names (up to JPEG loss)
        stored = data.read_image(dest / name).astype(float)
        errors = [np.abs(stored - frame).mean() for frame in source]
        assert int(np.argmin(errors)) == index and errors[index] < 3
    lines = data.read_split(tmp_path / "train_files.txt") + data.read_split(tmp_path / "val_files.txt")
    assert sorted(frame for _, frame, _ in lines) == list(range(1, len(rows) - 1))


def test_min_motion_and_every_thin_the_frames(video, tmp_path):
    motion = data.select_keyframes(data.VideoFrames(video), min_motion=6.0)
    every = data.select_keyframes(data.VideoFrames(video), every=3)
    assert MIN_KEPT <= len(motion.kept) < FRAMES - 1 and motion.skipped["too little motion"] > 0
    assert [index for index, _, _ in every.kept] == [0, 3, 7, 10, 13]  # 6 is blurred: 7 follows 3
    capped = data.select_keyframes(data.VideoFrames(video), min_motion=0.0, max_frames=4)
    assert [index for index, _, _ in capped.kept] == [0, 1, 2, 3]


def test_storage_size_defaults_to_the_video_and_follows_width(video):
    assert (data.VideoFrames(video).height, data.VideoFrames(video).width) == (H, W)
    half = data.VideoFrames(video, width=W // 2)
    assert (half.height, half.width) == (H // 2, W // 2)
    assert next(iter(half))[2].shape == (H // 2, W // 2, 3)


@pytest.mark.parametrize("case", ["not a video", "too short", "static"])
def test_bad_videos_give_one_line_errors_and_write_nothing(case, room, tmp_path, capsys):
    if case == "not a video":
        path = tmp_path / "notes.mp4"
        path.write_text("not a video\n")
        message = "is not a video"
    elif case == "too short":
        path = write_video(tmp_path / "short.mp4", room.images[:2])
        message = "of 2 frames"
    else:
        path = write_video(tmp_path / "static.mp4", np.repeat(room.images[:1], 8, axis=0))
        message = "static camera"
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        run_data_cli(["video", "--video", str(path), "--out", str(out)])
    assert message in str(exit_info.value) and str(path) in str(exit_info.value)
    assert "\n" not in str(exit_info.value)
    assert not out.exists() or not any(out.iterdir())


def run_data_cli(argv):
    """data.py's __main__: main() with its one-line error exit."""
    try:
        data.main(argv)
    except (FileNotFoundError, FileExistsError, ValueError) as error:
        raise SystemExit(f"data.py: error: {error}")


# ---------------------------------------------------------------------------
# Depth video: train.py --predict FILE.mp4

@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """An untrained ResNet-18 depth network (preset a) saved as a weights folder at the video's size."""
    folder = str(tmp_path_factory.mktemp("weights"))
    cfg = train.make_config(dict(preset="a", height=H, width=W, data_path=folder))
    nets = train.build_nets(cfg, train.PRESETS["a"], depth_only=True)
    gasmono.save_model_folder(folder, train.checkpoint_modules(nets), H, W)
    train.write_json(os.path.join(folder, "config.json"), dataclasses.asdict(cfg))
    return folder, cfg, nets["depth"].eval()


def test_depth_video_has_a_frame_and_a_png_per_input_frame(video, weights, tmp_path):
    folder, cfg, net = weights
    assert train.main(["--predict", video, "--load_weights_folder", folder, "--out", str(tmp_path)]) == 0
    out = decoded(str(tmp_path / "room_depth.mp4"))
    source = decoded(video)
    assert out.shape == (FRAMES, H, 2 * W, 3)
    assert np.abs(out[:, :, :W].astype(float) - source).mean() < 5  # left: the colour frames (mp4 loss)
    pngs = sorted(os.listdir(tmp_path / "room_depth"))
    assert pngs == [f"{i:06d}.png" for i in range(FRAMES)]
    rgb = torch.from_numpy(source[3]).permute(2, 0, 1)[None].float() / 255  # (1,3,H,W): already the net's size
    with torch.no_grad():
        depth = gasmono.disp_to_depth(net(rgb)[0], cfg.min_depth, cfg.max_depth)[1][0, 0].numpy()  # (H,W)
    png = cv2.imread(str(tmp_path / "room_depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(png / 1000.0, depth, atol=1e-3)
