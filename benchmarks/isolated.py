"""Optim_R's residual PoseNet (Zhao et al., "GasMono", ICCV 2023, Sec. 3.1.2) trained alone, the rest held at a
known-good state: the depth at the renderer's GT, T* = [R_cp | k t_cp] with the GT scale k (train.py's
--coarse_scale_oracle) and the coarse rotations turned by --coarse_rotation_noise_deg. Measured: the composed
T_r T*'s rotation error against GT (`rotation_errors`) beside the coarse one, at AdamW rates and budgets other than
notebook 06's (which imports these functions, as notebooks/tutorial.py does the shared ones). GT depth and poses
train nothing in train.py; here they hold the other parts fixed, and measure. From the repository root:
    python -m benchmarks.isolated --runs 1e-3:240 1e-2:160     # -> benchmarks/residual_posenet_results.json
"""
import argparse
import dataclasses
import os
import time

import numpy as np
import torch
import torch.nn.functional as F

import losses
import poses
import train
from benchmarks import provenance

RESIDUAL_STEPS = 80  # ours: residual-PoseNet batches per run in notebook 06 (about 1.5 min on one shared core)
EVAL_BATCH = 8  # training items per forward pass when measuring
RESIDUAL_RESULTS = os.path.join(provenance.REPO, "benchmarks", "residual_posenet_results.json")


def gt_depth(batch, size):
    """The renderer's depth of the target frames, nearest-sampled to the network size: (B,1,H0,W0) -> (B,1,H,W) m."""
    return F.interpolate(batch["depth_gt"], size, mode="nearest")


def reconstruction(pairs, depth, T, cfg):
    """Eq. 5 with the auto-mask: mean over pixels of the min over sources (and unwarped sources) of Eq. 4 -> ()."""
    return losses.min_reprojection(train.reprojection_errors(pairs, depth, T, cfg), pairs.identity)[0].mean()


def train_alone(run, cfg, loss_fn, steps):
    """`steps` AdamW batches of loss_fn(pairs, batch) -> () over train.training_set's items, with train.py's
    optimiser, learning-rate schedule (train.set_learning_rates) and shuffling (train.train_loader); only the
    networks loss_fn uses get a gradient. Returns the loss of every batch."""
    cfg = dataclasses.replace(cfg, max_steps=steps)
    dataset = train.training_set(cfg, train.PRESETS[cfg.preset])
    history = []
    while run.step < steps:
        loader = train.train_loader(dataset, cfg, run.epoch, 0, 1)
        for batch in loader:
            train.set_learning_rates(run, cfg, len(loader))
            loss = loss_fn(train.make_pairs(batch, torch.device("cpu")), batch)
            run.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            run.optimizer.step()
            history.append(loss.item())
            run.step += 1
            if run.step >= steps:
                break
        run.epoch += 1
    return history


def measured_batches(cfg):
    """The training items in fixed order, EVAL_BATCH at a time (colour augmentation as in training)."""
    dataset = train.training_set(cfg, train.PRESETS[cfg.preset])
    return torch.utils.data.DataLoader(dataset, batch_size=EVAL_BATCH)


RESIDUAL_PRESET = train.Preset("R_cp, k t_cp (GT scale) + Optim_R", mpvit=False, rotation="coarse",
                               translation="coarse", optim_R=True)  # ours: row l without AlignNet


def residual_config(seed=0, noise_deg=1.0, **fields):
    """train.Config of row b's items (coarse poses) with the translations at the GT scale in metres
    (--coarse_scale_oracle, --coarse_depth 0) and the coarse rotations turned by noise_deg; one torch thread."""
    return train.make_config(dict(preset="b", seed=seed, coarse_depth=0.0, coarse_scale_oracle=True,
                                  coarse_rotation_noise_deg=noise_deg, threads=1, **fields))


def refined_pose(pose_net, pairs, batch):
    """T_r T* of Optim_R (train.residual_pose) with T* = T_cp and I~_t warped with the GT depth -> (S*B,4,4)."""
    warped = train.warp_sources(pairs, gt_depth(batch, pairs.target.shape[-2:]), pairs.T_cp)  # (S*B,3,H,W)
    return train.residual_pose(pose_net, warped, pairs.target_rep, pairs.T_cp)


