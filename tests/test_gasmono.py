"""Networks of gasmono.py against references: checkpoint layouts, naive attention, RAFT-style upsampling."""
import math
import os
import re
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

import gasmono

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REFERENCE_DIR = os.path.join(REPO, "tests", "reference")  # the reference key layouts (released checkpoints)
SMALL_ENC_CHANNELS = [64, 128, 216, 288, 288]  # GasMono's MPViT-small encoder outputs
SHARED = re.compile(r"MHCA_layers\.\d+\.(factoratt_crpe\.)?(cpe|crpe)\.")  # cpe/crpe repeated under each layer


def read_layout(name):
    """Reference `name<TAB>shape` lines -> list of (key, shape tuple)."""
    rows = []
    with open(os.path.join(REFERENCE_DIR, name)) as f:
        for line in f:
            key, shape = line.rstrip("\n").split("\t")
            rows.append((key, tuple(int(d) for d in re.findall(r"\d+", shape))))
    return rows


def random_state(layout, seed=0):
    """A random state dict with exactly the layout's names and shapes; shared cpe/crpe copies agree."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in layout:
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=gen) + 0.5
        else:
            state[key] = torch.randn(shape, generator=gen)
    for key in state:  # in a real file the shared module's copies are the same tensor
        canonical = SHARED.sub(lambda m: m.group(2) + ".", key)
        if canonical != key:
            state[key] = state[canonical]
    return state


def assert_holds(module, state):
    got = module.state_dict()
    for key, value in state.items():
        assert torch.equal(got[key], value), key


def param_count(layout, skip=()):
    """Distinct learnable parameters of a layout: no BN buffers, shared cpe/crpe counted once."""
    return sum(math.prod(shape) for key, shape in layout
               if not re.search(r"running_|num_batches", key) and not SHARED.search(key)
               and not key.startswith(skip))


# ---------------------------------------------------------------------------
# Reference layouts load strictly
# ---------------------------------------------------------------------------

def test_mpvit_small_state_dict_is_the_reference_layout():
    keys = [(k, tuple(v.shape)) for k, v in gasmono.MPViTEncoder("small").state_dict().items()]
    assert keys == read_layout("mpvit_small_gasmono_keys.txt")


def test_released_gasmono_encoder_loads_strictly(tmp_path):
    state = random_state(read_layout("mpvit_small_gasmono_keys.txt"))
    encoder = gasmono.MPViTEncoder("small")
    gasmono.load_checked(encoder, {**state, "height": 256, "width": 320, "use_stereo": False}, "encoder.pth",
                         gasmono.MPViTEncoder.CLASSIFIER_PREFIX)
    assert_holds(encoder, state)


def test_mpvit_imagenet_file_loads_strictly(tmp_path):
    state = random_state(read_layout("mpvit_small_imagenet_keys.txt"))
    path = str(tmp_path / "mpvit_small.pth")
    torch.save({"model": state}, path)
    encoder = gasmono.MPViTEncoder("small")
    gasmono.load_imagenet_weights(encoder, path)
    assert_holds(encoder, {k: v for k, v in state.items() if not k.startswith("cls_head.")})


@pytest.mark.parametrize("layout, make, ignore", [
    ("gasmono_depth_decoder_keys.txt", lambda: gasmono.DepthDecoder(SMALL_ENC_CHANNELS), None),
    ("gasmono_trans_decoder_keys.txt", lambda: gasmono.AlignNet().decoder, None),
    ("gasmono_pose_decoder_keys.txt", lambda: gasmono.PoseNet().decoder, None),
    ("gasmono_pose_encoder_keys.txt", lambda: gasmono.PoseNet().encoder, gasmono.ResNetEncoder.CLASSIFIER_PREFIX),
    ("gasmono_pose_encoder_keys.txt", lambda: gasmono.AlignNet().encoder, gasmono.ResNetEncoder.CLASSIFIER_PREFIX),
])
def test_released_gasmono_parts_load_strictly(layout, make, ignore):
    module = make()
    state = random_state(read_layout(layout))
    gasmono.load_checked(module, state, layout, ignore)
    assert_holds(module, {k: v for k, v in state.items() if not k.startswith("encoder.fc.")})
    assert len(module.state_dict()) == len([k for k in state if not k.startswith("encoder.fc.")])


def test_torchvision_resnet18_loads_and_tiles_first_conv_for_pairs(tmp_path):
    state = random_state(read_layout("resnet18_torchvision_keys.txt"))
    path = str(tmp_path / "resnet18.pth")
    torch.save(state, path)
    single, pair = gasmono.ResNetEncoder(), gasmono.ResNetEncoder(num_input_images=2)
    gasmono.load_imagenet_weights(single, path)
    gasmono.load_imagenet_weights(pair, path)
    assert_holds(single.encoder, {k: v for k, v in state.items() if not k.startswith("fc.")})
    expected = torch.cat([state["conv1.weight"]] * 2, 1) / 2  # Monodepth2's multi-image input
    assert torch.equal(pair.encoder.conv1.weight.detach(), expected)


def test_mpvit_small_parameter_count_matches_the_reference_layout():
    layout = read_layout("mpvit_small_imagenet_keys.txt")
    without_head = param_count(layout, skip="cls_head.")
    assert gasmono.count_parameters(gasmono.MPViTEncoder("small")) == without_head == 22_603_400
    assert param_count(layout) == 22_892_400  # MPViT's published 22.9M counts the ImageNet classifier


# ---------------------------------------------------------------------------
# MPViT
# ---------------------------------------------------------------------------

def test_mpvit_small_features_on_256x320():
    encoder = gasmono.MPViTEncoder("small").eval()
    with torch.no_grad():
        features = encoder(torch.rand(1, 3, 256, 320))
    assert [tuple(f.shape[1:]) for f in features] == [
        (64, 128, 160), (128, 64, 80), (216, 32, 40), (288, 16, 20), (288, 8, 10)]


def naive_factor_attention(att, x, size):
    """Eq. 3 plus Q * DWConv(V), with explicit loops over batch, heads, tokens and conv windows."""
    B, N, C = x.shape
    h, H, W = att.num_heads, size[0], size[1]
    Ch = C // h
    qkv = x @ att.qkv.weight.T + att.qkv.bias  # (B,N,3C)
    q, k, v = qkv[..., :C], qkv[..., C:2 * C], qkv[..., 2 * C:]
    convs = [conv for conv, c in zip(att.crpe.conv_list, att.crpe.channel_splits) for _ in range(c)]
    offsets = [sum(att.crpe.channel_splits[:i]) for i, c in enumerate(att.crpe.channel_splits) for _ in range(c)]
    out = torch.zeros(B, N, C, dtype=x.dtype)
    for b in range(B):
        for head in range(h):
            sl = slice(head * Ch, (head + 1) * Ch)
            kh = k[b, :, sl]
            soft = torch.exp(kh - kh.max(0).values) / torch.exp(kh - kh.max(0).values).sum(0)  # softmax over tokens
            context = sum(torch.outer(soft[n], v[b, n, sl]) for n in range(N))  # (Ch,Ch)
            for n in range(N):
                out[b, n, sl] = q[b, n, sl] @ context / math.sqrt(Ch)
            for c in range(head * Ch, (head + 1) * Ch):
                conv, j = convs[c], c - offsets[c]
                r = conv.kernel_size[0] // 2
                for n in range(N):
                    y, xx = divmod(n, W)
                    acc = conv.bias[j].clone()
                    for dy in range(-r, r + 1):
                        for dx in range(-r, r + 1):
                            if 0 <= y + dy < H and 0 <= xx + dx < W:
                                acc = acc + conv.weight[j, 0, dy + r, dx + r] * v[b, (y + dy) * W + xx + dx, c]
                    out[b, n, c] += q[b, n, c] * acc
    return out @ att.proj.weight.T + att.proj.bias


def test_factor_attention_matches_naive_reference():
    torch.manual_seed(0)
    dim, heads, size = 16, 8, (3, 4)
    crpe = gasmono.ConvRelPosEnc(dim // heads, heads)
    att = gasmono.FactorAttention(dim, heads, crpe).double()
    x = torch.randn(2, size[0] * size[1], dim, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(att(x, size), naive_factor_attention(att, x, size))


def test_mpvit_shares_cpe_and_crpe_across_layers():
    path = gasmono.MPViTEncoder("tiny").mhca_stages[2].mhca_blks[0]
    for layer in path.MHCA_layers:
        assert layer.cpe is path.cpe and layer.crpe is path.crpe and layer.factoratt_crpe.crpe is path.crpe


def test_mpvit_authors_mode_only_skips_normalisation():
    torch.manual_seed(0)
    ours = gasmono.MPViTEncoder("tiny").eval()
    authors = gasmono.MPViTEncoder("tiny", authors_mode=True).eval()
    authors.load_state_dict(ours.state_dict())
    x = torch.rand(1, 3, 32, 32)
    mean, std = torch.tensor(gasmono.IMAGENET_MEAN), torch.tensor(gasmono.IMAGENET_STD)
    with torch.no_grad():
        a = authors(x)
        o = ours(x * std[:, None, None] + mean[:, None, None])  # ours normalises this back to x
    for fa, fo in zip(a, o):
        torch.testing.assert_close(fa, fo, rtol=1e-4, atol=1e-4)


def test_drop_path_is_identity_in_eval_and_drops_whole_samples_in_training():
    drop = gasmono.DropPath(0.5)
    x = torch.ones(1000, 3, 2)
    assert torch.equal(drop.eval()(x), x)
    torch.manual_seed(0)
    y = drop.train()(x)
    per_sample = y.flatten(1)
    assert set(per_sample.unique().tolist()) <= {0.0, 2.0}
    assert torch.all(per_sample.min(1).values == per_sample.max(1).values)
    assert abs(y.mean().item() - 1.0) < 0.1


# ---------------------------------------------------------------------------
# Convex upsampling and decoders
# ---------------------------------------------------------------------------

def raft_upsample(disp, mask, f):
    """RAFT / GasMono upsample_disp without the x8, written with view + permute."""
    N, _, H, W = disp.shape
    weights = torch.softmax(mask.view(N, 1, 9, f, f, H, W), dim=2)
    neighbours = F.unfold(disp, [3, 3], padding=1).view(N, 1, 9, 1, 1, H, W)
    up = torch.sum(weights * neighbours, dim=2).permute(0, 1, 4, 2, 5, 3)
    return up.reshape(N, 1, H * f, W * f)


def shifted(disp, dy, dx):
    """disp[y+dy, x+dx] with zeros outside."""
    padded = F.pad(disp, (1, 1, 1, 1))
    h, w = disp.shape[-2:]
    return padded[..., 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]


def nearest(x, f):
    return x.repeat_interleave(f, dim=-2).repeat_interleave(f, dim=-1)


def test_convex_upsample_uniform_mask_is_box_average_nearest_upsampled():
    disp = torch.rand(2, 1, 5, 7)
    box = sum(shifted(disp, dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9
    for f in (1, 2, 4):
        up = gasmono.convex_upsample(disp, torch.zeros(2, 9 * f * f, 5, 7), f)
        torch.testing.assert_close(up, nearest(box, f))


def test_convex_upsample_one_hot_mask_copies_the_chosen_neighbour():
    disp, f = torch.rand(1, 1, 4, 6), 2
    mask = torch.full((1, 9, f, f, 4, 6), -1e4)
    choice = {(0, 0): 0, (0, 1): 4, (1, 0): 5, (1, 1): 8}  # sub-pixel (a,b) -> neighbour k (row-major 3x3)
    for (a, b), k in choice.items():
        mask[0, k, a, b] = 1e4
    up = gasmono.convex_upsample(disp, mask.reshape(1, 9 * f * f, 4, 6), f)
    for (a, b), k in choice.items():
        dy, dx = divmod(k, 3)
        torch.testing.assert_close(up[..., a::f, b::f], shifted(disp, dy - 1, dx - 1))


def test_convex_upsample_matches_raft_layout():
    torch.manual_seed(0)
    for f in (1, 2, 4, 8):
        disp, mask = torch.rand(2, 1, 3, 5), torch.randn(2, 9 * f * f, 3, 5)
        torch.testing.assert_close(gasmono.convex_upsample(disp, mask, f), raft_upsample(disp, mask, f))


@pytest.mark.parametrize("name", ["resnet18_convex", "mpvit_tiny"])
def test_convex_depth_net_upsamples_each_scale_head_with_its_own_mask(name):
    """Reference: scale s is convex_upsample(sigmoid(dispconv_s), MASK_SCALE * mask_s, 2^s) of that scale's
    heads (captured by hooks), at the input size."""
    torch.manual_seed(0)
    net = gasmono.build_depth_net(name).eval()
    heads = {}
    for s in range(4):
        for kind in ("dispconv", "mask"):
            net.decoder.convs[(kind, s)].register_forward_hook(
                lambda m, i, out, key=(kind, s): heads.update({key: out}))
    with torch.no_grad():
        disps = net(torch.rand(2, 3, 64, 96))
        for s in range(4):
            expected = gasmono.convex_upsample(torch.sigmoid(heads[("dispconv", s)]),
                                               gasmono.MASK_SCALE * heads[("mask", s)], 2 ** s)  # (2,1,64,96)
            assert expected.shape == (2, 1, 64, 96)
            torch.testing.assert_close(disps[s], expected)


def monodepth2_decoder(convs, features):
    """Monodepth2's DepthDecoder.forward, transcribed: upconv, nearest x2, skip, upconv, sigmoid dispconv."""
    x, outputs = features[-1], {}
    for i in range(4, -1, -1):
        x = [F.interpolate(convs[("upconv", i, 0)](x), scale_factor=2, mode="nearest")]
        if i > 0:
            x += [features[i - 1]]
        x = convs[("upconv", i, 1)](torch.cat(x, 1))
        if i in range(4):
            outputs[("disp", i)] = torch.sigmoid(convs[("dispconv", i)](x))
    return [outputs[("disp", s)] for s in range(4)]


