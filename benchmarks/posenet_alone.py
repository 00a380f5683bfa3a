"""Why row a of Table 1 (Monodepth2: PoseNet predicts R and t; Zhao et al., "GasMono", ICCV 2023) ends at the
constant depth map: PoseNet trained alone through row a's pose path (`train.estimate_pose`) and Eq. 5's
reconstruction, the depth held at the renderer's GT (can PoseNet learn these rooms' poses at all?) or flat (how much
of the loss does rotation explain?), and the rooms' image motion split into rotation's and translation's. Measured on
training pairs against GT: the median rotation and translation-direction errors, beside predicting no motion.

Numbers: benchmarks/posenet_alone_results.md and .json. From the repository root:
    python -m benchmarks.posenet_alone        # 4 conditions (held depth x AdamW rate)
    python -m benchmarks.posenet_alone --conditions gt:1e-4 --steps 2400 --every 240 --results F.md  # a curve
"""
import argparse
import copy
import os
import time

import numpy as np
import torch
import torch.nn.functional as F

import losses
import poses
import train
from benchmarks import learning, provenance

RESULTS_FILE = os.path.join(provenance.REPO, "benchmarks", "posenet_alone_results.md")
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


def measured_pairs(dataset):
    """The first EVAL_ITEMS training items as one batch, and their pairs (train.make_pairs)."""
    batch = torch.utils.data.default_collate([dataset[i] for i in range(min(EVAL_ITEMS, len(dataset)))])
    return batch, train.make_pairs(batch, torch.device("cpu"))


def known_poses(batch):
    """{name: (S*B,4,4) T_{t->s}}: GT, GT rotation without translation, and no motion."""
    T = gt_pose(batch)
    rotation_only = T.clone()
    rotation_only[:, :3, 3] = 0
    return {"GT pose": T, "GT rotation, no translation": rotation_only, "no motion": torch.eye(4).expand_as(T)}


@torch.no_grad()
def pose_errors(pose_net, dataset, cfg):
    """Median errors (deg) of PoseNet's T_{t->s} against GT over the pairs of the first EVAL_ITEMS training items:
    rotation and translation direction in eval mode (BatchNorm's running statistics, as every measurement of a
    trained run), rotation with the batch's own statistics (as in training; a copy, so no running statistic
    moves), the angle PoseNet predicts, and "still": the rotation error of predicting no motion."""
    batch, pairs = measured_pairs(dataset)
    R_gt = gt_pose(batch)[:, :3, :3].double()  # (S*B,3,3)
    eye = torch.eye(3, dtype=torch.float64).expand_as(R_gt)
    T = train.estimate_pose({"pose": pose_net.eval()}, train.PRESETS["a"], pairs)[0].double()  # (S*B,4,4)
    T_batch = train.estimate_pose({"pose": copy.deepcopy(pose_net).train()}, train.PRESETS["a"], pairs)[0].double()
    pose_net.train()
    median = lambda x: float(x.median())  # noqa: E731
    return dict(rotation=median(poses.rotation_error_deg(T[:, :3, :3], R_gt)),
                direction=median(poses.translation_direction_error_deg(T[:, :3, 3], gt_pose(batch)[:, :3, 3].double())),
                rotation_batch_stats=median(poses.rotation_error_deg(T_batch[:, :3, :3], R_gt)),
                predicted=median(poses.rotation_error_deg(T[:, :3, :3], eye)),
                still=median(poses.rotation_error_deg(eye, R_gt)))


def train_posenet(cfg, kind, rate, seed, steps=STEPS, every=0):
    """PoseNet alone for `steps` batches at AdamW `rate` with the depth held at `kind` -> the loss and the pose
    errors before and after, and (every > 0) the pose errors after every `every` batches."""
    train.seed_everything(seed)
    preset = train.PRESETS["a"]
    pose_net = train.build_nets(cfg, preset)["pose"]
    optimizer = torch.optim.AdamW(pose_net.parameters(), lr=rate, weight_decay=cfg.weight_decay)
    dataset = train.training_set(cfg, preset)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True)
    before, curve, errors, step = pose_errors(pose_net, dataset, cfg), [], [], 0
    while step < steps:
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
            if every and step % every == 0:
                errors.append(dict(step=step, loss=float(np.mean(curve[-every:])), **pose_errors(pose_net, dataset, cfg)))
                print(errors[-1], flush=True)
            if step == steps:
                break
    return dict(depth=kind, rate=rate, seed=seed, steps=steps, before=before, after=pose_errors(pose_net, dataset, cfg),
                loss_first=float(np.mean(curve[:20])), loss_last=float(np.mean(curve[-20:])), curve=errors)


