"""Accuracy parity of --precision: loss curves of the full method (preset o) in bf16 autocast beside fp32.

Does a short CPU run in bf16 have a loss curve within the seed noise of fp32? Every case trains from its seed's
initialisation on the same fixed batches; the seed noise is the gap between the fp32 curves of two seeds, and bf16
is compared with fp32 of the same seed, every optimiser step counted (ISD's 2 iterations per batch included), on the
main job's rooms. Numbers: printed (benchmarks/README.md, "Accuracy of bf16", keeps the measured ones).
    python -m benchmarks.precision [--steps 20] [--seeds 0 1]
"""
import argparse
import dataclasses
import itertools
import math
import statistics

import torch

import gasmono
import train

BATCH_SEED = 0  # the fixed batches (order and augmentation), the same for every case


def fixed_batches(cfg, preset, steps):
    """`steps` training batches of cfg's dataset, drawn once (epoch-0 order, cycled when the data is short)."""
    train.seed_everything(BATCH_SEED)
    loader = train.train_loader(train.training_set(cfg, preset), cfg, 0, 0, 1)
    return list(itertools.islice(itertools.cycle(loader), steps))


def train_losses(cfg, device, batches, run=None, drop_path=True):
    """The loss of every optimiser step of train.train_batch over `batches` (nan where skipped), from a fresh run
    unless `run` is given -> (losses, run). drop_path=False: stochastic depth off (each device draws its own masks)."""
    preset = train.PRESETS[cfg.preset]
    run = run or train.build_run(cfg, preset, device, 1)
    if not drop_path:
        for module in (m for net in run.nets.values() for m in net.modules() if isinstance(m, gasmono.DropPath)):
            module.eval()
    history = [terms for batch in batches for terms in
               train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, device, run.scaler).history]
    return [terms["loss"] if terms else math.nan for terms in history], run


def loss_curves(cfg, cases, steps, device=torch.device("cpu")):
    """{(precision, seed): train_losses of `steps` batches}, every case from its seed's initialisation on the same
    batches."""
    batches = fixed_batches(cfg, train.PRESETS[cfg.preset], steps)
    return {(precision, seed): train_losses(dataclasses.replace(cfg, precision=precision, seed=seed), device,
                                            batches)[0] for precision, seed in cases}


def mean_gap(a, b):
    """Mean absolute difference of two curves, step by step."""
    return statistics.fmean(abs(x - y) for x, y in zip(a, b))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20, help="batches per case")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--preset", default="o", choices=sorted(train.PRESETS))
    args = parser.parse_args(argv)
    cfg = train.make_config(dict(preset=args.preset, isd_start_epoch=0))  # ISD's 2 iterations from the start
    train.prepare_data(cfg, train.PRESETS[cfg.preset])
    cases = [(p, s) for s in args.seeds for p in ("fp32", "bf16")]
    curves = loss_curves(cfg, cases, args.steps)
    print(f"preset {cfg.preset}, {cfg.depth_net} {cfg.height}x{cfg.width}, batch {cfg.batch_size}, {args.steps} "
          f"batches, {torch.get_num_threads()} CPU threads; loss of every optimiser step")
    print("step " + "".join(f"{p + ' s' + str(s):>12}" for p, s in cases))
    for k, losses in enumerate(zip(*curves.values())):
        print(f"{k:4d} " + "".join(f"{v:12.5f}" for v in losses))
    for seed in args.seeds:
        print(f"seed {seed}: mean |bf16 - fp32| = {mean_gap(curves[('bf16', seed)], curves[('fp32', seed)]):.5f}")
    for a, b in itertools.combinations(args.seeds, 2):
        print(f"seed noise, fp32 seeds {a} and {b}: mean |difference| = "
              f"{mean_gap(curves[('fp32', a)], curves[('fp32', b)]):.5f}")


if __name__ == "__main__":
    main()
