"""Why row a of Table 1 (Monodepth2: PoseNet predicts R and t; Zhao et al., "GasMono", ICCV 2023, Sec. 3.1) ends
at the constant depth map on the main job's rooms: a diagnostic that trains PoseNet alone, through row a's own
pose path (`train.estimate_pose`) and Eq. 1's warp with Eq. 4-5's auto-masked minimum reprojection
(`train.reprojection_errors`, `losses.min_reprojection`), with the depth held fixed at
  * the renderer's GT depth (metres): can PoseNet learn these rooms' poses at all, given the right depth?
  * a flat depth map (the collapsed depth net's answer): how much of the photometric loss does a PoseNet explain
    with no depth at all? Rotation moves every pixel alike at any depth; only translation needs depth (parallax).
and the rooms' image motion split into what rotation and what translation cause (from GT depth and poses).
Measured on the training pairs against GT: median rotation error and translation-direction error, beside the
error of predicting no motion at all. GT is used for these measurements and as the held depth, never elsewhere.

Usage, from the repository root:
    python -m benchmarks.posenet_alone        # writes benchmarks/posenet_alone_results.md and .json
"""
import argparse
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

try:
    import losses
    import poses
    import train
    from benchmarks import learning, provenance
except ModuleNotFoundError as error:  # `python benchmarks/posenet_alone.py` puts benchmarks/, not the repo, on the path
    raise SystemExit(f"benchmarks/posenet_alone.py: cannot import the modules ({error}); run it from the repository "
                     f"root as `python -m benchmarks.posenet_alone`") from error

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS_FILE = os.path.join(REPO, "benchmarks", "posenet_alone_results.md")
STEPS = 360  # ours: 3 epochs of the main job's 960 items at batch 8, row a's budget at the CPU setting
EVAL_ITEMS = 240  # ours: training items whose pairs are scored against GT (a quarter of them)
DEPTHS = ("gt", "flat")
FLAT_DEPTH = 1.0  # ours: metres; any constant does (it only scales the PoseNet's translation)
RATES = (1e-4, 1e-3)  # AdamW: the authors' PoseNet rate and the CPU setting's


def held_depth(batch, kind, size):
    """(B,1,H,W) depth at the network size: GT (nearest, in metres) or FLAT_DEPTH everywhere."""
    gt = F.interpolate(batch["depth_gt"].float(), size, mode="nearest")  # (B,1,H,W)
    return gt.clamp(min=1e-3) if kind == "gt" else torch.full_like(gt, FLAT_DEPTH)


def gt_pose(batch):
    """(S*B,4,4) GT T_{t->s}, source-major as train.make_pairs."""
    return batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4).float()


@torch.no_grad()
def pose_errors(pose_net, dataset, cfg):
    """Median rotation and translation-direction errors (deg) of PoseNet's T_{t->s} against GT, and of no motion
    (the identity) for rotation, over the first EVAL_ITEMS training items' pairs."""
    pose_net.eval()
    batch = torch.utils.data.default_collate([dataset[i] for i in range(min(EVAL_ITEMS, len(dataset)))])
    pairs = train.make_pairs(batch, torch.device("cpu"))
    T, _ = train.estimate_pose({"pose": pose_net}, train.PRESETS["a"], pairs)  # (S*B,4,4)
    T_gt = gt_pose(batch)
    pose_net.train()
    rotation = poses.rotation_error_deg(T[:, :3, :3].double(), T_gt[:, :3, :3].double())
    direction = poses.translation_direction_error_deg(T[:, :3, 3].double(), T_gt[:, :3, 3].double())
    still = poses.rotation_error_deg(torch.eye(3, dtype=torch.float64).expand(len(T_gt), 3, 3),
                                     T_gt[:, :3, :3].double())
    return dict(rotation=float(rotation.median()), direction=float(direction.median()), still=float(still.median()))


