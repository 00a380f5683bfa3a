"""The learning benchmark's supervised yardstick: the depth network of a Table 1 row trained on the renderer's GT
depth with everything else of train.train (items, batches, epochs, train.run_epoch and train.end_epoch, AdamW and its
schedule, checkpoints, evaluation); only the loss differs (`SUPERVISED_LOSS`): Eigen et al.'s (NeurIPS 2014) Eq. 4 at
lambda 1 (0.5 spent the gradient on the metric scale: benchmarks/README.md). A diagnostic, never a setting of train.py.
Its numbers land in the learning benchmark's tables: `python -m benchmarks.learning --rows sup-resnet18 sup-mpvit_tiny`.
"""
import dataclasses
import os

import torch

import train

SILOG_LAMBDA = 1.0  # Eigen et al. 2014, Eq. 4 at lambda 1: scale-invariant, as the median-scaled evaluation


def silog_loss(pred, gt, valid, lam=SILOG_LAMBDA):
    """Eigen et al.'s scale-invariant log error per image over its valid pixels, the batch's mean: pred, gt (B,1,H,W)
    positive depths, valid (B,1,H,W) bool -> scalar. lam = 1: invariant to pred's scale; 0: mean squared log error."""
    # D(y, y*) = 1/n sum_i d_i^2 - lam / n^2 (sum_i d_i)^2,  d_i = log y_i - log y*_i over the n valid pixels
    n = valid.sum(dim=(1, 2, 3))  # (B,)
    if not bool((n > 0).all()):
        raise ValueError("silog_loss: an image has no valid GT pixel")
    d = torch.where(valid, torch.log(pred) - torch.log(gt.where(valid, 1.0)), 0.0)  # (B,1,H,W)
    per_image = d.square().sum(dim=(1, 2, 3)) / n - lam * (d.sum(dim=(1, 2, 3)) / n).square()  # (B,)
    return per_image.mean()


def depth_at_gt(disp, size, cfg):
    """(B,1,h,w) sigmoid disparity of one decoder scale -> (B,1,H0,W0) float64 depth at the GT size, as evaluated."""
    full = train.full_resolution(disp, (cfg.height, cfg.width))  # (B,1,H,W)
    return torch.stack([train.depth_at(d[None], size, cfg) for d in full])[:, None]  # (B,1,H0,W0)


def supervised_loss(disps, depth_gt, cfg):
    """silog_loss on the GT pixels in (min_depth, max_depth), averaged over cfg.scales as train.compute_losses.
    disps: the depth net's 4 x (B,1,h_s,w_s); depth_gt (B,1,H0,W0) metres."""
    valid = (depth_gt > cfg.min_depth) & (depth_gt < cfg.max_depth)  # (B,1,H0,W0)
    gt = depth_gt.double()
    return sum(silog_loss(depth_at_gt(disps[s], gt.shape[-2:], cfg), gt, valid) for s in cfg.scales) / len(cfg.scales)


def target_and_gt(batch, device, cfg):
    """SUPERVISED_LOSS's inputs: a batch's target frames (B,3,H,W) and their GT depth (B,1,H0,W0)."""
    return batch["images"][:, 0].to(device), batch["depth_gt"].to(device)


def supervised_terms(nets, preset, inputs, cfg, best=None, isd_weight=1.0):
    """SUPERVISED_LOSS's compute: supervised_loss of the depth net -> (loss, its logged value, no ISD label)."""
    images, depth_gt = inputs
    loss = supervised_loss(nets["depth"](images), depth_gt, cfg)
    return loss, {"loss": loss.item()}, None


SUPERVISED_LOSS = train.Loss(target_and_gt, supervised_terms)  # train.train_batch / run_epoch's loss_fn


def supervised_set(cfg, preset):
    """train.training_set of the preset (the self-supervised rows' items), checked to carry GT depth."""
    dataset = train.training_set(cfg, preset)
    if "depth_gt" not in dataset[0]:
        raise train.ConfigError(f"{cfg.data_path}: the training frames have no depth/ GT; the supervised "
                                f"yardstick needs it")
    return dataset


def supervised_run(cfg, preset, device):
    """train.build_run of a preset that builds the depth net alone, so nothing else is initialised or optimised."""
    if preset.uses_align or preset.uses_pose:
        raise train.ConfigError(f"preset {cfg.preset} builds AlignNet or PoseNet; the supervised yardstick trains "
                                f"the depth net alone: use a preset of coarse poses only (b, j)")
    return train.build_run(cfg, preset, device, world=1)


def train_supervised(cfg):
    """train.train's run with the supervised loss, in the same run folder layout -> the held-out test metrics with
    their "baselines" (constant depth map, untrained network)."""
    _, world, device = train.init_distributed(cfg)
    if world > 1:
        raise train.ConfigError("the supervised yardstick runs in one process; start it without torchrun")
    preset = train.PRESETS[cfg.preset]
    run_dir = os.path.join(cfg.log_dir, cfg.model_name)
    train.prepare_data(cfg, preset)
    train.move_old_run(run_dir)
    os.makedirs(run_dir, exist_ok=True)
    train.check_eval_splits(cfg)
    train_set = supervised_set(cfg, preset)
    run = supervised_run(cfg, preset, device)
    train.write_json(os.path.join(run_dir, "config.json"), dataclasses.asdict(cfg))
    log = train.JsonLog(os.path.join(run_dir, "log.jsonl"), keep_until_epoch=-1)
    print(f"supervised yardstick: {cfg.depth_net} on GT depth, preset {cfg.preset}'s {len(train_set)} items, "
          f"{cfg.width}x{cfg.height} on {device}; writing {run_dir}", flush=True)
    for run.epoch in range(cfg.num_epochs):
        if train.budget_spent(run, cfg):
            break
        loader = train.train_loader(train_set, cfg, run.epoch, 0, 1)
        result = train.run_epoch(run, loader, preset, cfg, device, log, 0, progress=False,
                                 loss_fn=SUPERVISED_LOSS)
        train.end_epoch(run, cfg, run_dir, log, device, result)
    return train.finish(run, cfg, preset, run_dir, log, device, rank=0)
