"""Tests of data.py: the synthetic renderer (determinism, room sizes, handheld motion, GT depth and pose
that explain the images through Eq. 1), the on-disk layout and MonoDataset, and clear errors."""
import colorsys

import cv2
import numpy as np
import pytest
import torch

import data
import poses

H, W = 48, 64  # tiny renders keep every test well under a second
FRAMES = 7  # frames 1..5 are split frames; frame 5 is a validation frame (VAL_OFFSET)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A 3-scene dataset (the last scene held out for test) and its split lines."""
    root = tmp_path_factory.mktemp("synthetic")
    splits = data.write_synthetic_dataset(root, scenes=3, frames=FRAMES, height=H, width=W, seed=0, test_scenes=1)
    return root, splits


def to_K4(K):
    """(3,3) numpy intrinsics -> (1,4,4) torch K and inv_K."""
    K4 = torch.from_numpy(poses.homogeneous_K(K))  # (4,4) float64
    return K4[None].float(), torch.linalg.inv(K4)[None].float()


def test_render_is_deterministic_per_seed():
    a, b = data.render_sequence(3, 5, H, W), data.render_sequence(3, 5, H, W)
    c = data.render_sequence(4, 5, H, W)
    for field in ("images", "depths", "poses", "K", "room_size"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.images, c.images) and not np.allclose(a.poses, c.poses)
    assert a.images.dtype == np.uint8 and a.images.shape == (5, H, W, 3)
    assert a.depths.dtype == np.float32 and a.depths.shape == (5, H, W) and (a.depths > 0).all()


def test_scene_and_path_do_not_depend_on_resolution():
    small, large = data.render_sequence(5, 4, H, W), data.render_sequence(5, 4, 2 * H, 2 * W)
    np.testing.assert_array_equal(small.poses, large.poses)
    np.testing.assert_array_equal(small.room_size, large.room_size)


def test_intrinsics_are_centred_pinhole():
    K = data.synthetic_intrinsics(256, 320)
    assert K[0, 0] == K[1, 1] == pytest.approx(data.FOCAL_FRACTION * 320)
    assert (K[0, 2], K[1, 2]) == (159.5, 127.5)  # image centre with pixel centres at integers


def test_room_sizes_differ_across_scenes():
    sizes = np.array([data.sample_room_size(np.random.default_rng(seed)) for seed in range(8)])  # (8,3)
    lo, hi = data.ROOM_SIZE_RANGE
    assert (sizes[:, :2] >= lo).all() and (sizes[:, :2] <= hi).all()
    assert sizes[:, 0].max() / sizes[:, 0].min() > 1.5 and sizes[:, 1].max() / sizes[:, 1].min() > 1.5
    assert len(np.unique(sizes.round(3), axis=0)) == 8
    np.testing.assert_array_equal(data.sample_room(np.random.default_rng(3)).size, sizes[3])


def test_trajectories_are_handheld_and_inside_the_room():
    for seed in range(4):
        rng = np.random.default_rng(seed)
        size = data.sample_room_size(rng)
        E = data.sample_trajectory(rng, size, 200)  # (200,4,4)
        rotation = data.rotation_per_frame_deg(E[:, :3, :3])
        assert 1.5 < rotation.mean() < 4.0
        centres = poses.camera_centres(E)  # (F,3)
        step = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        lo, hi = data.TRANSLATION_PER_FRAME_RANGE
        assert lo * (1 - data.SPEED_VARIATION) < step.mean() < hi * (1 + data.SPEED_VARIATION)
        assert step.max() < hi * (1 + data.SPEED_VARIATION) + 1e-9
        assert (centres[:, :2] >= data.WALL_MARGIN - 1e-9).all()
        assert (centres[:, :2] <= size[:2] - data.WALL_MARGIN + 1e-9).all()
        forward = E[:, 2, :3]  # camera z axis in world coordinates
        assert np.abs(np.degrees(np.arcsin(forward[:, 2]))).max() < 25  # roughly horizontal


