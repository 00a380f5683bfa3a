"""--recipe authors against numbers the authors' own code computed, term by term; the recipe's settings,
optimiser groups and un-augmented loss frames.

Reference: tests/reference/authors_losses.npz. It holds only numbers (inputs and results), none of their code.
It was produced outside this project from github:zxcqlf/GasMono at commit 8a4c1ed (8a4c1edecc8c..., stored in the
file as `commit`) by calling their own Trainer methods on a bare Trainer object (trainer.py, layers.py, PyTorch 2
on CPU): generate_images_posegt (the Optim_t warp I~_t with T* = transformation_from_gtmsrtpose), predict_poses
(T_r = transformation_from_parameters), generate_images_pred (Optim_R's warp of I~_t) and compute_losses (with
compute_reprojection_loss, get_smooth_loss, comp_selfpp_losses), twice per batch as their run_epoch does from
epoch 10 on, at epoch 12 (mu ramped to 12/20), with run.sh's --www 0.2 --wpp 0.2 --disparity_smoothness 1e-4.
Only what is not loss math was stubbed: their networks by fixed outputs (AlignNet translation/scale and PoseNet
axis-angle/translation drawn from a seeded torch.Generator; the disparities of both iterations as given below),
tensorboardX/datasets/networks imports, and Tensor.cuda. Their 1e-5 tie-breaking noise (trainer.py:475) was
replaced by zeros (ours breaks ties deterministically, towards the identity and the earlier scale). The terms
were read from compute_losses' locals (sys.settrace): to_optimise (the reconstruction optimised at weight 1,
per scale), to_optimise2 (the Optim_t one), smooth_loss, selfpp_loss (ISD, summed over scales: stored / 4), www;
the auto-masks from outputs["identity_selection/s"], the ISD label and error from self.bestpp, the total from
losses["loss"].
Inputs (stored): B=2 items, frames 0,-1,1 at 24x32 (8-bit, random, with a black target patch that the sources see
white: relative L1 errors there exceed their ISD start error 10), K, disparities at each scale's own size
(H/2^s, W/2^s) for two ISD iterations. Case `o`: --use_posegt --selfpp (our preset o); case `m`: --selfpp
alone, PoseNet poses (our preset m).
"""
import os

import numpy as np
import pytest
import torch

import gasmono
import train

REFERENCE = np.load(os.path.join(os.path.dirname(os.path.abspath(__file__)), "reference", "authors_losses.npz"))
AUTHORS_COMMIT = "8a4c1edecc8ca7a13a1e721c8f4bcd076891f150"
REL = 1e-5  # ours: the tolerance, relative, per term
SCALES = (0, 1, 2, 3)
SOURCES = (-1, 1)


def reference_batch():
    """The fixture's frames as a MonoDataset batch: the losses must read "raw_images", not the network's input."""
    raw = torch.from_numpy(np.stack([REFERENCE[f"color_{f}"] for f in (0, *SOURCES)], 1)).float() / 255  # (B,3,3,H,W)
    return {"images": 1 - raw, "raw_images": raw, "K": torch.from_numpy(REFERENCE["K"]),
            "inv_K": torch.from_numpy(REFERENCE["inv_K"])}


def source_major(name):
    """(B,4,4) per source frame -> (S*B,4,4), source-major as train.Pairs."""
    return torch.cat([torch.from_numpy(REFERENCE[f"{name}_{f}"]) for f in SOURCES])


def reference_outputs(case, iteration):
    native = [torch.from_numpy(REFERENCE[f"it{iteration}_disp_{s}"]) for s in SCALES]
    full = [train.full_resolution(d, native[0].shape[-2:]) for d in native]
    if case == "o":
        T_star = source_major("o_T_star")
        return train.Outputs(native, full, T_star, source_major("o_T_r") @ T_star, 1.0)
    return train.Outputs(native, full, source_major("m_T_pose"), None, 1.0)


def assert_rel(ours, theirs, name, rel=REL):
    ours, theirs = np.asarray(ours, dtype=np.float64), np.asarray(theirs, dtype=np.float64)
    diff = np.abs(ours - theirs).max() / np.abs(theirs).max()
    assert diff <= rel, f"{name}: max relative difference {diff:.2e}"


def test_fixture_names_the_authors_commit():
    assert str(REFERENCE["commit"]) == AUTHORS_COMMIT


