"""Depth from your own video: keyframe extraction (data.py video), its bad-input errors (also for the run's batch),
the depth video (train.py --predict FILE.mp4), training on folders, the one command (--data video) and
fine-tuning a weights folder with it."""
import dataclasses
import os
import warnings

import cv2
import numpy as np
import pytest
import torch

import data
import gasmono
import mp4
import poses
import train

H, W = 64, 96  # tiny renders: a 16-frame room renders in ~1.5 s
FRAMES = 16
FPS = 10
BLURRED_FRAME = 6  # the frame of `video` replaced by a blurred copy
BLUR_KERNEL = (15, 15)  # a Gaussian blur that removes the texture's detail
MIN_KEPT = data.MIN_KEPT_FRAMES


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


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
    assert [index for index, _ in every.kept] == [0, 3, 7, 10, 13]  # 6 is blurred: 7 follows 3
    capped = data.select_keyframes(data.VideoFrames(video), min_motion=0.0, max_frames=4)
    assert [index for index, _ in capped.kept] == [0, 1, 2, 3]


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


# ---------------------------------------------------------------------------
# A cut-off video: a phone clip copied halfway, a download that stopped

CUT_FRACTION = 0.6  # of the streamable file's bytes kept: frames 0-6 of the 16 decode intact (measured)


@pytest.fixture(scope="module")
def cut_video(video, tmp_path_factory):
    """The room video made streamable (index first: tests/mp4.py's faststart) and cut at CUT_FRACTION."""
    raw = mp4.faststart(open(video, "rb").read())
    folder = tmp_path_factory.mktemp("cut")
    (folder / "whole.mp4").write_bytes(raw)
    (folder / "cut.mp4").write_bytes(raw[:int(CUT_FRACTION * len(raw))])
    return str(folder / "whole.mp4"), str(folder / "cut.mp4")


def intact_prefix(path, whole):
    """How many leading frames of `path` OpenCV decodes to exactly the frames of `whole` (any decoder, threads)."""
    intact, capture = 0, cv2.VideoCapture(path)
    for frame in decoded(whole):
        ok, bgr = capture.read()
        if not ok or not np.array_equal(bgr[..., ::-1], frame):
            break
        intact += 1
    return intact


def test_a_streamable_mp4_is_the_same_video(video, cut_video):
    np.testing.assert_array_equal(decoded(cut_video[0]), decoded(video))


def test_a_cut_off_video_keeps_every_intact_frame_and_invents_none(cut_video, tmp_path):
    whole, cut = cut_video
    keyframes, dest = data.extract_video(cut, tmp_path, min_motion=0.0)
    intact = intact_prefix(cut, whole)
    assert 0 < intact < FRAMES and keyframes.read == intact  # up to the damage, not one frame further
    rows = data.read_frames_txt(dest / data.FRAMES_TXT)
    assert [index for _, index, _ in rows] == [i for i in range(intact) if i != BLURRED_FRAME]
    source = decoded(whole)
    for name, index, _ in rows:
        assert np.abs(data.read_image(dest / name).astype(float) - source[index]).mean() < 3  # JPEG loss only
    report = data.keyframes_report(cut, keyframes, dest)
    assert f"{cut} ended early: read {intact} frames of the {FRAMES} the container lists" in report
    assert len(report.splitlines()) == 2


def test_a_cut_off_video_too_short_for_the_run_says_kept_and_needed(cut_video, tmp_path, capsys):
    cut = cut_video[1]
    argv = ["--data", "video", "--video", cut, "--data_path", str(tmp_path / "videos"), "--log_dir",
            str(tmp_path / "runs")] + ONE_COMMAND + ["--batch_size", "12"]
    assert train.main(argv) == 1
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and f"{cut}: kept " in error[0] and "ended early" in error[0]
    assert "need at least 15: one --batch_size 12 batch needs them" in error[0]
    assert not (tmp_path / "runs").exists()


