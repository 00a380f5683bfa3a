"""Point clouds of rendered rooms against their true surfaces, through the fusion of `train.py --cloud`
(train.cloud_views, poses.fuse_depths): the cloud of a trained model's depth, of the GT depth (the floor: what
COLMAP's poses and the fusion allow) and of a constant depth map (the ceiling to beat).

Rooms: the held-out test rooms of the main job's data (data/synthetic, 128x192, 12 frames; the model never trained
on them), each run through COLMAP as the video command does (poses.folder_poses, the focal estimated; cached in
<out>/rooms/colmap/<room>/). Every depth source goes through the same fusion at the network size, one scale per
room (the median ratio of COLMAP's points' depths to the depth at their pixels). To score a cloud, it is taken from
COLMAP's frame into the GT frame by the similarity (scale, rotation, translation) that best maps COLMAP's camera
centres onto the GT ones (`similarity`: Umeyama 1991, least squares); then
  accuracy      the median distance (m) from the cloud's points to the room's true surface: the faces of its boxes
                (data.Room, drawn again from the room's seed), computed exactly (`distance_to_room`);
  completeness  the share of the GT surface points (the GT depth maps of the registered frames at their stored
                size, back-projected with the GT poses, thinned to GT_VOXEL_M; SURFACE_SAMPLES of them drawn at
                random) within COMPLETE_WITHIN_M of the cloud.

`--clip` times the fusion of a 15 s clip instead (`write_clip`: 150 frames of a rendered room, the renderer's GT
standing in for COLMAP's files, as the fusion is what is timed): alone, on constant depth maps of each --depth_sizes
(`fuse_constant`), then by train.run_cloud per --weights; each in a fresh process that prints its time and peak
memory.

Run from the repository root:
    python -m benchmarks.cloud --weights runs/synthetic_o/models/weights_0 [--rooms 5] [--out DIR]
    python -m benchmarks.cloud --clip [--depth_sizes 64x96 256x320] [--weights W ...] [--size 128x192] [--out DIR]
"""
import argparse
import multiprocessing
import os
import resource
import tempfile
import time

import cv2
import numpy as np
import torch

import data
import poses
import train

COMPLETE_WITHIN_M = 0.05  # completeness: a GT surface point within 5 cm of the cloud is covered
GT_VOXEL_M = 0.01  # the GT surface points are thinned to 1 cm, so that no view's overlap weighs more
SURFACE_SAMPLES = 20000  # of them, completeness counts this many drawn at random: a standard error under 0.4%
ON_SURFACE_M = 0.005  # a check of the reference: GT depth back-projected with GT poses lies on data.Room's faces
NEAREST_ENTRIES = 2 ** 23  # distances per torch.cdist call: 64 MB in float64
CLIP_FRAMES = 150  # --clip: 15 s at 10 fps, every frame a keyframe (a handheld 15 s clip kept 100-200 here)
CLIP_SEED = 7  # --clip: the room rendered
CLIP_UNIT = 2.5  # --clip: units per metre of the GT poses standing in for COLMAP's (an arbitrary unit)
CLIP_POINTS = 400  # --clip: COLMAP-like points per frame (COLMAP triangulated 60-90 per 128x192 frame here)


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