def test_monodepth2_depth_net_matches_the_transcribed_decoder():
    torch.manual_seed(0)
    net = gasmono.build_depth_net("resnet18").eval()
    with torch.no_grad():
        images = torch.rand(2, 3, 64, 96)
        disps, expected = net(images), monodepth2_decoder(net.decoder.convs, net.encoder(images))
    for s in range(4):
        assert expected[s].shape == (2, 1, 64 // 2 ** s, 96 // 2 ** s)
        torch.testing.assert_close(disps[s], expected[s])


@pytest.mark.parametrize("name", ["resnet18", "mpvit_tiny"])
def test_bf16_autocast_gives_fp32_disparities_near_fp32_at_every_scale(name):
    torch.manual_seed(0)
    net = gasmono.build_depth_net(name).eval()
    img = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        reference = net(img)
        with gasmono.autocast(img.device, "bf16"):
            disps = net(img)
    for s, (d, ref) in enumerate(zip(disps, reference)):
        assert d.dtype == torch.float32 and torch.isfinite(d).all(), s  # the sigmoid runs in fp32 under autocast
        torch.testing.assert_close(d, ref, atol=0.02, rtol=0)  # bf16 networks: 8-bit mantissa


def test_bf16_autocast_gives_fp32_poses():
    imgs = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    with torch.no_grad(), gasmono.autocast(imgs[0].device, "bf16"):
        outputs = gasmono.AlignNet()(*imgs) + gasmono.PoseNet()(*imgs)
    assert all(o.dtype == torch.float32 and torch.isfinite(o).all() for o in outputs)


def test_authors_mode_decoder_multiplies_by_8_and_skips_the_scale0_mask():
    torch.manual_seed(0)
    ours = gasmono.DepthDecoder(gasmono.RESNET_CHANNELS).eval()
    authors = gasmono.DepthDecoder(gasmono.RESNET_CHANNELS, authors_mode=True).eval()
    authors.load_state_dict(ours.state_dict())
    features = gasmono.ResNetEncoder().eval()(torch.rand(1, 3, 64, 64))
    raw = []
    authors.convs[("dispconv", 0)].register_forward_hook(lambda m, i, out: raw.append(out))
    with torch.no_grad():
        d_ours, d_authors = ours(features), authors(features)
    torch.testing.assert_close(d_authors[0], torch.sigmoid(raw[0]))
    for s in (1, 2, 3):
        torch.testing.assert_close(d_authors[s], 8 * d_ours[s])


def test_disp_to_depth_maps_unit_interval_to_depth_range():
    scaled, depth = gasmono.disp_to_depth(torch.tensor([0.0, 1.0, 0.5]), 0.1, 10.0)
    torch.testing.assert_close(depth[:2], torch.tensor([10.0, 0.1]))
    torch.testing.assert_close(scaled, 1 / depth)
    assert 0.1 < depth[2] < 10.0


# ---------------------------------------------------------------------------
# AlignNet and PoseNet
# ---------------------------------------------------------------------------

def test_alignnet_starts_at_unit_scale_and_zero_residual():
    net = gasmono.AlignNet()
    scale, dt = net(torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64))
    assert torch.equal(scale, torch.ones(2, 1)) and torch.equal(dt, torch.zeros(2, 3))