def test_gt_depth_is_z_depth_consistent_across_views():
    seq = data.render_sequence(2, 4, H, W)
    K, inv_K = to_K4(seq.K)
    depth_t = torch.from_numpy(seq.depths[1])[None, None]  # (1,1,H,W)
    T = poses.relative_pose(torch.from_numpy(seq.poses[1])[None], torch.from_numpy(seq.poses[2])[None]).float()
    points = poses.backproject(depth_t, inv_K)  # (1,4,H*W)
    z_in_source = (T @ points)[0, 2]  # (H*W,)
    grid = poses.project(points, K, T, H, W)  # (1,H,W,2)
    depth_s = torch.nn.functional.grid_sample(torch.from_numpy(seq.depths[2])[None, None], grid,
                                              align_corners=True).reshape(-1)
    valid = (grid.abs() <= 1).all(-1).reshape(-1)
    relative = ((depth_s - z_in_source).abs() / z_in_source)[valid]
    assert relative.median() < 1e-3 and (relative < 0.01).float().mean() > 0.9


def test_warping_with_gt_depth_and_pose_reproduces_the_target():
    """Eq. 1 with GT depth and GT pose: the photometric L1 drops far below the unwarped one."""
    warped_error, identity_error = 0.0, 0.0
    for seed in range(3):
        seq = data.render_sequence(seed, 4, H, W)
        K, inv_K = to_K4(seq.K)
        images = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255  # (F,3,H,W)
        depth_t = torch.from_numpy(seq.depths[1])[None, None]  # (1,1,H,W)
        for s in (0, 2):
            T = poses.relative_pose(torch.from_numpy(seq.poses[1])[None], torch.from_numpy(seq.poses[s])[None])
            warped = poses.warp(images[s:s + 1], depth_t, T.float(), K, inv_K)  # (1,3,H,W)
            grid = poses.project(poses.backproject(depth_t, inv_K), K, T.float(), H, W)  # (1,H,W,2)
            valid = (grid.abs() <= 1).all(-1)  # (1,H,W)
            warped_error += (warped - images[1:2]).abs().mean(1)[valid].mean().item()
            identity_error += (images[s:s + 1] - images[1:2]).abs().mean(1)[valid].mean().item()
    assert warped_error < 0.3 * identity_error


def test_layout_on_disk(dataset):
    root, _ = dataset
    scene = root / "scene_000"
    assert sorted(p.name for p in scene.glob("*.jpg")) == [f"{i:06d}.jpg" for i in range(FRAMES)]
    depth = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (H, W)
    seq = data.render_sequence([0, 0], FRAMES, H, W)  # scene i is rendered from seed [seed, i]
    np.testing.assert_allclose(depth / 1000.0, seq.depths[3], atol=6e-4)
    fx, fy, cx, cy = map(float, (scene / "intrinsics.txt").read_text().split())
    np.testing.assert_allclose([fx, fy, cx, cy], [seq.K[0, 0], seq.K[1, 1], seq.K[0, 2], seq.K[1, 2]], atol=1e-5)
    gt = poses.read_poses_txt(str(scene / "poses_gt.txt"))
    np.testing.assert_allclose(np.stack([gt[data.image_name(i)] for i in range(FRAMES)]), seq.poses, atol=1e-8)
    jpg = data.read_image(scene / "000003.jpg").astype(float)
    assert np.abs(jpg - seq.images[3]).mean() < 3  # JPEG quality 95


def test_splits_hold_out_test_scenes_and_keep_neighbours(dataset):
    root, splits = dataset
    lines = {name: data.read_split(root / f"{name}_files.txt") for name in data.SPLIT_NAMES}
    assert lines == splits
    train_scenes = {s for s, _, _ in lines["train"] + lines["val"]}
    assert train_scenes == {"scene_000", "scene_001"} and {s for s, _, _ in lines["test"]} == {"scene_002"}
    assert lines["val"] == [("scene_000", 5, "l"), ("scene_001", 5, "l")]
    assert not set(lines["train"]) & set(lines["val"])
    assert all(1 <= f <= FRAMES - 2 and side == "l" for _, f, side in sum(lines.values(), []))