def nearest_distance(queries, points):
    """Distance (N,) from each query (N,3) to its nearest point of `points` (M,3), exact: torch.cdist over chunks of
    queries holding at most NEAREST_ENTRIES distances each."""
    reference = torch.from_numpy(np.asarray(points, dtype=np.float64))  # (M,3)
    queries = np.asarray(queries, dtype=np.float64)  # (N,3)
    chunks = np.array_split(queries, max(1, len(queries) * len(points) // NEAREST_ENTRIES))
    return np.concatenate([torch.cdist(torch.from_numpy(chunk), reference).min(1).values.numpy() for chunk in chunks])


def room_seed(scene):
    """The renderer's seed of a room of the main job's data: scene_<i> is drawn from [SYNTHETIC_RENDER seed, i]."""
    return [train.SYNTHETIC_RENDER["seed"], int(scene.split("_")[1])]


def registered_room(data_path, scene, rooms_dir):
    """COLMAP on a room's frames, as the video command runs it (focal estimated), cached: <rooms_dir>/<scene>/ links
    to the frames, <rooms_dir>/colmap/<scene>/ gets COLMAP's files -> the frame folder, or None when COLMAP cannot
    register the room."""
    frames_dir = os.path.join(rooms_dir, scene)
    os.makedirs(frames_dir, exist_ok=True)
    source = os.path.join(data_path, scene)
    for name in poses.list_frames(source):
        if not os.path.exists(os.path.join(frames_dir, name)):
            os.symlink(os.path.abspath(os.path.join(source, name)), os.path.join(frames_dir, name))
    out_dir = poses.scene_output_dir(rooms_dir, scene)
    summary = poses.read_summary(out_dir)
    if summary is None:
        try:
            _, summary = poses.folder_poses(frames_dir, out_dir, None, poses.ColmapOptions(num_threads=1))
        except poses.ColmapFailure as failure:
            summary = failure.summary
    return frames_dir if summary["registered"] else None


def gt_surface(data_path, scene, names, room):
    """The GT surface points (N,3) metres of a room: the GT depth of the frames `names` at their stored size,
    back-projected with the GT poses and intrinsics, thinned to GT_VOXEL_M, SURFACE_SAMPLES of them drawn at random.
    Checked against the reference first: every back-projected point lies within ON_SURFACE_M of data.Room's faces."""
    scene_dir = os.path.join(data_path, scene)
    gt = poses.read_poses_txt(os.path.join(scene_dir, "poses_gt.txt"))
    K = data.scene_K_from_txt(scene_dir, None)
    parts = []
    for name in names:
        depth = data.read_depth_png(os.path.join(scene_dir, "depth", os.path.splitext(name)[0] + ".png"))
        parts.append(poses.depth_to_world(depth, K, gt[name])[depth.reshape(-1) > 0])
    points = np.concatenate(parts)
    off = distance_to_room(points, room).max()
    if off > ON_SURFACE_M:
        raise SystemExit(f"{scene}: its GT depth lies up to {off:.3f} m off data.Room's faces: not the room drawn "
                         f"from seed {room_seed(scene)}")
    surface = poses.voxel_thin(points, np.zeros_like(points), GT_VOXEL_M)[0]  # (M,3)
    if len(surface) <= SURFACE_SAMPLES:
        return surface
    return surface[np.random.default_rng(0).choice(len(surface), SURFACE_SAMPLES, replace=False)]


def score(cloud, to_gt, room, surface):
    """accuracy (m) and completeness of a Cloud in COLMAP's frame, taken to the GT frame by (s, R, t)."""
    s, R, t = to_gt
    points = s * cloud.points.astype(np.float64) @ R.T + t  # (N,3) metres
    covered = nearest_distance(surface, points) <= COMPLETE_WITHIN_M
    return dict(accuracy=float(np.median(distance_to_room(points, room))), completeness=float(covered.mean()),
                points=len(points))


def room_rows(data_path, scene, frames_dir, cfg, depth_net):
    """The clouds of one room (trained, trained without the edge mask, GT depth, constant) -> {row: scores} and the
    room's facts (frames, focal error, camera-centre fit)."""
    names, views, skipped = train.cloud_views(depth_net, frames_dir, cfg, torch.device("cpu"))
    scene_dir = os.path.join(data_path, scene)
    gt_poses = poses.read_poses_txt(os.path.join(scene_dir, "poses_gt.txt"))
    colmap_centres = poses.camera_centres(np.stack([v.E for v in views]))
    gt_centres = poses.camera_centres(np.stack([gt_poses[n] for n in names]))
    to_gt = similarity(colmap_centres, gt_centres)
    fit = colmap_centres * to_gt[0] @ to_gt[1].T + to_gt[2] - gt_centres
    room = data.sample_room(np.random.default_rng(room_seed(scene)))
    surface = gt_surface(data_path, scene, names, room)
    size = views[0].depth.shape
    gt_depths = [cv2.resize(data.read_depth_png(os.path.join(scene_dir, "depth", os.path.splitext(n)[0] + ".png")),
                            size[::-1], interpolation=cv2.INTER_NEAREST).astype(np.float64) for n in names]
    clouds = {"trained": poses.fuse_depths(views),
              "trained, no edge mask": poses.fuse_depths(views, max_incidence_deg=90),
              "GT depth": poses.fuse_depths([v._replace(depth=d) for v, d in zip(views, gt_depths)]),
              "constant": poses.fuse_depths([v._replace(depth=np.ones(size)) for v in views])}
    focal = poses.read_intrinsics_txt(os.path.join(poses.scene_output_dir(os.path.dirname(frames_dir), scene),
                                                   poses.INTRINSICS_NAME))[0]
    facts = dict(frames=f"{len(names)}/{len(names) + len(skipped)}",
                 focal_error=focal / data.scene_K_from_txt(scene_dir, None)[0, 0] - 1,
                 centre_fit_m=float(np.sqrt((fit ** 2).sum(1).mean())), voxel_m=clouds["trained"].voxel * to_gt[0],
                 gt_scale_error=clouds["GT depth"].scale * to_gt[0] - 1)  # units per metre x metres per unit
    return {row: score(cloud, to_gt, room, surface) for row, cloud in clouds.items()}, facts


def rooms_table(args):
    """--rooms: the table of every row over the first `rooms` test rooms COLMAP registers."""
    rooms_dir = os.path.join(args.out, "rooms")
    scenes = sorted({scene for scene, _, _ in data.read_split(os.path.join(args.data_path, "test_files.txt"))})
    results = {}
    for scene in scenes:
        if len(results) == args.rooms:
            break
        frames_dir = registered_room(args.data_path, scene, rooms_dir)
        if frames_dir is None:
            print(f"{scene}: COLMAP could not register it ({poses.scene_output_dir(rooms_dir, scene)}); next room")
            continue
        cfg = train.parse_config(["--predict", frames_dir, "--load_weights_folder", args.weights[0], "--out",
                                  args.out])
        depth_net = train.load_depth_net(cfg, torch.device("cpu"))
        results[scene] = room_rows(args.data_path, scene, frames_dir, cfg, depth_net)
        rows, facts = results[scene]
        print(f"{scene}: frames {facts['frames']}, focal {100 * facts['focal_error']:+.1f}%, camera centres fit to "
              f"{100 * facts['centre_fit_m']:.1f} cm, GT depth's scale step {100 * facts['gt_scale_error']:+.1f}%, "
              f"voxel {100 * facts['voxel_m']:.1f} cm; " + "; ".join(
                  f"{row} {r['accuracy']:.3f} m / {r['completeness']:.3f}" for row, r in rows.items()), flush=True)
    print_table(results)


def print_table(results):
    """Markdown: one line per room and row, then the medians over rooms and whether the model beat the constant."""
    rows = list(next(iter(results.values()))[0])
    print("\n| room | frames | focal error | centre fit | GT scale step | voxel | " + " | ".join(
        f"{row}: accuracy (m) / completeness" for row in rows) + " |")
    print("|---" * (6 + len(rows)) + "|")
    for scene, (scores, facts) in results.items():
        print(f"| {scene} | {facts['frames']} | {100 * facts['focal_error']:+.1f}% | {100 * facts['centre_fit_m']:.1f}"
              f" cm | {100 * facts['gt_scale_error']:+.1f}% | {100 * facts['voxel_m']:.1f} cm | " + " | ".join(
                  f"{scores[row]['accuracy']:.3f} / {scores[row]['completeness']:.3f}" for row in rows) + " |")
    print("| median | | | | | | " + " | ".join(
        f"{np.median([r[0][row]['accuracy'] for r in results.values()]):.3f} / "
        f"{np.median([r[0][row]['completeness'] for r in results.values()]):.3f}" for row in rows) + " |")
    beaten = [scene for scene, (scores, _) in results.items()
              if scores["trained"]["accuracy"] < scores["constant"]["accuracy"]
              and scores["trained"]["completeness"] > scores["constant"]["completeness"]]
    print(f"\nthe trained model beats the constant on both in {len(beaten)} of {len(results)} rooms")


def fuse_clip(weights, frames_dir, out):
    """--clip's measured step, in a fresh process: train.run_cloud as `train.py --predict FRAMES --cloud` runs it."""
    torch.set_num_threads(2)
    cfg = train.parse_config(["--predict", frames_dir, "--load_weights_folder", weights, "--out", out])
    train.run_cloud(cfg, torch.device("cpu"), frames_dir, out)


def write_clip(root, height, width):
    """A 15 s clip's frame folder with its COLMAP files, stood in for by the renderer's GT (what is timed is the
    fusion, not COLMAP): CLIP_FRAMES frames of a room at height x width, their GT poses in a unit CLIP_UNIT x the
    metre, the GT intrinsics, CLIP_POINTS pixels per frame at their GT depth -> the frame folder."""
    frames_dir = os.path.join(root, "room")
    out_dir = poses.scene_output_dir(root, "room")
    if poses.read_summary(out_dir) is not None:
        return frames_dir
    sequence = data.render_sequence([CLIP_SEED, 0], CLIP_FRAMES, height, width)
    os.makedirs(frames_dir, exist_ok=True)
    rng = np.random.default_rng(CLIP_SEED)
    table, sparse = {}, {}
    for index, (rgb, depth, E) in enumerate(zip(sequence.images, sequence.depths, sequence.poses)):
        name = data.image_name(index)
        data.write_image(os.path.join(frames_dir, name), rgb[..., ::-1])
        table[name] = np.vstack([np.hstack([E[:3, :3], CLIP_UNIT * E[:3, 3:]]), E[3:]])
        u, v = rng.integers(0, width, CLIP_POINTS), rng.integers(0, height, CLIP_POINTS)
        sparse[name] = np.column_stack([u, v, CLIP_UNIT * depth[v, u]])
    K = sequence.K
    poses.write_intrinsics_txt(os.path.join(out_dir, poses.INTRINSICS_NAME), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    poses.write_sparse_depths(os.path.join(out_dir, poses.SPARSE_NAME), sparse)
    poses.save_sequence(out_dir, table, {"registered": True, "frames": CLIP_FRAMES, "frames_registered": CLIP_FRAMES,
                                         "source": "the renderer's GT, standing in for COLMAP"})
    return frames_dir


def fuse_constant(frames_dir, size, out):
    """--clip's fusion alone, in a fresh process: constant depth maps of size (H,W) through poses.fuse_depths,
    the PLY and the picture, as train.run_cloud writes them; prints the time and the peak memory."""
    torch.set_num_threads(1)
    table, K, sparse = train.cloud_inputs(frames_dir)
    names = poses.list_frames(frames_dir)
    views = []
    for name in names:
        rgb = data.read_image(os.path.join(frames_dir, name))  # (H0,W0,3)
        small = cv2.resize(rgb, size[::-1], interpolation=cv2.INTER_AREA)  # (H,W,3)
        views.append(train.depth_view(small, np.ones(size), K, table[name], sparse[name], rgb.shape[:2]))
    start = time.time()
    cloud = poses.fuse_depths(views)
    fused = time.time() - start
    os.makedirs(out, exist_ok=True)
    poses.write_ply(os.path.join(out, train.CLOUD_NAME), cloud.points, cloud.colours)
    train.plot_cloud(cloud, views, names[0], os.path.join(out, train.CLOUD_PICTURE))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    print(f"{size[0]}x{size[1]} depth maps: {len(views)} frames, {cloud.pixels} pixels -> {len(cloud.points)} points; "
          f"fuse_depths {fused:.1f} s, with the PLY and the picture {time.time() - start:.1f} s; peak memory "
          f"{peak_mb:.0f} MB", flush=True)


def clip(args):
    """--clip: the fusion of a 15 s clip (`write_clip`) alone at each --depth_sizes (constant depth maps), then by
    each --weights (train.run_cloud, the depth network included), each in a fresh process, which prints its time
    and peak memory."""
    height, width = map(int, args.size.split("x"))
    frames_dir = write_clip(os.path.join(args.out, "clip"), height, width)
    spawn = multiprocessing.get_context("spawn")
    for size in args.depth_sizes:
        process = spawn.Process(target=fuse_constant, args=(frames_dir, tuple(map(int, size.split("x"))),
                                                            os.path.join(args.out, f"constant_{size}")))
        process.start()
        process.join()
    for index, weights in enumerate(args.weights or []):
        process = multiprocessing.get_context("spawn").Process(
            target=fuse_clip, args=(weights, frames_dir, os.path.join(args.out, f"fused_{index}")))
        print(f"{weights}:", flush=True)
        process.start()
        process.join()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", nargs="+", help="a models/weights_N folder of a synthetic run (--clip: none or "
                                                     "more, each timed)")
    parser.add_argument("--data_path", default=train.DATASET_OVERRIDES["synthetic"]["data_path"],
                        help="the main job's rooms (their test rooms are scored)")
    parser.add_argument("--rooms", type=int, default=5, help="test rooms scored (the first ones COLMAP registers)")
    parser.add_argument("--clip", action="store_true", help="time the fusion of a 15 s clip instead")
    parser.add_argument("--size", default="128x192", help="--clip: rendered HxW")
    parser.add_argument("--depth_sizes", nargs="*", default=["64x96", "256x320"],
                        help="--clip: HxW of the constant depth maps fused without a network")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    args = parser.parse_args(argv)
    args.out = args.out or tempfile.mkdtemp(prefix="cloud_")
    print(f"working folder {args.out}", flush=True)
    torch.set_num_threads(1)  # the fusion is NumPy's; the depth network is small
    if args.clip:
        clip(args)
    elif args.weights:
        rooms_table(args)
    else:
        parser.error("--weights W is needed to score the rooms")


if __name__ == "__main__":
    main()
