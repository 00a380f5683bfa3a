"""Point clouds of rendered clips against their true surfaces, through the command a user runs on a video
(`train.py --data video --video FILE --cpu`, ending in train.run_cloud): the trained model's cloud, the GT depth's
(the floor: what COLMAP's poses and the fusion allow) and a constant depth map's (the ceiling to beat).

Rooms: data.py's renderer, seeds [ROOM_SEED, k] (the main job's are [0, i]: none was trained on), each filmed as a
15 s clip at 30 fps (`render_clip`) in an .mp4: the camera walks around the room at 0.3-0.5 m/s, pointed at its
middle and down at its floor, panning about it, as a person films a room (`clip_poses`). The command extracts the
keyframes (every 2-3rd frame here, 3-4 cm apart), runs COLMAP with the focal estimated, fine-tunes the --weights
given and writes <run>/cloud.ply. (data.py's training path, 10-16 cm and 2-3 degrees per frame along walls 1 m
away, made clips COLMAP could not reconstruct: plain walls filling the view, stripes repeating; benchmarks/README.md.)
Rows: "trained", that cloud.ply; "trained, ..." (VARIANTS), the same depth maps (train.cloud_views of the run's last
checkpoint) fused otherwise; "GT depth", the renderer's depth of the keyframes at the network's size; "constant", a
constant depth map; the last two through poses.fuse_depths' defaults. A cloud is taken into the GT frame by the
similarity that best maps COLMAP's camera centres onto the GT ones (`similarity`: Umeyama 1991, least squares), then
scored in metres:
  accuracy      the median distance from its points to the room's true surface: the faces of its boxes
                (data.Room, drawn again from the room's seed), computed exactly (`distance_to_room`);
  completeness  the share of the GT surface points (the keyframes' GT depth back-projected with the GT poses,
                thinned to GT_VOXEL_M, SURFACE_SAMPLES drawn at random) within COMPLETE_WITHIN_M of it (`within`).

`--clip` times the fusion of a 15 s clip instead (`write_clip`: the renderer's GT standing in for COLMAP's files,
as the fusion is what is timed), on the GT depth at each --depth_sizes, each in a fresh process that prints its time
and peak memory (`fuse_gt`); the rooms' runs print train.run_cloud's, the depth network's included.

Run from the repository root:
    python -m benchmarks.cloud --weights W [--rooms 5] [--size 256x320] [--out DIR] [-- TRAIN_FLAGS]
    python -m benchmarks.cloud --clip [--depth_sizes 64x96 256x320] [--size 128x192] [--out DIR]
"""
import argparse
import itertools
import multiprocessing
import os
import pathlib
import resource
import tempfile
import time

import cv2
import numpy as np
import torch

import data
import poses
import train
from benchmarks.video_end_to_end import run_clip

COMPLETE_WITHIN_M = 0.05  # completeness: a GT surface point within 5 cm of the cloud is covered
GT_VOXEL_M = 0.01  # the GT surface points are thinned to 1 cm, so that no view's overlap weighs more
SURFACE_SAMPLES = 20000  # of them, completeness counts this many drawn at random: a standard error under 0.4%
ON_SURFACE_M = 0.005  # a check of the reference: GT depth back-projected with GT poses lies on data.Room's faces
ROOM_SEED = 49  # the rooms: renderer seeds [49, k], k = 0, 1, ...
CLIP_FPS = 30  # the rooms' clips: a phone's frame rate ...
CLIP_SECONDS = 15  # ... for 15 s
WALK_SPEED_RANGE = (0.3, 0.5)  # m/s, a clip's mean: a person filming as they walk (handheld cameras: 0.3-1 m/s)
WALK_RADIUS_RANGE = (0.6, 1.0)  # the walk's ellipse: its semi-axes as shares of the room's half-extents less
# data.WALL_MARGIN (so the camera keeps that far from the walls and at least 0.6 x it from the middle)
PAN_DEG = 20.0  # the view swings about the room's middle by this (std): the person looks around
HAND_PERIODS_S = (3.0, 10.0)  # periods of the hand's slow signals (speed, pan, pitch, roll, bob)
PITCH_RANGE_DEG = (-25.0, -15.0)  # a clip's mean pitch: down at the floor and the boxes (a plain far wall above
# them: at -5 to -15 degrees the end of room 4's clip showed it alone, over a strip of floor, and COLMAP lost the path)
CLIP_FRAMES = 150  # --clip: the keyframes of a 15 s clip (the rooms' clips kept 143-180)
CLIP_SEED = 7  # --clip: the room rendered
CLIP_UNIT = 2.5  # --clip: units per metre of the GT poses standing in for COLMAP's (an arbitrary unit)
CLIP_POINTS = 400  # --clip: COLMAP-like points per frame (COLMAP triangulated 60-90 per 128x192 frame here)
VARIANTS = {"trained, scale per keyframe": dict(scale_window=poses.SCALE_WINDOW),
            "trained, own scale per frame": dict(scale_window=1),
            "trained, no multi-view check": dict(min_views=0),
            "trained, COLMAP's check": dict(min_views=4, tolerance=0.01),  # StereoFusionOptions' defaults
            "trained, no edge mask": dict(max_incidence_deg=90)}