def test_validation_rooms_are_rooms_of_their_own():
    splits = data.make_splits([f"scene_{i:03d}" for i in range(6)], frames=5, test_scenes=2, val_scenes=1)
    rooms = {name: sorted({s for s, _, _ in lines}) for name, lines in splits.items()}
    assert rooms == {"train": ["scene_000", "scene_001", "scene_002"], "val": ["scene_003"],
                     "test": ["scene_004", "scene_005"]}
    assert [f for s, f, _ in splits["val"]] == [1, 2, 3]  # every frame with both neighbours
    assert len(splits["train"]) == 3 * 3


def test_splits_of_sequences_of_different_lengths():
    splits = data.make_splits(["short", "long"], [4, 13], test_scenes=0)
    assert splits["val"] == [("long", 5, "l")] and not splits["test"]
    assert [(s, f) for s, f, _ in splits["train"]] == [("short", 1), ("short", 2)] + [
        ("long", f) for f in (1, 2, 3, 4, 6, 7, 8, 9, 10, 11)]


def test_dataset_round_trip_with_resize(dataset):
    root, splits = dataset
    h, w = H // 2, W // 2
    ds = data.MonoDataset(root, splits["train"], h, w, frame_ids=(0, -1, 1))
    sample = ds[2]
    scene, frame = sample["scene"], sample["frame"]
    assert (scene, frame) == splits["train"][2][:2]
    assert sample["images"].shape == (3, 3, h, w) and sample["images"].dtype == torch.float32
    for k, i in enumerate((0, -1, 1)):
        expected = cv2.resize(data.read_image(root / scene / data.image_name(frame + i)), (w, h),
                              interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(sample["images"][k].permute(1, 2, 0).numpy(), expected / 255, atol=1e-6)
    K = sample["K"]  # resize by 1/2 with pixel centres at integers: f/2, (c + 1/2)/2 - 1/2
    assert K[0, 0].item() == K[1, 1].item() == pytest.approx(data.FOCAL_FRACTION * W / 2)
    assert (K[0, 2].item(), K[1, 2].item()) == pytest.approx(((w - 1) / 2, (h - 1) / 2))
    np.testing.assert_allclose((sample["inv_K"] @ K).numpy(), np.eye(4), atol=1e-5)
    gt = poses.read_poses_txt(str(root / scene / "poses_gt.txt"))
    E = {i: torch.from_numpy(gt[data.image_name(frame + i)]) for i in (0, -1, 1)}
    expected_T = torch.stack([poses.relative_pose(E[0], E[i]) for i in (-1, 1)]).float()  # (2,4,4)
    np.testing.assert_allclose(sample["T_gt"].numpy(), expected_T.numpy(), atol=1e-6)
    assert sample["depth_gt"].shape == (1, H, W) and "T_cp" not in sample  # GT depth at the stored size
    depth_mm = cv2.imread(str(root / scene / "depth" / f"{frame:06d}.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(sample["depth_gt"][0].numpy(), depth_mm / 1000.0, rtol=1e-6)


def test_coarse_poses_are_read_and_checked(dataset, tmp_path):
    root, splits = dataset
    gt = poses.read_poses_txt(str(root / "scene_000" / "poses_gt.txt"))
    scaled = {name: np.concatenate([E[:3, :3], 2.5 * E[:3, 3:]], 1).tolist() + [[0, 0, 0, 1]]
              for name, E in gt.items()}  # COLMAP-like: an arbitrary scale
    poses.write_poses_txt(str(tmp_path / "scene_000" / "poses.txt"), {k: np.array(v) for k, v in scaled.items()})
    lines = [line for line in splits["train"] if line[0] == "scene_000"]
    sample = data.MonoDataset(root, lines, H, W, coarse_pose_dir=tmp_path)[0]
    T_gt, T_cp = sample["T_gt"], sample["T_cp"]
    np.testing.assert_allclose(T_cp[:, :3, :3].numpy(), T_gt[:, :3, :3].numpy(), atol=1e-5)
    np.testing.assert_allclose(T_cp[:, :3, 3].numpy(), 2.5 * T_gt[:, :3, 3].numpy(), atol=1e-5)
    with pytest.raises(FileNotFoundError, match="scene_001"):
        data.MonoDataset(root, splits["train"], H, W, coarse_pose_dir=tmp_path)
    del scaled["000002.jpg"]
    poses.write_poses_txt(str(tmp_path / "scene_000" / "poses.txt"), {k: np.array(v) for k, v in scaled.items()})
    with pytest.raises(ValueError, match="poses.txt has no pose for 000002.jpg"):
        data.MonoDataset(root, lines, H, W, coarse_pose_dir=tmp_path)


def test_colour_augmentation_is_shared_by_all_frames(dataset):
    root, splits = dataset
    plain = data.MonoDataset(root, splits["train"], H, W)[0]["images"]
    changed = 0
    for seed in range(6):
        ds = data.MonoDataset(root, splits["train"], H, W, is_train=True,
                              aug_generator=torch.Generator().manual_seed(seed))
        again = data.MonoDataset(root, splits["train"], H, W, is_train=True,
                                 aug_generator=torch.Generator().manual_seed(seed))
        images = ds[0]["images"]
        assert torch.equal(images, again[0]["images"])  # seeded
        assert images.min() >= 0 and images.max() <= 1
        changed += not torch.equal(images, plain)
    assert 0 < changed < 6  # applied to about half of the samples
    frames = plain[:1].repeat(3, 1, 1, 1)  # identical frames stay identical: one jitter for all frames
    jittered = [data.color_jitter(frames, torch.Generator().manual_seed(seed)) for seed in range(6)]
    jittered = next(j for j in jittered if not torch.equal(j, frames))
    assert torch.equal(jittered[0], jittered[1]) and torch.equal(jittered[0], jittered[2])


def test_hue_shift_matches_colorsys():
    """Reference: Python's colorsys, pixel by pixel (torchvision's adjust_hue does the same HSV round trip)."""
    gen = torch.Generator().manual_seed(0)
    rgb = torch.rand(2, 3, 3, 4, generator=gen, dtype=torch.float64)
    rgb[0, :, 0, 0] = 0.5  # grey: no hue
    rgb[0, :, 0, 1] = torch.tensor([0.9, 0.9, 0.2])  # a tie of the maximum
    shift = torch.tensor([0.07, -0.1], dtype=torch.float64).view(2, 1, 1, 1)
    expected = torch.zeros_like(rgb)
    for f, i, j in np.ndindex(2, 3, 4):
        h, s, v = colorsys.rgb_to_hsv(*rgb[f, :, i, j].tolist())
        expected[f, :, i, j] = torch.tensor(colorsys.hsv_to_rgb((h + shift[f].item()) % 1, s, v))
    torch.testing.assert_close(data.shift_hue(rgb, shift), expected)


def per_frame_reference(frames, seed):
    """color_jitter(per_frame=True) written out: the coin, then (b, c, s) of each frame, its own mean grey."""
    draws = torch.rand(1 + 3 * len(frames), generator=torch.Generator().manual_seed(seed))
    if draws[0] >= data.AUGMENT_PROBABILITY:
        return frames
    luma = torch.tensor(data.LUMA_WEIGHTS).view(3, 1, 1)
    out = []
    for k, x in enumerate(frames):
        b, c, s = (1 + (2 * draws[1 + 3 * k:4 + 3 * k] - 1) * 0.2).tolist()
        x = (x * b).clamp(0, 1)
        mean = (x * luma).sum(0).mean()
        x = ((x - mean) * c + mean).clamp(0, 1)
        grey = (x * luma).sum(0, keepdim=True)
        out.append(((x - grey) * s + grey).clamp(0, 1))
    return torch.stack(out)


def test_per_frame_jitter_draws_each_frame_and_hue_stays_in_range(dataset):
    root, splits = dataset
    plain = data.MonoDataset(root, splits["train"], H, W)[0]["images"]
    frames = plain[:1].repeat(3, 1, 1, 1)
    for seed in range(6):
        jittered = data.color_jitter(frames, torch.Generator().manual_seed(seed), per_frame=True)
        torch.testing.assert_close(jittered, per_frame_reference(frames, seed))
    jittered = next(j for j in (data.color_jitter(frames, torch.Generator().manual_seed(seed), per_frame=True)
                                for seed in range(6)) if not torch.equal(j, frames))
    assert not torch.equal(jittered[0], jittered[1])  # each frame its own draw
    for seed in range(6):
        hued = data.color_jitter(plain, torch.Generator().manual_seed(seed), hue=True, per_frame=True)
        assert hued.min() >= 0 and hued.max() <= 1 + 1e-6


def test_keep_raw_returns_the_frames_before_augmentation(dataset):
    root, splits = dataset
    plain = data.MonoDataset(root, splits["train"], H, W)[0]["images"]
    for seed in range(6):
        sample = data.MonoDataset(root, splits["train"], H, W, is_train=True, keep_raw=True,
                                  aug_generator=torch.Generator().manual_seed(seed))[0]
        assert torch.equal(sample["raw_images"], plain)
        changed = not torch.equal(sample["images"], plain)
        if changed:
            break
    assert changed
    assert "raw_images" not in data.MonoDataset(root, splits["train"], H, W, is_train=True)[0]


def test_stats_and_cli(dataset, tmp_path, capsys):
    root, _ = dataset
    data.main(["stats", "--data_path", str(root)])
    out = capsys.readouterr().out
    assert "scene_000" in out and "scene_002" in out and "low-texture" in out
    stats = data.scene_stats(root / "scene_000")
    assert 1.5 < stats["rot_mean"] < 4.5 and 0 < stats["low_texture"] < 1 and stats["depth_min"] > 0
    data.main(["synthetic", "--out", str(tmp_path / "cli"), "--scenes", "1", "--frames", "3",
               "--height", "16", "--width", "20", "--seed", "1"])
    assert data.read_split(tmp_path / "cli" / "train_files.txt") == [("scene_000", 1, "l")]


def test_clear_errors(tmp_path):
    for scenes, frames in ((1, 0), (0, 5), (2, 2)):
        with pytest.raises(ValueError, match="frames >= 3"):
            data.write_synthetic_dataset(tmp_path / "bad", scenes, frames, H, W, seed=0)
    with pytest.raises(ValueError, match="at least one scene"):
        data.write_synthetic_dataset(tmp_path / "bad", 2, 3, H, W, seed=0, test_scenes=2)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="other.*--overwrite"):
        data.write_synthetic_dataset(other, 1, 3, 16, 20, seed=0)
    with pytest.raises(FileExistsError, match="does not look like a dataset"):
        data.write_synthetic_dataset(other, 1, 3, 16, 20, seed=0, overwrite=True)
    assert (other / "notes.txt").is_file()
    root = tmp_path / "ds"
    data.write_synthetic_dataset(root, 1, 3, 16, 20, seed=0)
    data.write_synthetic_dataset(root, 1, 4, 16, 20, seed=0, overwrite=True)  # replaces a dataset
    assert len(list((root / "scene_000").glob("*.jpg"))) == 4
    with pytest.raises(FileNotFoundError, match="missing_files.txt"):
        data.read_split(root / "missing_files.txt")
    jpg = root / "scene_000" / "000002.jpg"
    jpg.write_bytes(jpg.read_bytes()[:200])  # truncated
    with pytest.raises(poses.InputError, match="000002.jpg"):
        data.MonoDataset(root, [("scene_000", 1, "l")], 16, 20)[0]
    jpg.write_bytes(b"not a jpeg at all")
    with pytest.raises(poses.InputError, match="000002.jpg is corrupt"):
        data.read_image(jpg)
    with pytest.raises(FileNotFoundError, match="000004.jpg"):
        data.MonoDataset(root, [("scene_000", 3, "l")], 16, 20)