def authors_trans_decoder(head, feat):
    """GasMono's TransDecoder.forward, transcribed: 2 slots of (translation 3, scale 1), slot 0 used."""
    out = F.relu(head.net[0](feat))
    for i in range(1, 4):
        out = head.net[i](out)
        if i != 3:
            out = F.relu(out)
    out = 0.01 * out.mean(3).mean(2).view(-1, 2, 1, 4)
    return out[..., 3:][:, 0], out[..., :3][:, 0]  # scalor[:, 0], translation[:, 0]


def test_alignnet_authors_mode_reproduces_their_head():
    torch.manual_seed(0)
    net = gasmono.AlignNet(authors_mode=True).eval()
    img_t, img_s = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        scale, dt = net(img_t, img_s)
        ref_scale, ref_dt = authors_trans_decoder(net.decoder, net.encoder(torch.cat([img_t, img_s], 1))[-1])
    torch.testing.assert_close(scale, ref_scale.reshape(2, 1))
    torch.testing.assert_close(dt, ref_dt.reshape(2, 3))
    assert scale.abs().max() < 0.1  # their scale starts near 0


def authors_pose_decoder(head, feat):
    """GasMono's PoseDecoder.forward, transcribed: 2 slots of (axis-angle 3, translation 3, scale 1), slot 0 used."""
    out = feat
    for i in range(4):
        out = head.net[i](out)
        if i != 3:
            out = F.relu(out)
    out = 0.01 * out.mean(3).mean(2).view(-1, 2, 1, 7)
    return out[..., :3][:, 0], out[..., 3:6][:, 0]  # axisangle[:, 0], translation[:, 0]