def similarity(src, dst):
    """Umeyama (1991): the scale s, rotation R (3,3) and translation t (3,) minimising sum |dst - (s R src + t)|^2,
    src, dst (N,3) -> (s, R, t)."""
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    a, b = src - mu_src, dst - mu_dst  # (N,3)
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))  # the cross-covariance (3,3)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))  # a rotation, not a reflection
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (a ** 2).sum(1).mean()
    return s, R, mu_dst - s * R @ mu_src


def distance_to_room(points, room):
    """Distance (N,) of points (N,3) metres to the nearest face of a rendered room (data.Room: box 0 the room's
    inside, then its boxes): outside a box the distance to it, inside the distance to its nearest face."""
    distances = []
    for lo, hi in zip(room.lo, room.hi):
        outside = np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0), axis=1)  # (N,)
        inside = np.minimum(points - lo, hi - points).min(1)  # (N,)
        distances.append(np.where(outside > 0, outside, inside))
    return np.min(distances, 0)


def within(queries, points, radius):
    """(N,) bool: a point of `points` (M,3) lies within `radius` of the query (N,3), exactly. The points are put in
    cubes of side `radius`; a query's candidates are the points of the 27 cubes around its own."""
    queries, points = np.asarray(queries, np.float64), np.asarray(points, np.float64)
    origin = np.minimum(queries.min(0), points.min(0)) - radius
    query_cells, point_cells = (np.floor((x - origin) / radius).astype(np.int64) for x in (queries, points))
    dims = np.maximum(query_cells.max(0), point_cells.max(0)) + 2  # (3,) with room for the +1 neighbours

    def key(cells):  # (N,3) -> (N,)
        return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]

    order = np.argsort(key(point_cells), kind="stable")
    keys = key(point_cells)[order]  # (M,) sorted
    covered = np.zeros(len(queries), bool)
    for offset in itertools.product((-1, 0, 1), repeat=3):
        cell = key(query_cells + offset)  # (N,)
        start, end = np.searchsorted(keys, cell, "left"), np.searchsorted(keys, cell, "right")
        counts = end - start  # (N,) candidates of each query in this cube
        query = np.repeat(np.arange(len(queries)), counts)
        candidate = order[np.repeat(start - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())]
        close = ((queries[query] - points[candidate]) ** 2).sum(1) <= radius ** 2
        covered[query[close]] = True
    return covered


def gt_surface(sequence, indices, room):
    """The GT surface points (N,3) metres of a clip: the GT depth of the frames `indices`, back-projected with the
    GT poses and intrinsics, thinned to GT_VOXEL_M, SURFACE_SAMPLES of them drawn at random. Checked against the
    reference first: every back-projected point lies within ON_SURFACE_M of data.Room's faces."""
    parts = []
    for index in indices:
        points = poses.depth_to_world(sequence.depths[index], sequence.K, sequence.poses[index])  # (H*W,3)
        off = distance_to_room(points, room).max()
        if off > ON_SURFACE_M:
            raise SystemExit(f"frame {index}: its GT depth lies up to {off:.3f} m off data.Room's faces: not the room "
                             f"the renderer drew")
        parts.append(poses.voxel_thin(points, np.zeros_like(points), GT_VOXEL_M))
    points, colours, weights = (np.concatenate(arrays) for arrays in zip(*parts))
    surface = poses.voxel_thin(points, colours, GT_VOXEL_M, weights)[0]  # (M,3)
    if len(surface) <= SURFACE_SAMPLES:
        return surface
    return surface[np.random.default_rng(0).choice(len(surface), SURFACE_SAMPLES, replace=False)]