def train_posenet(cfg, kind, rate, seed):
    """PoseNet alone for STEPS batches at AdamW `rate` with the depth held at `kind` -> the loss curve and the pose
    errors before and after."""
    train.seed_everything(seed)
    preset = train.PRESETS["a"]
    pose_net = train.build_nets(cfg, preset)["pose"]
    optimizer = torch.optim.AdamW(pose_net.parameters(), lr=rate, weight_decay=cfg.weight_decay)
    dataset = train.training_set(cfg, preset)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True)
    before, curve, step = pose_errors(pose_net, dataset, cfg), [], 0
    while step < STEPS:
        for batch in loader:
            pairs = train.make_pairs(batch, torch.device("cpu"))
            T, _ = train.estimate_pose({"pose": pose_net}, preset, pairs)  # (S*B,4,4)
            err = train.reprojection_errors(pairs, held_depth(batch, kind, pairs.target.shape[-2:]), T, cfg)
            loss = losses.min_reprojection(err, pairs.identity)[0].mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            curve.append(loss.item())
            step += 1
            if step == STEPS:
                break
    return dict(depth=kind, rate=rate, seed=seed, before=before, after=pose_errors(pose_net, dataset, cfg),
                loss_first=float(np.mean(curve[:20])), loss_last=float(np.mean(curve[-20:])))


@torch.no_grad()
def image_motion(cfg):
    """Mean image motion (px at the network size) of the training pairs: all of it (GT depth and pose), the part
    rotation causes (the pose without translation: the same at every depth), and translation's parallax."""
    dataset = train.training_set(cfg, train.PRESETS["a"])
    batch = torch.utils.data.default_collate([dataset[i] for i in range(min(EVAL_ITEMS, len(dataset)))])
    pairs = train.make_pairs(batch, torch.device("cpu"))
    H, W = pairs.target.shape[-2:]
    points = poses.backproject(held_depth(batch, "gt", (H, W)).repeat(2, 1, 1, 1), pairs.inv_K)  # (S*B,4,H*W)
    T = gt_pose(batch)
    rotation_only = T.clone()
    rotation_only[:, :3, 3] = 0
    size = torch.tensor([W - 1, H - 1]) / 2
    grid = {name: poses.project(points, pairs.K, pose, H, W) * size for name, pose in
            (("full", T), ("rotation", rotation_only), ("still", torch.eye(4).expand_as(T)))}  # (S*B,H,W,2) px
    motion = lambda a, b: float((grid[a] - grid[b]).norm(dim=-1).mean())  # noqa: E731
    return dict(total=motion("full", "still"), rotation=motion("rotation", "still"),
                parallax=motion("full", "rotation"))


def write_results(path, results, motion, command, seconds):
    lines = ["# PoseNet alone: can row a's pose path learn these rooms?", "",
             f"Command: `{command}` ({seconds / 60:.1f} min, one torch thread, {provenance.machine()}). "
             f"PoseNet (row a's, Monodepth2's) trained alone for {STEPS} batches of {results[0]['batch']} on the "
             f"main job's training rooms with the depth held fixed; errors: medians over the pairs of the first "
             f"{EVAL_ITEMS} training items against GT. 'still': the rotation error of predicting no motion.", "",
             f"Image motion of those pairs at {results[0]['size']}: {motion['total']:.2f} px in all, "
             f"{motion['rotation']:.2f} px from rotation alone, {motion['parallax']:.2f} px of translation parallax "
             f"(the only part depth can explain).", "",
             "| held depth | AdamW rate | seed | rotation err before | after | still | t-direction err before | "
             "after | photometric loss first 20 | last 20 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['depth']} | {r['rate']:g} | {r['seed']} | {r['before']['rotation']:.2f} | "
                     f"{r['after']['rotation']:.2f} | {r['after']['still']:.2f} | {r['before']['direction']:.1f} | "
                     f"{r['after']['direction']:.1f} | {r['loss_first']:.4f} | {r['loss_last']:.4f} |")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.time()
    cfg = learning.job_config(("a", "a", 0, os.path.join("runs", "posenet_alone"), dict(learning.PINNED)))
    learning.benchmark_data(cfg.data_path)
    motion = image_motion(cfg)
    print(motion, flush=True)
    results = []
    for seed in args.seeds:
        for kind, rate in [("gt", r) for r in RATES] + [("flat", r) for r in RATES]:
            result = train_posenet(cfg, kind, rate, seed)
            results.append(dict(result, batch=cfg.batch_size, size=f"{cfg.width}x{cfg.height}"))
            print(result, flush=True)
    train.write_json(os.path.splitext(RESULTS_FILE)[0] + ".json", dict(motion=motion, results=results))
    write_results(RESULTS_FILE, results, motion, "python -m benchmarks.posenet_alone " + " ".join(
        sys.argv[1:] if argv is None else argv), time.time() - start)


if __name__ == "__main__":
    main()