@torch.no_grad()
def image_motion(cfg):
    """Mean image motion (px at the network size) of the training pairs: all of it (GT depth and pose), the part
    rotation causes (the pose without translation: the same at every depth), and translation's parallax."""
    batch, pairs = measured_pairs(train.training_set(cfg, train.PRESETS["a"]))
    H, W = pairs.target.shape[-2:]
    points = poses.backproject(held_depth(batch, "gt", (H, W)).repeat(2, 1, 1, 1), pairs.inv_K)  # (S*B,4,H*W)
    size = torch.tensor([W - 1, H - 1]) / 2
    full, rotation, still = (poses.project(points, pairs.K, pose, H, W) * size  # (S*B,H,W,2) px
                             for pose in known_poses(batch).values())
    motion = lambda a, b: float((a - b).norm(dim=-1).mean())  # noqa: E731
    return dict(total=motion(full, still), rotation=motion(rotation, still), parallax=motion(full, rotation))


@torch.no_grad()
def reference_losses(cfg):
    """The auto-masked minimum reprojection loss (Eq. 5) of the first EVAL_ITEMS training items' pairs with the depth
    held at GT or flat and the pose known: GT, GT rotation without translation, or no motion -> {(depth, pose): loss},
    what a PoseNet's loss compares with."""
    batch, pairs = measured_pairs(train.training_set(cfg, train.PRESETS["a"]))
    out = {}
    for kind in DEPTHS:
        depth = held_depth(batch, kind, pairs.target.shape[-2:])  # (B,1,H,W)
        for name, pose in known_poses(batch).items():
            err = train.reprojection_errors(pairs, depth, pose, cfg)  # (B,S,H,W)
            out[f"{kind} depth, {name}"] = float(losses.min_reprojection(err, pairs.identity)[0].mean())
    return out


def write_results(path, results, motion, references, command, seconds):
    lines = ["# PoseNet alone: can row a's pose path learn these rooms?", "",
             f"Command: `{command}` ({seconds / 60:.1f} min, one torch thread, {provenance.machine()}). "
             f"PoseNet (row a's, Monodepth2's) trained alone on the main job's training rooms with the depth held "
             f"fixed, batch {results[0]['batch']} at {results[0]['size']}; errors: medians over the pairs of the "
             f"first {EVAL_ITEMS} training items against GT. 'still': the rotation error of predicting no motion.",
             "", f"Image motion of those pairs: {motion['total']:.2f} px in all, {motion['rotation']:.2f} px from "
             f"rotation alone, {motion['parallax']:.2f} px of translation parallax (the only part depth can "
             f"explain; means of per-pixel displacements, so they do not add up).", "",
             "The same loss with the pose known instead of predicted: " + "; ".join(
                 f"{name} {value:.4f}" for name, value in references.items()) + ".", "",
             "| held depth | AdamW rate | seed | batches | rotation err before | after | after (batch statistics) | "
             "predicted angle | still | t-direction err before | after | photometric loss first 20 | last 20 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['depth']} | {r['rate']:g} | {r['seed']} | {r['steps']} | {r['before']['rotation']:.2f} | "
                     f"{r['after']['rotation']:.2f} | {r['after'].get('rotation_batch_stats', float('nan')):.2f} | "
                     f"{r['after'].get('predicted', float('nan')):.2f} | {r['after']['still']:.2f} | "
                     f"{r['before']['direction']:.1f} | {r['after']['direction']:.1f} | {r['loss_first']:.4f} | "
                     f"{r['loss_last']:.4f} |")
    for r in (r for r in results if r["curve"]):
        lines += ["", f"Learning curve, {r['depth']} depth, AdamW {r['rate']:g}, seed {r['seed']}:", "",
                  "| batches | photometric loss | rotation err | t-direction err |", "|---|---|---|---|"]
        lines += [f"| {c['step']} | {c['loss']:.4f} | {c['rotation']:.2f} | {c['direction']:.1f} |" for c in r["curve"]]
    poses.atomic_write_text(path, "\n".join(lines) + "\n")


def condition(text):
    """`gt:1e-4` -> ("gt", 1e-4)."""
    kind, rate = text.split(":")
    if kind not in DEPTHS:
        raise argparse.ArgumentTypeError(f"{text}: the held depth is one of {DEPTHS}")
    return kind, float(rate)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--conditions", nargs="+", type=condition, default=[(k, r) for k in DEPTHS for r in RATES],
                        help="held depth and AdamW rate, e.g. gt:1e-4 flat:1e-3")
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--every", type=int, default=0, help="pose errors after every this many batches (0: end)")
    parser.add_argument("--results", default=RESULTS_FILE)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.time()
    cfg = learning.job_config(("a", "a", 0, os.path.join("runs", "posenet_alone"), dict(learning.PINNED)))
    learning.benchmark_data(cfg.data_path)
    motion, references = image_motion(cfg), reference_losses(cfg)
    print(motion, references, flush=True)
    results = []
    for seed in args.seeds:
        for kind, rate in args.conditions:
            result = train_posenet(cfg, kind, rate, seed, args.steps, args.every)
            results.append(dict(result, batch=cfg.batch_size, size=f"{cfg.width}x{cfg.height}"))
            print({k: v for k, v in result.items() if k != "curve"}, flush=True)
    train.write_json(os.path.splitext(args.results)[0] + ".json", dict(motion=motion, references=references,
                                                                       results=results))
    write_results(args.results, results, motion, references, provenance.command_line("posenet_alone", argv),
                  time.time() - start)


if __name__ == "__main__":
    main()