def score(points, to_gt, room, surface):
    """accuracy (m) and completeness of a cloud's points (N,3) in COLMAP's frame, taken to the GT frame by (s, R, t);
    None where the fusion kept no point."""
    if points is None:
        return None
    s, R, t = to_gt
    points = s * points.astype(np.float64) @ R.T + t  # (N,3) metres
    return dict(accuracy=float(np.median(distance_to_room(points, room))),
                completeness=float(within(surface, points, COMPLETE_WITHIN_M).mean()), points=len(points))


def fused_points(views, **options):
    """poses.fuse_depths' points (N,3), or None where it keeps no pixel (its InputError is printed)."""
    try:
        return poses.fuse_depths(views, **options).points
    except poses.InputError as error:
        print(f"  {error}", flush=True)
        return None


def hand_signal(rng, frames):
    """A slow signal (F,) of a CLIP_FPS clip, zero-mean and of unit std: data.smooth_signal's sum of sinusoids, with
    periods HAND_PERIODS_S (data.SIGNAL_PERIODS, 20-80 frames, would be 0.7-2.7 s at 30 fps: a shaking hand)."""
    t = np.arange(frames)[:, None] / CLIP_FPS  # (F,1) seconds
    periods = rng.uniform(*HAND_PERIODS_S, data.SIGNAL_COMPONENTS)
    phases = rng.uniform(0, 2 * np.pi, data.SIGNAL_COMPONENTS)
    return np.sin(2 * np.pi * t / periods + phases).sum(1) / np.sqrt(data.SIGNAL_COMPONENTS / 2)


def walk_centres(rng, size, frames):
    """Camera centres (F,3) of a walk along an ellipse about the middle of a room of `size` (3,), at a clip's
    WALK_SPEED_RANGE varied by data.SPEED_VARIATION, at a hand's height that bobs by data.BOB_M."""
    half = size[:2] / 2 - data.WALL_MARGIN  # (2,)
    axes = half * rng.uniform(*WALK_RADIUS_RANGE, 2)  # (2,)
    theta = np.linspace(0, 2 * np.pi, data.PATH_SAMPLES)
    curve = size[:2] / 2 + axes * np.stack([np.cos(theta), np.sin(theta)], 1)  # (S,2)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])  # (S,)
    speed = rng.uniform(*WALK_SPEED_RANGE) / CLIP_FPS * (1 + data.SPEED_VARIATION * np.tanh(hand_signal(rng, frames)))
    direction = 1.0 if rng.random() < 0.5 else -1.0
    s = (rng.uniform(0, arc[-1]) + direction * np.concatenate([[0.0], np.cumsum(speed[1:])])) % arc[-1]  # (F,)
    z = rng.uniform(*data.CAMERA_HEIGHT_RANGE) + data.BOB_M * np.tanh(hand_signal(rng, frames))  # (F,)
    return np.stack([np.interp(s, arc, curve[:, 0]), np.interp(s, arc, curve[:, 1]), z], 1)


def clip_poses(rng, size, frames):
    """cam_from_world poses (F,4,4) of a person filming a room of `size` (3,) as they walk (`walk_centres`): the
    camera points at the room's middle, panned by PAN_DEG, pitched by a clip's PITCH_RANGE_DEG and jittered by
    data.PITCH_AMPLITUDE_DEG, rolled by data.ROLL_AMPLITUDE_DEG."""
    centres = walk_centres(rng, size, frames)  # (F,3)
    to_middle = size[:2] / 2 - centres[:, :2]  # (F,2)
    yaw = np.arctan2(to_middle[:, 1], to_middle[:, 0]) + np.deg2rad(PAN_DEG) * hand_signal(rng, frames)  # (F,)
    pitch = np.deg2rad(rng.uniform(*PITCH_RANGE_DEG) + data.PITCH_AMPLITUDE_DEG * hand_signal(rng, frames))  # (F,)
    roll = np.deg2rad(data.ROLL_AMPLITUDE_DEG * hand_signal(rng, frames))  # (F,)
    E = np.tile(np.eye(4), (frames, 1, 1))  # (F,4,4)
    E[:, :3, :3] = data.world_from_camera(yaw, pitch, roll).transpose(0, 2, 1)  # R = R_wc^T
    E[:, :3, 3] = -np.einsum("fij,fj->fi", E[:, :3, :3], centres)  # t = -R c
    return E