def test_predict_on_a_cut_off_video_writes_the_frames_it_decoded_and_says_so(cut_video, weights, tmp_path, capsys):
    whole, cut = cut_video
    assert train.main(["--predict", cut, "--load_weights_folder", weights[0], "--out", str(tmp_path)]) == 0
    intact = intact_prefix(cut, whole)
    assert sorted(os.listdir(tmp_path / "cut_depth")) == [f"{i:06d}.png" for i in range(intact)]
    assert decoded(str(tmp_path / "cut_depth.mp4")).shape[0] == intact
    last = capsys.readouterr().out.splitlines()[-1]
    assert f"wrote depth of {intact} frames" in last and f"{cut} ended early: read {intact} frames" in last


# ---------------------------------------------------------------------------
# Unknown intrinsics: poses.py --data folder without --intrinsics

FOCAL_SIZE = (128, 192)  # (H, W): at 64x96 COLMAP registered 14/19 frames and the focal was 19% off
FOCAL_FRAMES = 24
MAX_FOCAL_ERROR = 0.03  # target: the estimate within 3% of the true focal
MAX_ROTATION_RATIO = 1.5  # target: mean relative rotation error within 1.5x of that with the true intrinsics
COLMAP_THREADS = 1  # one thread makes both COLMAP runs deterministic (measured: 3 runs, identical poses); with 2,
# GLOMAP's results varied run to run and a pair set whose errors are bimodal (~0.1 deg early, ~1 deg late) moved
# the median across the two modes: CI failed on 0.167 vs 0.096 deg, where the means were equal


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A 128x192 room video, its frames, and COLMAP with the focal estimated and with the true one."""
    root = tmp_path_factory.mktemp("focal")
    sequence = data.render_sequence([0, 0], FOCAL_FRAMES, *FOCAL_SIZE)
    _, image_dir = data.extract_video(write_video(root / "room.mp4", sequence.images), root, min_motion=0.0)
    assert poses.main(["--data", "folder", "--data_path", str(image_dir), "--num_threads", str(COLMAP_THREADS)]) == 0
    K = sequence.K
    true_dir = root / "true_K"
    poses.folder_poses(str(image_dir), str(true_dir), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                       poses.ColmapOptions(num_threads=COLMAP_THREADS))
    gt = {name: sequence.poses[index] for name, index, _ in data.read_frames_txt(image_dir / data.FRAMES_TXT)}
    return root, sequence, poses.scene_output_dir(str(root), "room"), str(true_dir), gt


def test_estimated_focal_is_within_3_percent_and_recorded(calibrated):
    _, sequence, out_dir, _, _ = calibrated
    fx, fy, cx, cy = poses.read_intrinsics_txt(os.path.join(out_dir, poses.INTRINSICS_NAME))
    true = sequence.K[0, 0]
    assert abs(fx / true - 1) < MAX_FOCAL_ERROR and fy == fx
    assert (cx, cy) == ((FOCAL_SIZE[1] - 1) / 2, (FOCAL_SIZE[0] - 1) / 2)
    summary = poses.read_summary(out_dir)
    assert summary["focal_estimate"]["source"] == "estimated"
    assert summary["focal_estimate"]["focal"] == pytest.approx(fx, abs=1e-5)
    assert summary["intrinsics"] == pytest.approx([fx, fy, cx, cy], abs=1e-5)  # COLMAP mapped with exactly these


def test_rotations_with_the_estimate_are_as_good_as_with_the_true_focal(calibrated):
    _, _, out_dir, true_dir, gt = calibrated
    estimated = poses.evaluate_poses(poses.read_poses_txt(os.path.join(out_dir, poses.POSES_NAME)), gt)["rotation"]
    known = poses.evaluate_poses(poses.read_poses_txt(os.path.join(true_dir, poses.POSES_NAME)), gt)["rotation"]
    assert len(estimated) == len(known) == FOCAL_FRAMES - 1
    assert np.mean(estimated) <= MAX_ROTATION_RATIO * np.mean(known)


def test_given_intrinsics_are_recorded_as_given(calibrated, tmp_path):
    root, sequence, _, true_dir, _ = calibrated
    K = sequence.K
    assert poses.read_summary(true_dir)["focal_estimate"]["source"] == "given"
    assert poses.read_intrinsics_txt(os.path.join(true_dir, poses.INTRINSICS_NAME)) == pytest.approx(
        (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), abs=1e-5)


def test_folder_training_uses_the_intrinsics_colmap_used(calibrated, tmp_path):
    root, _, out_dir, _, _ = calibrated
    cfg = train.make_config(dict(data="folder", data_path=str(root), preset="b", height=H, width=W, batch_size=2,
                                 num_workers=0, log_dir=str(tmp_path)))
    dataset = train.training_set(cfg, train.PRESETS["b"])
    fx = poses.read_intrinsics_txt(os.path.join(out_dir, poses.INTRINSICS_NAME))[0]
    assert dataset[0]["K"][0, 0].item() == pytest.approx(fx * W / FOCAL_SIZE[1], rel=1e-5)  # at the network size
    assert {scene for scene, _, _ in dataset.lines} == {"room"}


# ---------------------------------------------------------------------------
# One command: train.py --data video

ONE_COMMAND = ["--preset", "b", "--height", str(H), "--width", str(W), "--batch_size", "2", "--num_epochs", "1",
               "--max_steps", "1", "--num_workers", "0"]


QUICK_FOCAL_GRID = (0.7, 0.9, 3)  # these tests check the plumbing, not the focal: 3 + 3 GLOMAP runs, not 11 + 3


def test_one_command_writes_a_model_and_a_depth_video_of_every_frame(video, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(poses, "FOCAL_GRID", QUICK_FOCAL_GRID)
    argv = ["--data", "video", "--video", video, "--data_path", str(tmp_path / "videos"), "--log_dir",
            str(tmp_path / "runs")] + ONE_COMMAND
    assert train.main(argv) == 0
    run = tmp_path / "runs" / "video_b"
    assert os.path.isfile(run / "models" / "weights_0" / "encoder.pth")
    assert decoded(str(run / "depth" / "room_depth.mp4")).shape[0] == FRAMES
    printed = capsys.readouterr().out
    for artefact in ("frames:", "coarse poses:", "model:", "depth video:", f"point cloud: {run / 'cloud.ply'}"):
        assert artefact in printed
    points, _ = poses.read_ply(str(run / "cloud.ply"))
    assert len(points) > 1000 and os.path.isfile(run / "cloud.png")


def test_one_command_on_a_sequence_colmap_cannot_register_trains_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(poses, "FOCAL_GRID", QUICK_FOCAL_GRID)
    noise = np.random.default_rng(0).integers(0, 256, (8, H, W, 3), dtype=np.uint8)  # unrelated frames
    path = write_video(tmp_path / "noise.mp4", noise)
    argv = ["--data", "video", "--video", path, "--data_path", str(tmp_path / "videos"), "--log_dir",
            str(tmp_path / "runs")] + ONE_COMMAND
    assert train.main(argv) == 1
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert path in error and "COLMAP could not register" in error
    assert not (tmp_path / "runs").exists()


def test_frames_needed_fill_one_batch():
    """Reference: frames 1..F-2 are items, frame 5 goes to validation; with neighbours +-2 frames 1 and F-2 lack
    one. Batch 12: F = 15 gives 13 - 1 = 12 items; with +-2, F = 17 gives 15 - 2 - 1 = 12."""
    assert train.frames_needed(train.make_config(dict(batch_size=12))) == 15
    assert train.frames_needed(train.make_config(dict(batch_size=12, frame_ids=(0, -2, 2)))) == 17


@pytest.mark.parametrize("case", ["too short for the batch", "extracted before", "every keyframe rejected"])
def test_a_clip_too_short_for_the_run_says_kept_and_needed_frames(case, room, video, tmp_path, capsys):
    path, batch, need = video, 16, 20  # 16 frames, one blurred: at most 15 kept; 20 give 16 items
    if case == "extracted before":
        data.extract_video(video, tmp_path / "videos" / "room")
    elif case == "every keyframe rejected":
        path, batch, need = write_video(tmp_path / "static.mp4", np.repeat(room.images[:1], 8, axis=0)), 2, 4
    argv = ["--data", "video", "--video", path, "--data_path", str(tmp_path / "videos"), "--log_dir",
            str(tmp_path / "runs")] + ONE_COMMAND + ["--batch_size", str(batch)]
    assert train.main(argv) == 1
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"need at least {need}: one --batch_size {batch} batch needs them" in error and path in error
    assert (" frames kept from " if case == "extracted before" else ": kept ") in error
    assert not (tmp_path / "videos" / poses.COLMAP_DIR).exists() and not (tmp_path / "runs").exists()


def test_a_clip_colmap_mostly_fails_to_register_says_registered_and_needed_frames(video, room, tmp_path, capsys):
    root, batch = tmp_path / "videos" / "room", 4
    need = train.frames_needed(train.make_config(dict(batch_size=batch)))  # 6
    kept = len(data.read_frames_txt(data.extract_video(video, root)[1] / data.FRAMES_TXT))  # 14, more than 6
    write_gt_colmap(root, "room", room, registered=need - 1)  # COLMAP's cache: one frame short
    argv = ["--data", "video", "--video", video, "--data_path", str(tmp_path / "videos"), "--log_dir",
            str(tmp_path / "runs")] + ONE_COMMAND + ["--batch_size", str(batch)]
    assert train.main(argv) == 1
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert kept > need and f"{video}: COLMAP registered {need - 1} of the {kept} kept frames" in error
    assert f"need at least {need}: one --batch_size {batch} batch needs them" in error
    assert not (tmp_path / "runs").exists()


GT_POINT_STRIDE = 16  # write_gt_colmap: one COLMAP point every 16 pixels, at its GT depth


def write_gt_colmap(root, stem, sequence, registered=None):
    """What video_poses caches in <root>/colmap/<stem>/, from the renderer's GT (COLMAP is tested above): the
    first `registered` (default all) kept frames' poses, the intrinsics, their points and a summary."""
    rows = data.read_frames_txt(root / stem / data.FRAMES_TXT)
    kept = {name: sequence.poses[index] for name, index, _ in rows[:registered]}
    out_dir = poses.scene_output_dir(str(root), stem)
    v, u = np.mgrid[:H, :W]
    poses.write_sparse_depths(os.path.join(out_dir, poses.SPARSE_NAME), {
        name: np.column_stack([u.ravel(), v.ravel(), sequence.depths[index].ravel()])[::GT_POINT_STRIDE]
        for name, index, _ in rows[:registered]})
    K = sequence.K
    summary = {"registered": True, "scene": stem, "frames": len(rows), "frames_registered": len(kept),
               "median_point_depth": float(np.median(sequence.depths)),
               "focal_estimate": {"focal": K[0, 0], "source": "given"}}
    poses.save_sequence(out_dir, kept, summary)
    poses.write_intrinsics_txt(os.path.join(out_dir, poses.INTRINSICS_NAME), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


def test_a_pose_cache_without_colmap_points_is_computed_again(video, room, tmp_path, capsys, monkeypatch):
    root = tmp_path / "videos" / "room"
    data.extract_video(video, root)
    write_gt_colmap(root, "room", room)
    out_dir = poses.scene_output_dir(str(root), "room")
    os.remove(os.path.join(out_dir, poses.SPARSE_NAME))  # as cached before point clouds existed
    calls = []

    def colmap(image_dir, out, intrinsics, options):  # COLMAP itself is tested above: GT stands in for it
        calls.append(image_dir)
        write_gt_colmap(root, "room", room)
        return poses.read_poses_txt(os.path.join(out, poses.POSES_NAME)), poses.read_summary(out)

    monkeypatch.setattr(poses, "folder_poses", colmap)
    cfg = train.make_config(dict(data="video", video=video, batch_size=2))
    train.video_poses(cfg, str(root), "room", str(root / "room"))
    assert calls == [str(root / "room")] and "running COLMAP again" in capsys.readouterr().out
    assert os.path.isfile(os.path.join(out_dir, poses.SPARSE_NAME))


def parameters(path):
    """The learnt tensors of a saved network: its floating-point entries but the batch-norm running statistics."""
    return {k: v for k, v in gasmono.read_checkpoint(path).items()
            if torch.is_tensor(v) and v.is_floating_point() and "running_" not in k}


def test_fine_tuning_a_weights_folder_on_a_video_trains_and_writes_its_depth_video(room, video, weights, tmp_path,
                                                                                   capsys):
    folder = weights[0]
    root = tmp_path / "videos" / "room"
    data.extract_video(video, root)  # the frames run_video extracts; then its COLMAP cache, faked from GT
    write_gt_colmap(root, "room", room)
    argv = ["--data", "video", "--video", video, "--data_path", str(tmp_path / "videos"), "--log_dir",
            str(tmp_path / "runs"), "--load_weights_folder", folder] + ONE_COMMAND + ["--max_steps", "3"]
    assert train.main(argv) == 0
    printed = capsys.readouterr().out
    assert f"loaded {folder}" in printed and "training time: 1 epoch x " in printed
    run = tmp_path / "runs" / "video_b"
    assert decoded(str(run / "depth" / "room_depth.mp4")).shape[0] == FRAMES
    assert "running COLMAP again" not in printed and os.path.isfile(run / "cloud.ply")  # the cached poses serve
    loaded = parameters(os.path.join(folder, "encoder.pth"))
    tuned = parameters(run / "models" / "weights_0" / "encoder.pth")
    change = max((tuned[k] - loaded[k]).abs().max().item() for k in loaded)
    assert 0 < change < 0.01  # 3 AdamW steps of 1e-4 from the loaded weights, not from a fresh initialisation


def test_keyframes_whose_depth_falls_outside_the_range_are_named_in_a_warning(tmp_path):
    """Two parts of a reconstruction 8x apart in scale (as COLMAP's global mapper made of a fast pan): the one factor
    of coarse_scales asks the smaller part's frames for under min_depth, and the warning names them; one scale along
    the whole path warns nothing."""
    cfg = train.make_config(dict(data="video", video="clip.mp4"))
    rng = np.random.default_rng(0)
    names = [data.image_name(i) for i in range(20)]
    broken = [rng.uniform(2.0, 4.0, 50) * (1.0 if i < 12 else 1 / 8) for i in range(20)]  # (50,) each, COLMAP units
    for case, depths in (("broken", broken), ("one_scale", [rng.uniform(2.0, 4.0, 50) for _ in names])):
        root = tmp_path / case
        out_dir = root / poses.COLMAP_DIR / "clip"
        out_dir.mkdir(parents=True)
        sparse = {n: np.column_stack([rng.uniform(0, W, 50), rng.uniform(0, H, 50), z]) for n, z in zip(names, depths)}
        poses.write_sparse_depths(str(out_dir / poses.SPARSE_NAME), sparse)
        train.write_json(str(out_dir / poses.SUMMARY_NAME),
                         {"median_point_depth": float(np.median(np.concatenate(depths)))})
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            train.warn_depths_out_of_range(cfg, str(root), "clip", "FRAMES")
        messages = [str(w.message) for w in record]
        if case == "one_scale":
            assert messages == []
        else:
            assert len(messages) == 1 and f"8 of 20 keyframes ({names[12]} .. {names[19]})" in messages[0]
            assert "--mapper incremental" in messages[0] and "outside --min_depth 0.1 .. --max_depth 10" in messages[0]