def residual_loss(pose_net, cfg, trace=None):
    """loss_fn of the residual PoseNet alone: Eq. 5 with T_r T* and the GT depth. With `trace` ({"residual": [],
    "refined": []}), each batch also appends the medians over its pairs of T_r's own rotation angle and of T_r T*'s
    rotation error against GT, in degrees, as the network is in training."""
    def loss_fn(pairs, batch):
        T_R = refined_pose(pose_net, pairs, batch)  # (S*B,4,4)
        if trace is not None:
            R, R_gt = T_R[:, :3, :3].detach().double(), batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)[:, :3, :3]
            trace["residual"].append(poses.rotation_error_deg(R, pairs.T_cp[:, :3, :3].double()).median().item())
            trace["refined"].append(poses.rotation_error_deg(R, R_gt.double()).median().item())
        return reconstruction(pairs, gt_depth(batch, pairs.target.shape[-2:]), T_R, cfg)
    return loss_fn


def train_residual(cfg, steps=RESIDUAL_STEPS):
    """Optim_R's PoseNet (zero-initialised last layer: T_r = I at the start) trained alone -> (PoseNet, losses,
    trace: per batch, the median rotation of T_r and of T_r T*'s error against GT, residual_loss's)."""
    train.prepare_data(cfg, RESIDUAL_PRESET)
    run = train.build_run(cfg, RESIDUAL_PRESET, torch.device("cpu"), 1)  # seeded
    trace = {"residual": [], "refined": []}
    history = train_alone(run, cfg, residual_loss(run.nets["pose"], cfg, trace), steps)
    return run.nets["pose"], history, trace


def residual_curve(rate, steps, seed=0, noise_deg=1.0, measured=40, **fields):
    """Optim_R's PoseNet trained alone at AdamW `rate` for `steps` batches (train.py's warm-up, x0.9 per epoch)
    on coarse rotations turned by noise_deg -> {rate, steps, seed, noise_deg, seconds, loss, trace (train_residual's),
    coarse, refined, residual: medians of rotation_errors over the first `measured` x EVAL_BATCH items' pairs}.
    fields: more Config fields (residual_config's)."""
    cfg = residual_config(seed, noise_deg=noise_deg, lr_schedule="exponential", pose_learning_rate=rate, **fields)
    start = time.time()
    pose_net, history, trace = train_residual(cfg, steps)
    seconds = time.time() - start
    errors = rotation_errors(cfg, pose_net, measured)
    return dict(rate=rate, steps=steps, seed=seed, noise_deg=noise_deg, seconds=seconds, loss=history, trace=trace,
                **{key: float(np.median(values)) for key, values in errors.items()})


@torch.no_grad()
def rotation_errors(cfg, pose_net=None, max_batches=None):
    """Relative-rotation error against GT (deg) of the training pairs (the first max_batches x EVAL_BATCH items,
    default all), source-major as benchmarks.learning.rotation_errors: {"coarse": R_cp (noise included),
    "refined": T_r T*'s, "residual": T_r's own rotation angle}."""
    out = {"coarse": [], "refined": [], "residual": []}
    for index, batch in enumerate(measured_batches(cfg)):
        if index == max_batches:
            break
        pairs = train.make_pairs(batch, torch.device("cpu"))
        R_gt = batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)[:, :3, :3].double()  # (S*B,3,3)
        out["coarse"].append(poses.rotation_error_deg(pairs.T_cp[:, :3, :3].double(), R_gt))
        if pose_net is not None:
            T_R = refined_pose(pose_net.eval(), pairs, batch)  # (S*B,4,4)
            out["refined"].append(poses.rotation_error_deg(T_R[:, :3, :3].double(), R_gt))
            out["residual"].append(poses.rotation_error_deg(T_R[:, :3, :3].double(), pairs.T_cp[:, :3, :3].double()))
    return {key: torch.cat(values).numpy() for key, values in out.items() if values}


def main(argv=None):
    """The residual PoseNet alone at other rates and budgets than notebook 06's: one residual_curve per
    RATE:STEPS, written to --out (JSON, a list) with the command and the CPU."""
    parser = argparse.ArgumentParser(description="Optim_R's residual PoseNet trained alone on GT depth against "
                                                 "injected rotation noise, at several AdamW rates and budgets")
    parser.add_argument("--runs", nargs="+", default=["1e-3:240", "1e-2:160"], help="RATE:STEPS per run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise_deg", type=float, default=1.0)
    parser.add_argument("--out", default=RESIDUAL_RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    command = provenance.command_line("isolated", argv)
    results = []
    for run in args.runs:
        rate, steps = run.split(":")
        results.append(dict(residual_curve(float(rate), int(steps), args.seed, args.noise_deg), command=command,
                            machine=provenance.machine()))
        print(f"rate {rate}, {steps} batches: median rotation error {results[-1]['coarse']:.3f} deg coarse, "
              f"{results[-1]['refined']:.3f} deg with T_r; T_r's own {results[-1]['residual']:.4f} deg", flush=True)
        train.write_json(args.out, results)


if __name__ == "__main__":
    main()