def render_clip(seed, frames, height, width):
    """A room of data.py's renderer (data.sample_room: the seed's first draw, as in data.render_sequence) filmed
    along `clip_poses` -> data.SyntheticSequence of `frames` frames at height x width."""
    rng = np.random.default_rng(seed)
    room = data.sample_room(rng)
    E = clip_poses(rng, room.size, frames)  # (F,4,4)
    K = data.synthetic_intrinsics(height, width)
    views = [data.render_frame(room, E[i], K, height, width) for i in range(frames)]
    return data.SyntheticSequence(np.stack([rgb for rgb, _ in views]), np.stack([depth for _, depth in views]), E, K,
                                  room.size.copy())


def run_command(seed, stem, args, flags):
    """A room's clip rendered (`render_clip`), written to <out>/<stem>/<stem>.mp4 at CLIP_FPS and run through
    `train.py --data video` with the flags given -> (the sequence, the run's folder, the keyframes' folder, the
    command's seconds)."""
    height, width = map(int, args.size.split("x"))
    sequence = render_clip(seed, args.frames, height, width)
    out = os.path.join(args.out, stem)
    seconds = run_clip(sequence, out, stem, flags, CLIP_FPS)
    return sequence, os.path.join(out, "runs", stem), os.path.join(out, "videos", stem, stem), seconds


def run_room(k, args, flags):
    """One room through the user's command (`run_command`), then its rows -> ({row: scores}, facts)."""
    seed, stem = [ROOM_SEED, k], f"room_{k}"
    sequence, run_dir, frames_dir, seconds = run_command(seed, stem, args, flags)
    cfg = train.parse_config(["--predict", frames_dir, "--load_weights_folder",
                              train.last_checkpoint(os.path.join(run_dir, "models")), "--out", run_dir])
    names, views, _ = train.cloud_views(train.load_depth_net(cfg, torch.device("cpu")), frames_dir, cfg,
                                        torch.device("cpu"))
    index = {name: i for name, i, _ in data.read_frames_txt(os.path.join(frames_dir, data.FRAMES_TXT))}
    indices = [index[name] for name in names]
    colmap_centres = poses.camera_centres(np.stack([v.E for v in views]))
    gt_centres = poses.camera_centres(sequence.poses[indices])
    to_gt = similarity(colmap_centres, gt_centres)
    fit = colmap_centres * to_gt[0] @ to_gt[1].T + to_gt[2] - gt_centres
    room = data.sample_room(np.random.default_rng(seed))  # render_clip's first draw
    surface = gt_surface(sequence, indices, room)
    size = views[0].depth.shape
    gt_views = [v._replace(depth=cv2.resize(sequence.depths[i], size[::-1], interpolation=cv2.INTER_NEAREST))
                for v, i in zip(views, indices)]
    points = {"trained": poses.read_ply(os.path.join(run_dir, train.CLOUD_NAME))[0]}
    points |= {row: fused_points(views, **options) for row, options in VARIANTS.items()}
    points |= {"GT depth": fused_points(gt_views), "constant": fused_points([v._replace(depth=np.ones(size))
                                                                            for v in views])}
    gt_scale = poses.sparse_depth_scale([v.depth for v in gt_views], [v.sparse for v in gt_views])[0]
    voxel = poses.VOXEL_FRACTION * np.median(np.concatenate([v.sparse[:, 2] for v in views]))
    focal = train.cloud_inputs(frames_dir)[1][0, 0]
    facts = dict(frames=f"{len(names)}/{len(index)}", minutes=seconds / 60, focal_error=focal / sequence.K[0, 0] - 1,
                 centre_fit_m=float(np.sqrt((fit ** 2).sum(1).mean())), voxel_m=voxel * to_gt[0],
                 gt_scale_error=gt_scale * to_gt[0] - 1)  # units per metre x metres per unit
    return {row: score(p, to_gt, room, surface) for row, p in points.items()}, facts


