"""Optim_R's residual PoseNet (Zhao et al., "GasMono", ICCV 2023, Sec. 3.1.2) trained alone at AdamW rates and
budgets other than notebook 06's, through the notebook's own code (notebooks/tutorial.py: the depth held at the
renderer's GT, T* = [R_cp | k t_cp] with the GT scale k, the coarse rotations turned by --coarse_rotation_noise_deg).
Measured: the composed T_r T*'s rotation error against GT beside the coarse one, and T_r's own rotation. Numbers:
benchmarks/residual_posenet_results.json (notebook 06 reads it). From the repository root:
    python -m benchmarks.isolated --runs 1e-3:240 1e-2:160
"""
import argparse
import os
import time

import numpy as np
import torch

import train
from benchmarks import provenance
from notebooks import tutorial

RESIDUAL_RESULTS = os.path.join(provenance.REPO, "benchmarks", "residual_posenet_results.json")


def residual_curve(rate, steps, seed=0, noise_deg=1.0, measured=40, **fields):
    """Optim_R's PoseNet trained alone at AdamW `rate` for `steps` batches (train.py's warm-up, x0.9 per epoch)
    on coarse rotations turned by noise_deg -> {rate, steps, seed, noise_deg, seconds, loss, trace (train_residual's),
    coarse, refined, residual: medians of tutorial.rotation_errors over the first `measured` x EVAL_BATCH items'
    pairs}. fields: more Config fields (tutorial.residual_config's)."""
    cfg = tutorial.residual_config(seed, noise_deg=noise_deg, lr_schedule="exponential", pose_learning_rate=rate,
                                   **fields)
    start = time.time()
    pose_net, history, trace = tutorial.train_residual(cfg, steps)
    seconds = time.time() - start
    errors = tutorial.rotation_errors(cfg, pose_net, measured)
    return dict(rate=rate, steps=steps, seed=seed, noise_deg=noise_deg, seconds=seconds, loss=history, trace=trace,
                **{key: float(np.median(values)) for key, values in errors.items()})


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