def test_posenet_reproduces_the_authors_head():
    torch.manual_seed(0)
    net = gasmono.PoseNet().eval()
    img_t, img_s = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        axisangle, translation = net(img_t, img_s)
        ref_aa, ref_t = authors_pose_decoder(net.decoder, net.encoder(torch.cat([img_t, img_s], 1))[-1])
    torch.testing.assert_close(axisangle, ref_aa.reshape(2, 3))
    torch.testing.assert_close(translation, ref_t.reshape(2, 3))


def assert_every_parameter_gets_gradient(module, outputs):
    sum(o.mean() for o in outputs).backward()
    for name, p in module.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name


def test_gradients_reach_every_parameter_of_the_tiny_depth_net():
    torch.manual_seed(0)
    net = gasmono.build_depth_net("mpvit_tiny").train()
    for m in net.modules():  # stochastic depth could drop a layer for the whole batch
        if isinstance(m, gasmono.DropPath):
            m.p = 0.0
    assert_every_parameter_gets_gradient(net, net(torch.rand(2, 3, 64, 64)))


def test_gradients_reach_every_parameter_of_alignnet_and_posenet():
    torch.manual_seed(0)
    imgs = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    align = gasmono.AlignNet().train()
    scale, dt = align(*imgs)
    (scale.sum() + dt.sum()).backward()
    assert align.decoder.net[-1].weight.grad.abs().sum() > 0  # zero-initialised last conv learns first
    align.zero_grad()
    with torch.no_grad():  # once it has moved, gradients reach every layer
        align.decoder.net[-1].weight.normal_(0, 0.01)
    assert_every_parameter_gets_gradient(align, align(*imgs))
    pose = gasmono.PoseNet().train()
    assert_every_parameter_gets_gradient(pose, pose(*imgs))