def cell(scores):
    """accuracy / completeness, or the fusion's empty result."""
    return "no point kept" if scores is None else f"{scores['accuracy']:.3f} / {scores['completeness']:.3f}"


def median(results, row, measure):
    """The median of a measure over the rooms where the row kept points."""
    return np.median([r[0][row][measure] for r in results.values() if r[0][row] is not None])


def print_table(results):
    """Markdown: one line per room, then the medians over rooms and where the model beat the constant."""
    rows = list(next(iter(results.values()))[0])
    print("\n| room | keyframes posed/kept | command (min) | focal error | centre fit | GT scale step | voxel | "
          + " | ".join(f"{row}: accuracy (m) / completeness" for row in rows) + " |")
    print("|---" * (7 + len(rows)) + "|")
    for stem, (scores, facts) in results.items():
        print(f"| {stem} | {facts['frames']} | {facts['minutes']:.1f} | {100 * facts['focal_error']:+.1f}% | "
              f"{100 * facts['centre_fit_m']:.1f} cm | {100 * facts['gt_scale_error']:+.1f}% | "
              f"{100 * facts['voxel_m']:.1f} cm | " + " | ".join(cell(scores[row]) for row in rows) + " |")
    print("| median | | | | | | | " + " | ".join(
        f"{median(results, row, 'accuracy'):.3f} / {median(results, row, 'completeness'):.3f}" for row in rows) + " |")
    constant = {stem: scores["constant"] or dict(accuracy=np.inf, completeness=0.0)
                for stem, (scores, _) in results.items()}
    beaten = [stem for stem, (scores, _) in results.items()
              if scores["trained"]["accuracy"] < constant[stem]["accuracy"]
              and scores["trained"]["completeness"] > constant[stem]["completeness"]]
    print(f"\nthe trained model beats the constant on both in {len(beaten)} of {len(results)} rooms")


def rooms_table(args, flags):
    """Rooms 0 .. rooms-1, the table printed after each; a clip the command cannot train on (COLMAP registers too
    little of it, as a user's video can) is named with its error and left out of the table."""
    results, failed = {}, []
    for k in range(args.rooms):
        try:
            results[f"room_{k}"] = run_room(k, args, flags)
        except SystemExit as error:
            failed.append(f"room_{k}")
            print(f"room_{k} left out: {error}", flush=True)
            continue
        print_table(results)
    print(f"rooms scored: {len(results)} of {args.rooms}" + (f"; left out: {', '.join(failed)}" if failed else ""))


