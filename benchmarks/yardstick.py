"""A supervised yardstick for the learning benchmark: the depth network of a Table 1 row trained on the renderer's
GT depth instead of photometric consistency, with everything else of train.train (training items, batches,
epochs, AdamW and its learning-rate schedule, input size, checkpoints, validation and held-out evaluation).

Implements the scale-invariant log loss of Eigen, Puhrsch & Fergus, "Depth Map Prediction from a Single Image
using a Multi-Scale Deep Network", NeurIPS 2014, Eq. 4, on the valid GT pixels of each training target frame.
A diagnostic only, never a setting of train.py: GT depth is used here and in the evaluation, nowhere in training
the self-supervised rows.
"""
import dataclasses
import os
import time

import torch

import gasmono
import train

SILOG_LAMBDA = 0.5  # Eigen et al. 2014, Eq. 4: their training value, the mean of the log-L2 and scale-invariant errors


def silog_loss(pred, gt, valid, lam=SILOG_LAMBDA):
    """Eigen et al.'s scale-invariant log error per image over its valid pixels, averaged over the batch:
    pred, gt (B,1,H,W) positive depths, valid (B,1,H,W) bool -> scalar. lam = 1: invariant to a global scale of
    pred; lam = 0: the mean squared log error."""
    # D(y, y*) = 1/n sum_i d_i^2 - lam / n^2 (sum_i d_i)^2,  d_i = log y_i - log y*_i over the n valid pixels
    n = valid.sum(dim=(1, 2, 3))  # (B,)
    if not bool((n > 0).all()):
        raise ValueError("silog_loss: an image has no valid GT pixel")
    d = torch.where(valid, torch.log(pred) - torch.log(gt.where(valid, 1.0)), 0.0)  # (B,1,H,W)
    per_image = d.square().sum(dim=(1, 2, 3)) / n - lam * (d.sum(dim=(1, 2, 3)) / n).square()  # (B,)
    return per_image.mean()


def depth_at_gt(disp, size, cfg):
    """(B,1,h,w) sigmoid disparity of one decoder scale -> (B,1,H0,W0) float64 depth at the GT size, as
    train.evaluate predicts: upsampled to the input size (train.full_resolution), then train.depth_at."""
    full = train.full_resolution(disp, (cfg.height, cfg.width))  # (B,1,H,W)
    return torch.stack([train.depth_at(d[None], size, cfg) for d in full])[:, None]  # (B,1,H0,W0)


def supervised_loss(disps, depth_gt, cfg):
    """silog_loss on the GT pixels with min_depth < gt < max_depth, averaged over the decoder scales cfg.scales
    like the self-supervised loss (train.compute_losses), each scale's depth taken at the GT size.
    disps: the depth net's 4 x (B,1,h_s,w_s); depth_gt (B,1,H0,W0) metres."""
    valid = (depth_gt > cfg.min_depth) & (depth_gt < cfg.max_depth)  # (B,1,H0,W0)
    gt = depth_gt.double()
    return sum(silog_loss(depth_at_gt(disps[s], gt.shape[-2:], cfg), gt, valid) for s in cfg.scales) / len(cfg.scales)


def train_step(run, batch, cfg, device):
    """One AdamW step of supervised_loss on a batch's target frames (the depth net's input in train.train)
    under --precision's autocast -> the loss (float)."""
    images = batch["images"][:, 0].to(device)  # (B,3,H,W) target frames
    depth_gt = batch["depth_gt"].to(device)  # (B,1,H0,W0)
    with gasmono.autocast(device, cfg.precision):
        loss = supervised_loss(run.called["depth"](images), depth_gt, cfg)
    run.optimizer.zero_grad(set_to_none=True)
    if not train.all_finite(loss):
        where = ", ".join(f"{s}/{f}" for s, f in zip(batch["scene"], batch["frame"].tolist()))
        raise train.NonFiniteLoss(f"supervised loss not finite at step {run.step} ({where})")
    run.scaler.scale(loss).backward()
    run.scaler.step(run.optimizer)
    run.scaler.update()
    return loss.item()


def train_epoch(run, loader, cfg, device, log):
    """train_step over one epoch's loader, one "step" record each (train.run_epoch's fields) -> EpochResult;
    stops early when --max_steps is spent."""
    run.nets["depth"].train()
    total, start = 0.0, time.time()
    for index, batch in enumerate(loader):
        step_start = time.time()
        train.set_learning_rates(run, cfg, len(loader))
        loss = train_step(run, batch, cfg, device)
        run.iteration += 1
        log.write(type="step", epoch=run.epoch, step=run.step, iteration=run.iteration,
                  lr=run.optimizer.param_groups[0]["lr"], seconds=time.time() - step_start, loss=loss)
        total += loss
        run.step += 1
        if train.budget_spent(run, cfg):
            break
    return train.EpochResult(total / (index + 1), index + 1, time.time() - start)


def end_epoch(run, cfg, run_dir, log, device, result):
    """Validation metrics (train.evaluate on the val split), the epoch line and record, the checkpoint
    <run_dir>/models/weights_<epoch>/ (train.save_checkpoint)."""
    record = {"train_loss": result.loss}
    samples = train.eval_samples(cfg, "val")
    if samples is not None:
        record["val"], _ = train.evaluate(run.nets["depth"], samples, cfg, device)
    print(train.epoch_line(run, record), flush=True)
    log.write(type="epoch", epoch=run.epoch, step=run.step, **record)
    train.save_checkpoint(os.path.join(run_dir, "models", f"{train.CHECKPOINT_PREFIX}{run.epoch}"), run, cfg)


def supervised_set(cfg, preset):
    """train.training_set of the preset (the self-supervised rows' items), checked to carry GT depth."""
    dataset = train.training_set(cfg, preset)
    if "depth_gt" not in dataset[0]:
        raise train.ConfigError(f"{cfg.data_path}: the training frames have no depth/ GT; the supervised "
                                f"yardstick needs it")
    return dataset


def supervised_run(cfg, preset, device):
    """train.build_run (seeded depth net, AdamW at --learning_rate, train.set_learning_rates' schedule) of a preset that
    builds the depth net alone, so nothing else is initialised, optimised or saved."""
    if preset.uses_align or preset.uses_pose:
        raise train.ConfigError(f"preset {cfg.preset} builds AlignNet or PoseNet; the supervised yardstick trains "
                                f"the depth net alone: use a preset of coarse poses only (b, j)")
    return train.build_run(cfg, preset, device, world=1)


def train_supervised(cfg):
    """train.train's run with the supervised loss: data prepared as there, cfg.preset's training items, the
    run folder <log_dir>/<model_name>/ (config.json, log.jsonl, models/weights_<epoch>/, metrics.json) ->
    the held-out test metrics with their "baselines" (constant depth map, untrained network)."""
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
        result = train_epoch(run, train.train_loader(train_set, cfg, run.epoch, 0, 1), cfg, device, log)
        end_epoch(run, cfg, run_dir, log, device, result)
    return train.finish(run, cfg, preset, run_dir, log, device, rank=0)