# ---------------------------------------------------------------------------
# Bad files and the command line
# ---------------------------------------------------------------------------

def snapshot(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def assert_unchanged(module, before):
    for k, v in module.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_bad_files_name_file_and_key_and_leave_the_model_unchanged(tmp_path):
    net = gasmono.build_depth_net("resnet18")
    good = gasmono.build_depth_net("resnet18").decoder.state_dict()
    before = snapshot(net.decoder)
    cases = {
        "missing.pth": ({k: v for k, v in good.items() if k != "decoder.3.conv.conv.weight"},
                        "missing key 'decoder.3.conv.conv.weight'"),
        "shape.pth": ({**good, "decoder.13.conv.weight": torch.zeros(1, 16, 1, 1)}, "decoder.13.conv.weight"),
        "extra.pth": ({**good, "decoder.99.weight": torch.zeros(1)}, "unexpected key 'decoder.99.weight'"),
    }
    for name, (state, message) in cases.items():
        torch.save(state, str(tmp_path / name))
        with pytest.raises(gasmono.CheckpointError, match=re.escape(name) + ".*" + re.escape(message)):
            gasmono.load_checked(net.decoder, gasmono.read_checkpoint(str(tmp_path / name)), str(tmp_path / name))
        assert_unchanged(net.decoder, before)
    path = str(tmp_path / "truncated.pth")
    torch.save(good, path)
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    with pytest.raises(gasmono.CheckpointError, match="truncated.pth"):
        gasmono.read_checkpoint(path)


def test_model_folder_is_validated_before_anything_loads(tmp_path):
    net = gasmono.build_depth_net("resnet18")
    gasmono.save_model_folder(str(tmp_path), gasmono.folder_nets(gasmono.build_depth_net("resnet18")), 64, 96)
    before = snapshot(net.encoder)
    torch.save(gasmono.build_depth_net("resnet18_convex").decoder.state_dict(), str(tmp_path / "depth.pth"))
    with pytest.raises(gasmono.CheckpointError, match="depth.pth"):
        gasmono.load_model_folder(str(tmp_path), gasmono.folder_nets(net))
    assert_unchanged(net.encoder, before)  # encoder.pth was fine but is not loaded either


def test_mpvit_imagenet_file_without_model_key_is_rejected(tmp_path):
    path = str(tmp_path / "mpvit_small.pth")
    torch.save(gasmono.MPViTEncoder("tiny").state_dict(), path)
    with pytest.raises(gasmono.CheckpointError, match="mpvit_small.pth.*'model'"):
        gasmono.load_imagenet_weights(gasmono.MPViTEncoder("tiny"), path)


@pytest.mark.parametrize("name", ["resnet18", "resnet18_convex", "mpvit_xsmall"])
def test_depth_net_is_inferred_from_the_folder_files(name):
    net = gasmono.build_depth_net(name)
    assert gasmono.infer_depth_net(net.encoder.state_dict(), net.decoder.state_dict(), "folder") == name


def run_cli(*args):
    return subprocess.run([sys.executable, os.path.join(REPO, "gasmono.py"), *args],
                          capture_output=True, text=True, timeout=120)


def test_inspect_accepts_a_saved_folder_and_rejects_a_corrupted_one(tmp_path):
    depth, align, pose = gasmono.build_depth_net("mpvit_tiny"), gasmono.AlignNet(), gasmono.PoseNet()
    gasmono.save_model_folder(str(tmp_path), gasmono.folder_nets(depth, align, pose), 128, 160)
    ok = run_cli("--inspect", str(tmp_path))
    assert ok.returncode == 0, ok.stderr
    assert "mpvit_tiny" in ok.stdout and "height=128" in ok.stdout
    assert f"{gasmono.count_parameters(depth.encoder):,d}" in ok.stdout
    state = torch.load(str(tmp_path / "trans.pth"), weights_only=True)
    del state["net.2.bias"]
    torch.save(state, str(tmp_path / "trans.pth"))
    bad = run_cli("--inspect", str(tmp_path))
    assert bad.returncode != 0
    assert "trans.pth" in bad.stderr and "net.2.bias" in bad.stderr


def test_inspect_accepts_a_folder_in_the_released_gasmono_layout(tmp_path):
    files = {"encoder": "mpvit_small_gasmono_keys.txt", "depth": "gasmono_depth_decoder_keys.txt",
             "trans_encoder": "gasmono_pose_encoder_keys.txt", "trans": "gasmono_trans_decoder_keys.txt",
             "pose_encoder": "gasmono_pose_encoder_keys.txt", "pose": "gasmono_pose_decoder_keys.txt"}
    for name, layout in files.items():
        state = random_state(read_layout(layout))
        if name == "encoder":
            state.update(height=256, width=320, use_stereo=False)
        torch.save(state, str(tmp_path / f"{name}.pth"))
    result = run_cli("--inspect", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert "mpvit_small" in result.stdout and "22,603,400" in result.stdout


ALIGNNET_PARAMETERS = 11_176_512 + 9_408 + 1_313_544  # torchvision resnet18 without fc, conv1 on 6 channels, head


def test_benchmark_rows_have_times_and_ratios_against_monodepth2():
    """Reference: AlignNet's size from its architecture (a pair ResNet-18 plus Monodepth2's pose head,
    512->256 1x1, two 256 3x3, 256->8 1x1) and ratios to the Monodepth2 row measured first."""
    rows = gasmono.benchmark(["alignnet"], [(64, 64)], batch_size=1, repeats=1, precisions=("fp32", "bf16"))
    assert [(r["net"], r["precision"]) for r in rows] == [("resnet18", "fp32"), ("alignnet", "fp32"),
                                                          ("alignnet", "bf16")]
    assert rows[0]["forward_ratio"] == 1.0 and rows[1]["params"] == ALIGNNET_PARAMETERS
    assert rows[1]["forward_ratio"] == pytest.approx(rows[1]["forward_cpu_s"] / rows[0]["forward_cpu_s"])
    assert all(r[k] > 0 for r in rows for k in ("forward_s", "forward_cpu_s", "forward_backward_s"))


def test_benchmark_refuses_fp16_on_cpu_in_one_line():
    result = run_cli("--benchmark", "--precision", "fp16")
    assert result.returncode != 0 and "fp16 needs --device cuda" in result.stderr.strip().splitlines()[-1]