def write_clip(root, height, width):
    """A 15 s clip's frame folder with its COLMAP files, stood in for by the renderer's GT: CLIP_FRAMES frames at
    height x width with their GT depth (data.write_sequence), their GT poses in a unit CLIP_UNIT x the metre, the
    GT intrinsics, CLIP_POINTS pixels per frame at their GT depth -> the frame folder."""
    frames_dir = os.path.join(root, "room")
    out_dir = poses.scene_output_dir(root, "room")
    if poses.read_summary(out_dir) is not None:
        return frames_dir
    sequence = data.render_sequence([CLIP_SEED, 0], CLIP_FRAMES, height, width)
    data.write_sequence(pathlib.Path(frames_dir), sequence)
    rng = np.random.default_rng(CLIP_SEED)
    table, sparse = {}, {}
    for index, (depth, E) in enumerate(zip(sequence.depths, sequence.poses)):
        name = data.image_name(index)
        table[name] = np.vstack([np.hstack([E[:3, :3], CLIP_UNIT * E[:3, 3:]]), E[3:]])
        u, v = rng.integers(0, width, CLIP_POINTS), rng.integers(0, height, CLIP_POINTS)
        sparse[name] = np.column_stack([u, v, CLIP_UNIT * depth[v, u]])
    K = sequence.K
    poses.write_intrinsics_txt(os.path.join(out_dir, poses.INTRINSICS_NAME), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    poses.write_sparse_depths(os.path.join(out_dir, poses.SPARSE_NAME), sparse)
    poses.save_sequence(out_dir, table, {"registered": True, "frames": CLIP_FRAMES, "frames_registered": CLIP_FRAMES,
                                         "source": "the renderer's GT, standing in for COLMAP"})
    return frames_dir


def fuse_gt(frames_dir, size, out):
    """--clip's fusion alone, in a fresh process: the GT depth maps resized to (H,W) through poses.fuse_depths, the
    PLY and the picture, as train.run_cloud writes them; prints the time, the pixels kept and the peak memory."""
    torch.set_num_threads(1)
    table, K, sparse = train.cloud_inputs(frames_dir)
    names = poses.list_frames(frames_dir)
    views = []
    for name in names:
        rgb = data.read_image(os.path.join(frames_dir, name))  # (H0,W0,3)
        depth = data.read_depth_png(os.path.join(frames_dir, "depth", os.path.splitext(name)[0] + ".png"))
        small, depth = (cv2.resize(x, size[::-1], interpolation=cv2.INTER_AREA if x is rgb else cv2.INTER_NEAREST)
                        for x in (rgb, depth))  # (H,W,3), (H,W)
        views.append(train.depth_view(small, depth.astype(np.float64), K, table[name], sparse[name], rgb.shape[:2]))
    start = time.time()
    cloud = poses.fuse_depths(views)
    fused = time.time() - start
    os.makedirs(out, exist_ok=True)
    poses.write_ply(os.path.join(out, train.CLOUD_NAME), cloud.points, cloud.colours)
    train.plot_cloud(cloud, views, names[0], os.path.join(out, train.CLOUD_PICTURE))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    print(f"{size[0]}x{size[1]} depth maps: {len(views)} frames, {cloud.pixels} pixels -> {len(cloud.points)} points; "
          f"fuse_depths {fused:.1f} s, with the PLY and the picture {time.time() - start:.1f} s; peak memory "
          f"{peak_mb:.0f} MB\n  {train.cloud_report(cloud)[1]}", flush=True)


def clip(args):
    """--clip: the fusion of a 15 s clip (`write_clip`) at each --depth_sizes, each in a fresh process (`fuse_gt`),
    which prints its time, the pixels kept and the peak memory."""
    height, width = map(int, args.size.split("x"))
    frames_dir = write_clip(os.path.join(args.out, "clip"), height, width)
    for size in args.depth_sizes:
        process = multiprocessing.get_context("spawn").Process(
            target=fuse_gt, args=(frames_dir, tuple(map(int, size.split("x"))), os.path.join(args.out, f"gt_{size}")))
        process.start()
        process.join()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", help="a models/weights_N folder of a synthetic run, fine-tuned on each room")
    parser.add_argument("--rooms", type=int, default=5, help="rooms rendered and scored")
    parser.add_argument("--frames", type=int, default=CLIP_FPS * CLIP_SECONDS,
                        help=f"frames of each room's clip, at {CLIP_FPS} fps")
    parser.add_argument("--clip", action="store_true", help="time the fusion of a 15 s clip instead")
    parser.add_argument("--size", help="rendered HxW (default: 256x320, --clip 128x192)")
    parser.add_argument("--depth_sizes", nargs="*", default=["64x96", "256x320"],
                        help="--clip: HxW of the GT depth maps fused without a network")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    parser.add_argument("flags", nargs="*", help="train.py flags, after -- (default: --cpu --load_weights_folder W)")
    args = parser.parse_args(argv)
    args.out = args.out or tempfile.mkdtemp(prefix="cloud_")
    args.size = args.size or ("128x192" if args.clip else "256x320")
    print(f"working folder {args.out}", flush=True)
    torch.set_num_threads(1)  # the fusion is NumPy's; the depth network is small
    if args.clip:
        clip(args)
    elif args.weights:
        rooms_table(args, args.flags or ["--cpu", "--load_weights_folder", args.weights])
    else:
        parser.error("--weights W is needed to score the rooms")


if __name__ == "__main__":
    main()