@pytest.mark.parametrize("case", ["o", "m"])
def test_one_step_reproduces_the_authors_loss_term_by_term(case):
    cfg = train.make_config(dict(recipe="authors"))
    preset = train.PRESETS[case]
    iterations, ramp = train.isd_schedule(cfg, preset, int(REFERENCE["epoch"]))
    assert iterations == 2 and cfg.isd_weight * ramp == pytest.approx(float(REFERENCE[f"{case}_it0_isd_weight"]))
    assert (cfg.disparity_smoothness, cfg.rec_t_weight) == (float(REFERENCE["lambda"]), float(REFERENCE["www"]))
    pairs = train.make_pairs(reference_batch(), torch.device("cpu"), relative_l1=True)
    best = None
    for it in range(iterations):
        ref = {key[len(f"{case}_it{it}_"):]: REFERENCE[key] for key in REFERENCE.files
               if key.startswith(f"{case}_it{it}_")}
        outputs = reference_outputs(case, it)
        per_scale = train.authors_terms(outputs, pairs, cfg, preset)
        main = [t.rec_r if preset.optim_R else t.rec_t for t in per_scale]  # the one their code weights 1
        assert_rel([m.item() for m in main], ref["rec_main"], f"it{it} reconstruction per scale")
        if preset.optim_R:
            assert_rel([t.rec_t.item() for t in per_scale], ref["rec_t"], f"it{it} Optim_t reconstruction")
        assert_rel([t.smooth.item() for t in per_scale], ref["smooth"], f"it{it} smoothness per scale")
        assert_rel([t.automask.item() for t in per_scale], ref["automask"], f"it{it} auto-mask share per scale")
        loss, terms, best = train.compute_losses(outputs, pairs, cfg, preset, best, ramp)
        assert_rel(best[0].numpy(), ref["label"], f"it{it} ISD label")
        assert_rel(best[1].numpy(), ref["label_error"], f"it{it} ISD label error")
        assert_rel(terms["isd"], ref["isd"], f"it{it} ISD loss")
        assert_rel(loss.item(), ref["total"], f"it{it} total loss")


def test_authors_recipe_sets_their_settings_where_no_flag_is_given():
    cfg = train.parse_config(["--recipe", "authors", "--isd_weight", "0.3"])
    expected = {**train.AUTHORS_RECIPE, "isd_weight": 0.3}
    assert {key: getattr(cfg, key) for key in expected} == expected
    assert cfg.isd_start_epoch == 10  # over --data synthetic's 4
    paper = train.parse_config(["--data", "nyu", "--data_path", "somewhere"])
    assert (paper.recipe, paper.rec_t_weight, paper.beta, paper.depth_encoder_lr) == ("paper", 1.0, 0.2, None)
    assert (paper.isd_start_epoch, paper.isd_ramp_epochs) == (0, 0)


def test_optimizer_groups_paper_and_the_authors():
    """Paper recipe: one group per network (PoseNet at its own rate). Authors: their two rates, the depth
    encoder at 5e-5 and everything else at 1e-4 (trainer.py:102-113); every parameter exactly once."""
    nets = {"depth": gasmono.build_depth_net("resnet18"), "pose": gasmono.PoseNet()}
    every = [p for net in nets.values() for p in net.parameters()]
    cfg = train.make_config({})
    depth, pose = train.optimizer_groups(nets, cfg)
    assert (depth["lr"], pose["lr"]) == (cfg.learning_rate, cfg.pose_learning_rate)
    assert [id(p) for p in depth["params"] + pose["params"]] == [id(p) for p in every]
    authors = train.make_config(dict(recipe="authors"))
    groups = train.optimizer_groups(nets, authors)
    encoder = groups[1]
    assert encoder["lr"] == 5e-5 and all(g["lr"] == 1e-4 for g in groups if g is not encoder)
    assert {id(p) for p in encoder["params"]} == {id(p) for p in nets["depth"].encoder.parameters()}
    params = [p for g in groups for p in g["params"]]
    assert {id(p) for p in params} == {id(p) for p in every} and len(params) == len(every)


def test_losses_read_the_unaugmented_frames_when_given():
    """--unaugmented_loss (paper recipe): the same loss as a batch whose only frames are the un-augmented ones."""
    cfg, preset = train.make_config({}), train.PRESETS["o"]
    batch = reference_batch()
    plain = {key: value for key, value in batch.items() if key != "raw_images"}
    plain["images"] = batch["raw_images"]
    outputs = reference_outputs("o", 0)
    cpu = torch.device("cpu")
    with_raw = train.compute_losses(outputs, train.make_pairs(batch, cpu), cfg, preset)[1]
    assert with_raw == train.compute_losses(outputs, train.make_pairs(plain, cpu), cfg, preset)[1]
    assert with_raw != train.compute_losses(outputs, train.make_pairs({**plain, "images": batch["images"]}, cpu),
                                            cfg, preset)[1]


def test_the_paper_recipe_gives_another_loss_on_the_same_inputs():
    """The fixture tells the recipes apart (relative L1, weights, warps, ISD labels all differ)."""
    cfg, preset = train.make_config({}), train.PRESETS["o"]
    loss = train.compute_losses(reference_outputs("o", 0), train.make_pairs(reference_batch(), torch.device("cpu")),
                                cfg, preset)[0]
    assert abs(loss.item() / float(REFERENCE["o_it0_total"]) - 1) > 0.1
