"""Networks of GasMono: depth network, AlignNet and PoseNet, with checkpoint loading.

Implements, from the paper (Zhao et al., "GasMono", ICCV 2023):
  * Sec. 3.2.1 -- the depth network: an MPViT encoder (Lee et al., CVPR 2022, as MonoViT uses it)
    whose self-attention is factorised, Eq. 3: FactorAtt(Q,K,V) = Q/sqrt(C) (softmax(K)^T V)
    (`FactorAttention`), and a depth decoder whose 4 disparity scales are all brought to full
    resolution by RAFT's convex upsampling (Teed & Deng 2020) (`DepthDecoder`, `convex_upsample`);
    the ResNet-18 encoder and nearest-upsampling decoder of Monodepth2 for the baseline rows of Table 1;
  * Sec. 3.1.1, Eq. 2 -- AlignNet, predicting the scale s and residual translation dt of
    t* = s t_cp + dt (`AlignNet`); Sec. 3.1.2 -- the residual PoseNet of Optim_R (`PoseNet`);
    both are Monodepth2's pose network (ResNet-18 on a 6-channel image pair, outputs x 0.01);
  * `disp_to_depth` of Monodepth2; loading ImageNet and released GasMono/Monodepth2 checkpoints
    from local files, strictly (`load_imagenet_weights`, `load_model_folder`);
  * a command line: `python gasmono.py --inspect FOLDER` and `python gasmono.py --benchmark` (timings at each
    --precision, alternated, beside the authors' net).

Mixed precision (`autocast`): under bf16/fp16 autocast the disparities and pose outputs come out in fp32 (they
feed the geometry), and CRPE's depthwise convolutions run in fp32 (faster on CPU); without autocast nothing changes.

Input normalisation happens once, here, inside the encoders (`normalize_image`): the ResNet-18
encoders use Monodepth2's (x - 0.45) / 0.225; MPViT uses the ImageNet mean/std its ImageNet
weights were trained with (the authors feed MPViT raw [0,1] images; `authors_mode` does that).

Authors' quirks and what we do (`authors_mode=True` reproduces the released forward exactly):
  * Convex upsampling: the authors copied RAFT's flow upsampling, which multiplies the input by 8
    (the flow-pixel factor), so scales 1-3 leave the sigmoid range (0,1) for (0,8), while scale 0
    (no mask applied) stays in (0,1). Ours upsamples the sigmoid disparity itself -- a convex
    combination stays in (0,1) -- and applies the scale-0 mask too (factor 1: a learned convex
    3x3 refinement), so every scale is treated alike and every released parameter is used.
  * AlignNet: the authors' scale is 0.01 * (mean of one conv channel), which starts near 0 and
    so switches the translation off at the start of training; ours is s = s_0 exp(b tanh(raw / b))
    with a zero-initialised last conv: exactly s = s_0, dt = 0 at initialisation, s > 0 always, and
    log s moves at the conv's own rate (no 0.01 factor: behind it log s moved ~3e-4 per Adam step and
    stayed within 0.1% of 1 over a whole training run, measured), bounded within a factor e^b of s_0.
  * PoseNet as Optim_R's residual (`residual=True`): its last conv is zero-initialised too, so T_r
    starts at the identity and Optim_R begins from T* exactly instead of adding Monodepth2's random
    initial rotation to it.
  * Their 8-channel AlignNet and 14-channel PoseNet heads are Monodepth2's decoder built for two
    frame slots; only slot 0 is read (dt = ch 0-2, s = ch 3; axis-angle = ch 0-2, translation =
    ch 3-5). We keep the layout so their files load, and read the same channels.
"""
import argparse
import json
import math
import os
import statistics
import sys
import time
from collections import OrderedDict

import torch
import torch.nn as nn
import torch.nn.functional as F

MONODEPTH2_MEAN = 0.45  # Monodepth2 ResnetEncoder: x = (x - 0.45) / 0.225
MONODEPTH2_STD = 0.225
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # timm IMAGENET_DEFAULT_MEAN, used by MPViT's ImageNet training
IMAGENET_STD = (0.229, 0.224, 0.225)
NUM_SCALES = 4  # Monodepth2 / GasMono: disparities at scales 0-3
DECODER_CHANNELS = (16, 32, 64, 128, 256)  # Monodepth2 / GasMono depth decoder
SE_REDUCTION = 16  # GasMono AttModule (squeeze-excitation, Hu et al. 2018)
MASK_SCALE = 0.25  # RAFT: mask = 0.25 * mask_head(features)
AUTHORS_DISP_FACTOR = 8.0  # RAFT's flow factor, kept by the authors' upsample_disp
RESNET18_BLOCKS = (2, 2, 2, 2)  # torchvision resnet18
RESNET_CHANNELS = (64, 64, 128, 256, 512)  # Monodepth2 ResnetEncoder.num_ch_enc
POSE_HEAD_CHANNELS = 256  # Monodepth2 PoseDecoder
OUTPUT_SCALE = 0.01  # Monodepth2 PoseDecoder: outputs scaled by 0.01
LOG_SCALE_BOUND = math.log(1000.0)  # ours: AlignNet's |log(s / s_0)| stays below this (tanh): s within 1000x of s_0
ALIGN_OUT_CHANNELS = 8  # GasMono TransDecoder: 2 frame slots x (dt 3, scale 1)
POSE_OUT_CHANNELS = 14  # GasMono PoseDecoder: 2 frame slots x (axis-angle 3, translation 3, scale 1)
MPVIT_PATHS = (2, 3, 3, 3)  # MPViT: paths per stage (all sizes)
MPVIT_HEADS = 8  # MPViT: attention heads (all sizes and stages)
MPVIT_DROP_PATH = 0.2  # MPViT: stochastic depth rate, rising linearly over the layers
CRPE_WINDOWS = {3: 2, 5: 3, 7: 3}  # CoaT/MPViT: crpe window size -> number of heads
LAYER_NORM_EPS = 1e-6  # MPViT MHCABlock LayerNorm
LINEAR_INIT_STD = 0.02  # MPViT init_weights: trunc_normal_(std=0.02) for Linear layers
TORCHVISION_CLASSIFIER_PREFIX = "fc."  # torchvision resnet18's ImageNet classifier, unused by the encoders
METADATA_KEYS = ("height", "width", "use_stereo")  # Monodepth2 stores these in encoder.pth
FOLDER_NAMES = ("encoder", "depth", "trans_encoder", "trans", "pose_encoder", "pose")  # GasMono model folder
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}  # --precision: autocast dtype
AUTHORS_NET = "mpvit_small_authors"  # --benchmark: mpvit_small in authors_mode, the released forward

MPVIT_SIZES = {  # MPViT (Lee et al. 2022) model variants: the published sizes
    "tiny": {"layers": (1, 2, 4, 1), "dims": (64, 96, 176, 216), "mlp_ratio": 2},
    "xsmall": {"layers": (1, 2, 4, 1), "dims": (64, 128, 192, 256), "mlp_ratio": 4},
    "small": {"layers": (1, 3, 6, 3), "dims": (64, 128, 216, 288), "mlp_ratio": 4},
    "base": {"layers": (1, 3, 8, 3), "dims": (128, 224, 368, 480), "mlp_ratio": 4},
}


def autocast(device, precision):
    """torch.autocast of --precision on `device` (fp32: disabled). bf16 runs on CPU and CUDA, fp16 on CUDA."""
    return torch.autocast(device.type, dtype=PRECISIONS[precision], enabled=precision != "fp32")


def normalize_image(x, mean, std):
    """The one place inputs are normalised: (x - mean) / std, x (B,C,H,W) in [0,1]; mean/std float or per channel."""
    mean = torch.as_tensor(mean, dtype=x.dtype, device=x.device).reshape(1, -1, 1, 1)
    std = torch.as_tensor(std, dtype=x.dtype, device=x.device).reshape(1, -1, 1, 1)
    return (x - mean) / std


def disp_to_depth(disp, min_depth, max_depth):
    """Monodepth2: sigmoid disparity -> (scaled disparity, depth), both shaped like disp."""
    # 1/depth = 1/max_depth + (1/min_depth - 1/max_depth) * disp
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


def count_parameters(module):
    """Number of distinct parameters (shared modules counted once)."""
    return sum(p.numel() for p in module.parameters())


class DropPath(nn.Module):
    """Stochastic depth (Huang et al. 2016): drop a sample's residual branch with probability p in training."""

    def __init__(self, p):
        super().__init__()
        self.p = p

    def forward(self, x):
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)  # (B,1,...)
        return x * mask / keep


# ---------------------------------------------------------------------------
# ResNet-18 (torchvision parameter names) and Monodepth2's multi-image encoder
# ---------------------------------------------------------------------------

class BasicBlock(nn.Module):
    """torchvision BasicBlock: two 3x3 conv+BN with an identity (or 1x1 conv+BN) shortcut."""

    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class ResNet18(nn.Module):
    """torchvision's resnet18 trunk (same parameter names), without the ImageNet classifier `fc`."""

    def __init__(self, in_channels=3):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = RESNET_CHANNELS[1:]
        for i, (blocks, width) in enumerate(zip(RESNET18_BLOCKS, widths)):
            c_in = widths[max(i - 1, 0)]
            stride = 1 if i == 0 else 2
            layer = [BasicBlock(c_in, width, stride)] + [BasicBlock(width, width, 1) for _ in range(blocks - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
        for m in self.modules():  # torchvision / Monodepth2 initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)


class ResNetEncoder(nn.Module):
    """Monodepth2's ResnetEncoder (ResNet-18): k images stacked as 3k input channels -> 5 feature maps.

    Features: (B,64,H/2,W/2), (B,64,H/4,W/4), (B,128,H/8,W/8), (B,256,H/16,W/16), (B,512,H/32,W/32).
    Input normalisation: Monodepth2's (x - 0.45) / 0.225 on every channel. The state dict uses
    Monodepth2's names (`encoder.conv1.weight`, ...); Monodepth2's files also hold the unused
    torchvision classifier `encoder.fc.*`, which loading ignores (CLASSIFIER_PREFIX).
    """

    CLASSIFIER_PREFIX = "encoder.fc."

    def __init__(self, num_input_images=1):
        super().__init__()
        self.num_input_images = num_input_images
        self.num_ch_enc = list(RESNET_CHANNELS)
        self.encoder = ResNet18(3 * num_input_images)

    def forward(self, x):
        x = normalize_image(x, MONODEPTH2_MEAN, MONODEPTH2_STD)  # (B,3k,H,W)
        net = self.encoder
        f0 = net.relu(net.bn1(net.conv1(x)))  # (B,64,H/2,W/2)
        f1 = net.layer1(net.maxpool(f0))  # (B,64,H/4,W/4)
        f2 = net.layer2(f1)  # (B,128,H/8,W/8)
        f3 = net.layer3(f2)  # (B,256,H/16,W/16)
        f4 = net.layer4(f3)  # (B,512,H/32,W/32)
        return [f0, f1, f2, f3, f4]


# ---------------------------------------------------------------------------
# MPViT (Lee et al., CVPR 2022), depth variant of MonoViT / GasMono
# ---------------------------------------------------------------------------

class ConvBN(nn.Module):
    """MPViT Conv2d_BN: conv (no bias) + BatchNorm + optional Hardswish; conv ~ N(0, 2/fan_out)."""

    def __init__(self, c_in, c_out, kernel=1, stride=1, act=False):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out)
        self.act_layer = nn.Hardswish() if act else nn.Identity()
        nn.init.normal_(self.conv.weight, 0.0, math.sqrt(2.0 / (kernel * kernel * c_out)))

    def forward(self, x):
        return self.act_layer(self.bn(self.conv(x)))


class DWConvBN(nn.Module):
    """MPViT DWConv2d_BN: depthwise kxk conv, pointwise 1x1 conv, BatchNorm, Hardswish."""

    def __init__(self, channels, kernel, stride):
        super().__init__()
        self.dwconv = nn.Conv2d(channels, channels, kernel, stride, (kernel - 1) // 2, groups=channels, bias=False)
        self.pwconv = nn.Conv2d(channels, channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(channels)
        self.act = nn.Hardswish()
        for conv in (self.dwconv, self.pwconv):  # MPViT: N(0, 2 / (k*k*c_out))
            nn.init.normal_(conv.weight, 0.0, math.sqrt(2.0 / (conv.kernel_size[0] ** 2 * channels)))

    def forward(self, x):
        return self.act(self.bn(self.pwconv(self.dwconv(x))))


class MultiPathPatchEmbed(nn.Module):
    """MPViT Patch_Embed_stage: `num_path` 3x3 depthwise-separable embeddings in sequence, the first strided.

    Path j sees the output of path j-1, so later paths have larger receptive fields; each feeds its
    own transformer path. Returns a list of `num_path` (B,C,H/s,W/s) maps.
    """

    def __init__(self, channels, num_path, stride):
        super().__init__()
        self.patch_embeds = nn.ModuleList(
            # named `patch_conv` as in the MPViT checkpoints
            nn.Sequential(OrderedDict(patch_conv=DWConvBN(channels, 3, stride if j == 0 else 1)))
            for j in range(num_path))

    def forward(self, x):
        outputs = []
        for embed in self.patch_embeds:
            x = embed(x)  # (B,C,H/s,W/s)
            outputs.append(x)
        return outputs


class ConvPosEnc(nn.Module):
    """Convolutional position encoding (CoaT / CPVT): tokens + depthwise 3x3 conv of the token map."""

    def __init__(self, dim, kernel=3):
        super().__init__()
        self.proj = nn.Conv2d(dim, dim, kernel, 1, kernel // 2, groups=dim)

    def forward(self, x, size):
        B, N, C = x.shape
        feat = x.transpose(1, 2).reshape(B, C, size[0], size[1])  # (B,C,H,W)
        return (self.proj(feat) + feat).flatten(2).transpose(1, 2)  # (B,N,C)


class ConvRelPosEnc(nn.Module):
    """Convolutional relative position encoding (CoaT): Q * DWConv(V), windows 3/5/7 over head groups."""

    def __init__(self, head_dim, num_heads, windows=CRPE_WINDOWS):
        super().__init__()
        if sum(windows.values()) != num_heads:
            raise ValueError(f"crpe windows {windows} cover {sum(windows.values())} heads, not {num_heads}")
        self.channel_splits = [heads * head_dim for heads in windows.values()]
        self.conv_list = nn.ModuleList(
            nn.Conv2d(c, c, w, padding=w // 2, groups=c) for w, c in zip(windows, self.channel_splits))

    def forward(self, q, v, size):
        B, h, N, Ch = q.shape
        # in the weights' dtype (fp32) under autocast: on CPU (oneDNN) the backward of a 5x5/7x7 depthwise conv is
        # 4-5x faster in fp32 than in bf16, channels_last (measured); a no-op without autocast
        with torch.autocast(v.device.type, enabled=False):
            v_img = v.to(self.conv_list[0].weight.dtype).transpose(-1, -2).reshape(B, h * Ch, size[0], size[1])
            parts = torch.split(v_img, self.channel_splits, dim=1)
            conv_v = torch.cat([conv(p) for conv, p in zip(self.conv_list, parts)], dim=1)  # (B,h*Ch,H,W)
        return q * conv_v.to(q.dtype).reshape(B, h, Ch, N).transpose(-1, -2)  # (B,h,N,Ch)


class FactorAttention(nn.Module):
    """Factorised attention with convolutional relative position encoding (MPViT FactorAtt_ConvRelPosEnc), Eq. 3."""

    def __init__(self, dim, num_heads, crpe):
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5  # 1/sqrt(C), C = channels per head
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.crpe = crpe  # shared with the enclosing path (same module object)

    def forward(self, x, size):
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)  # (3,B,h,N,Ch)
        q, k, v = qkv.unbind(0)  # (B,h,N,Ch) each
        # Eq. 3: FactorAtt(Q,K,V) = Q/sqrt(C) (softmax(K)^T V), softmax over the N tokens
        context = k.softmax(dim=2).transpose(-1, -2) @ v  # (B,h,Ch,Ch)
        out = self.scale * (q @ context) + self.crpe(q, v, size)  # (B,h,N,Ch)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))  # (B,N,C)


class Mlp(nn.Module):
    """Transformer feed-forward: Linear, GELU, Linear."""

    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class MHCABlock(nn.Module):
    """One MPViT layer: x = cpe(x); x += FactorAtt(LN(x)); x += MLP(LN(x)), with stochastic depth."""

    def __init__(self, dim, num_heads, mlp_ratio, drop_path, cpe, crpe):
        super().__init__()
        self.cpe = cpe  # shared by all layers of a path: appears under each layer's name too
        self.crpe = crpe
        self.factoratt_crpe = FactorAttention(dim, num_heads, crpe)
        self.mlp = Mlp(dim, dim * mlp_ratio)
        self.drop_path = DropPath(drop_path)
        self.norm1 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.norm2 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)

    def forward(self, x, size):
        x = self.cpe(x, size)  # (B,N,C)
        x = x + self.drop_path(self.factoratt_crpe(self.norm1(x), size))  # (B,N,C)
        return x + self.drop_path(self.mlp(self.norm2(x)))  # (B,N,C)


class MHCAEncoder(nn.Module):
    """One transformer path of a stage: `num_layers` MHCABlocks sharing one cpe and one crpe."""

    def __init__(self, dim, num_layers, num_heads, mlp_ratio, drop_paths):
        super().__init__()
        self.cpe = ConvPosEnc(dim)
        self.crpe = ConvRelPosEnc(dim // num_heads, num_heads)
        self.MHCA_layers = nn.ModuleList(
            MHCABlock(dim, num_heads, mlp_ratio, drop_paths[i], self.cpe, self.crpe) for i in range(num_layers))

    def forward(self, x):
        B, C, H, W = x.shape
        tokens = x.flatten(2).transpose(1, 2)  # (B,N,C)
        for layer in self.MHCA_layers:
            tokens = layer(tokens, (H, W))  # (B,N,C)
        return tokens.transpose(1, 2).reshape(B, C, H, W)  # (B,C,H,W)


class InvertedResidual(nn.Module):
    """MPViT's local path (ResBlock, `InvRes`): x + 1x1 conv-BN(dw 3x3 conv-BN-Hardswish(1x1 conv-BN-Hardswish(x)))."""

    def __init__(self, channels):
        super().__init__()
        self.conv1 = ConvBN(channels, channels, act=True)
        self.dwconv = nn.Conv2d(channels, channels, 3, 1, 1, groups=channels, bias=False)
        self.norm = nn.BatchNorm2d(channels)
        self.act = nn.Hardswish()
        self.conv2 = ConvBN(channels, channels)
        nn.init.normal_(self.dwconv.weight, 0.0, math.sqrt(2.0 / 9))  # MPViT: fan_out // groups = 3*3

    def forward(self, x):
        feat = self.act(self.norm(self.dwconv(self.conv1(x))))  # (B,C,H,W)
        return x + self.conv2(feat)


class MHCAStage(nn.Module):
    """MPViT stage: local path + one transformer path per embedding, concatenated and fused by a 1x1 conv."""

    def __init__(self, dim, out_dim, num_layers, num_heads, mlp_ratio, num_path, drop_paths):
        super().__init__()
        self.mhca_blks = nn.ModuleList(
            MHCAEncoder(dim, num_layers, num_heads, mlp_ratio, drop_paths) for _ in range(num_path))
        self.InvRes = InvertedResidual(dim)
        self.aggregate = ConvBN(dim * (num_path + 1), out_dim, act=True)

    def forward(self, inputs):
        outputs = [self.InvRes(inputs[0])] + [path(x) for x, path in zip(inputs, self.mhca_blks)]  # (B,C,h,w) each
        return self.aggregate(torch.cat(outputs, dim=1))  # (B,C_out,h,w)


class MPViTEncoder(nn.Module):
    """MPViT encoder as MonoViT/GasMono use it: 5 feature maps at 1/2, 1/4, 1/8, 1/16, 1/32.

    Stem: two conv3x3-BN-Hardswish, 3 -> C/2 (stride 2) -> C (stride 1), the 1/2 feature; then 4
    stages, each a strided multi-path patch embedding and an MHCAStage whose output has the next
    stage's width (the last keeps its own). `small` has exactly the names and shapes of the
    MPViT authors' ImageNet mpvit_small.pth (without `cls_head.*`) and of GasMono's encoder.pth.
    Input normalisation: ImageNet mean/std (ours); none in `authors_mode` (they feed [0,1]).
    """

    CLASSIFIER_PREFIX = "cls_head."

    def __init__(self, size="small", authors_mode=False, drop_path_rate=MPVIT_DROP_PATH):
        super().__init__()
        if size not in MPVIT_SIZES:
            raise ValueError(f"unknown MPViT size {size!r}; choose one of {list(MPVIT_SIZES)}")
        cfg = MPVIT_SIZES[size]
        dims, layers = cfg["dims"], cfg["layers"]
        self.size, self.authors_mode = size, authors_mode
        self.num_ch_enc = [dims[0]] + list(dims[1:]) + [dims[-1]]
        rates = torch.linspace(0, drop_path_rate, sum(layers)).tolist()  # rising linearly over all layers
        starts = [sum(layers[:i]) for i in range(4)]
        self.stem = nn.Sequential(ConvBN(3, dims[0] // 2, 3, 2, act=True),
                                  ConvBN(dims[0] // 2, dims[0], 3, 1, act=True))
        self.patch_embed_stages = nn.ModuleList(MultiPathPatchEmbed(dims[i], MPVIT_PATHS[i], 2) for i in range(4))
        self.mhca_stages = nn.ModuleList(
            MHCAStage(dims[i], dims[min(i + 1, 3)], layers[i], MPVIT_HEADS, cfg["mlp_ratio"], MPVIT_PATHS[i],
                      rates[starts[i]:starts[i] + layers[i]])
            for i in range(4))
        for m in self.modules():  # MPViT init_weights
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=LINEAR_INIT_STD)
                nn.init.zeros_(m.bias)

    def forward(self, x):
        if not self.authors_mode:
            x = normalize_image(x, IMAGENET_MEAN, IMAGENET_STD)  # (B,3,H,W)
        x = self.stem(x)  # (B,C0,H/2,W/2)
        features = [x]
        for embed, stage in zip(self.patch_embed_stages, self.mhca_stages):
            x = stage(embed(x))  # (B,C_next,h/2,w/2)
            features.append(x)
        return features


# ---------------------------------------------------------------------------
# Depth decoders
# ---------------------------------------------------------------------------

class Conv3x3(nn.Module):
    """Monodepth2 Conv3x3: reflection pad 1 + 3x3 conv."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(c_in, c_out, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Monodepth2 ConvBlock: Conv3x3 + ELU."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.conv = Conv3x3(c_in, c_out)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


class SEFusion(nn.Module):
    """GasMono AttModule: squeeze-excitation over concat(a, b), then 1x1 conv + ReLU to `c_out` channels."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.fc = nn.Sequential(nn.Linear(c_in, c_in // SE_REDUCTION, bias=False), nn.ReLU(inplace=True),
                                nn.Linear(c_in // SE_REDUCTION, c_in, bias=False))
        self.conv_se = nn.Conv2d(c_in, c_out, 1)

    def forward(self, a, b):
        x = torch.cat([a, b], dim=1)  # (B,c_in,h,w)
        weights = torch.sigmoid(self.fc(x.mean(dim=(2, 3))))  # (B,c_in)
        return F.relu(self.conv_se(x * weights[:, :, None, None]))  # (B,c_out,h,w)


def upsample2(x):
    """Nearest-neighbour 2x upsampling (Monodepth2)."""
    return F.interpolate(x, scale_factor=2, mode="nearest")


def convex_upsample(disp, mask, factor):
    """RAFT convex upsampling: each fine pixel is a softmax-weighted mean of its coarse 3x3 neighbourhood.

    disp (B,1,h,w), mask (B,9*f*f,h,w) logits, channel k*f*f + a*f + b for neighbour k (row-major
    3x3, zero padding) and sub-pixel (a,b) -> (B,1,h*f,w*f), pixel (h*f+a, w*f+b).
    """
    B, _, h, w = disp.shape
    # up(h*f+a, w*f+b) = sum_k softmax_k(mask[k,a,b]) * disp(neighbour k of (h,w))
    weights = torch.softmax(mask.reshape(B, 9, factor * factor, h, w), dim=1)  # (B,9,f*f,h,w)
    neighbours = F.unfold(disp, kernel_size=3, padding=1).reshape(B, 9, 1, h, w)  # (B,9,1,h,w)
    up = (weights * neighbours).sum(dim=1)  # (B,f*f,h,w)
    return F.pixel_shuffle(up, factor)  # (B,1,h*f,w*f)


class DepthDecoder(nn.Module):
    """Depth decoder, 4 sigmoid disparities indexed by scale s = 0..3.

    convex=True: GasMono's decoder (layout of its depth.pth): a disparity branch (`upconv`, skip
    connections) and a mask branch (`upconv_edge`), fused at every level by squeeze-excitation
    (`atten`); per scale a sigmoid disparity head (`dispconv`, at H/2^s) and a mask head (`mask`,
    9 f^2 channels, f = 2^s) whose convex upsampling brings the disparity to full resolution:
    every output is (B,1,H,W). convex=False: Monodepth2's decoder (nearest upsampling, skips,
    ConvBlocks), outputs (B,1,H/2^s,W/2^s). Modules live in `decoder` (a ModuleList) in
    Monodepth2's order, so released depth.pth files load; `convs` indexes the same modules.
    authors_mode (convex only): their forward -- 8 x disparity at scales 1-3, no scale-0 mask.
    """

    def __init__(self, num_ch_enc, convex=True, authors_mode=False):
        super().__init__()
        self.convex, self.authors_mode = convex, authors_mode
        self.convs = self._convex_layout(num_ch_enc) if convex else self._monodepth2_layout(num_ch_enc)
        self.decoder = nn.ModuleList(self.convs.values())

    @staticmethod
    def _monodepth2_layout(enc):
        convs, dec = OrderedDict(), DECODER_CHANNELS
        for i in range(4, -1, -1):
            convs[("upconv", i, 0)] = ConvBlock(enc[-1] if i == 4 else dec[i + 1], dec[i])
            convs[("upconv", i, 1)] = ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i])
        for s in range(NUM_SCALES):
            convs[("dispconv", s)] = Conv3x3(dec[s], 1)
        return convs

    @staticmethod
    def _convex_layout(enc):
        convs, dec = OrderedDict(), DECODER_CHANNELS
        for i in range(4, -1, -1):
            c_in = enc[-1] if i == 4 else dec[i + 1]
            convs[("upconv", i, 0)] = ConvBlock(c_in, dec[i])
            convs[("upconv_edge", i, 0)] = ConvBlock(c_in, dec[i])
            convs[("atten", i, 0)] = SEFusion(2 * c_in, c_in)
            convs[("upconv", i, 1)] = ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i])
            convs[("upconv_edge", i, 1)] = ConvBlock(dec[i], dec[i])
        for s in range(NUM_SCALES):
            convs[("dispconv", s)] = Conv3x3(dec[s], 1)
            convs[("mask", s)] = nn.Sequential(nn.Conv2d(dec[s], dec[s], 3, padding=1), nn.ReLU(inplace=True),
                                               nn.Conv2d(dec[s], 9 * 4 ** s, 1))
        return convs

    def forward(self, features):
        return self._forward_convex(features) if self.convex else self._forward_monodepth2(features)

    def _up_and_skip(self, name, i, x, features):
        x = upsample2(self.convs[(name, i, 0)](x))  # (B,dec_i,2h,2w)
        if i > 0:
            x = torch.cat([x, features[i - 1]], dim=1)  # (B,dec_i+enc_{i-1},2h,2w)
        return self.convs[(name, i, 1)](x)  # (B,dec_i,2h,2w)

    def _forward_monodepth2(self, features):
        x, disps = features[-1], {}
        for i in range(4, -1, -1):
            x = self._up_and_skip("upconv", i, x, features)
            if i < NUM_SCALES:
                disps[i] = torch.sigmoid(self.convs[("dispconv", i)](x).float())  # (B,1,H/2^i,W/2^i) fp32
        return [disps[s] for s in range(NUM_SCALES)]

    def _forward_convex(self, features):
        x = y = features[-1]
        disps = {}
        for i in range(4, -1, -1):
            x = self.convs[("atten", i, 0)](x, y)  # disparity branch, SE-fused with the mask branch
            x = self._up_and_skip("upconv", i, x, features)  # (B,dec_i,H/2^i,W/2^i)
            y = self.convs[("upconv_edge", i, 1)](upsample2(self.convs[("upconv_edge", i, 0)](y)))  # mask branch
            if i < NUM_SCALES:
                disps[i] = self._full_resolution_disp(x, y, i)  # (B,1,H,W)
        return [disps[s] for s in range(NUM_SCALES)]

    def _full_resolution_disp(self, x, y, s):
        disp = torch.sigmoid(self.convs[("dispconv", s)](x).float())  # (B,1,H/2^s,W/2^s) fp32 under autocast
        if self.authors_mode and s == 0:
            return disp  # the authors apply no mask at scale 0
        mask = MASK_SCALE * self.convs[("mask", s)](y)  # (B,9*4^s,H/2^s,W/2^s)
        factor = AUTHORS_DISP_FACTOR if self.authors_mode else 1.0
        return convex_upsample(factor * disp, mask, 2 ** s)  # (B,1,H,W)


# ---------------------------------------------------------------------------
# Depth network registry
# ---------------------------------------------------------------------------

class DepthNet(nn.Module):
    """Encoder + depth decoder: img (B,3,H,W) in [0,1] -> list of 4 disparities (scales 0..3)."""

    def __init__(self, encoder, decoder):
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder

    def forward(self, img):
        return self.decoder(self.encoder(img))


DEPTH_NETS = {  # name -> (encoder: "resnet18" or an MPViT size, convex decoder?)
    "resnet18": ("resnet18", False),  # Monodepth2 (Table 1 baseline rows)
    "resnet18_convex": ("resnet18", True),
    **{f"mpvit_{size}": (size, True) for size in MPVIT_SIZES},  # GasMono: MPViT + convex decoder
}


def build_depth_net(name, authors_mode=False):
    """Depth network `name` from DEPTH_NETS; authors_mode reproduces the released forward (see module doc)."""
    if name not in DEPTH_NETS:
        raise ValueError(f"unknown depth net {name!r}; choose one of {list(DEPTH_NETS)}")
    encoder_name, convex = DEPTH_NETS[name]
    encoder = ResNetEncoder() if encoder_name == "resnet18" else MPViTEncoder(encoder_name, authors_mode)
    return DepthNet(encoder, DepthDecoder(encoder.num_ch_enc, convex, authors_mode))


# ---------------------------------------------------------------------------
# AlignNet and PoseNet (Monodepth2's pose network on an image pair)
# ---------------------------------------------------------------------------

class PairHead(nn.Module):
    """Monodepth2 PoseDecoder for one pair: 1x1 conv 512->256, two 3x3 convs, 1x1 conv -> mean over space."""

    def __init__(self, out_channels, in_channels=RESNET_CHANNELS[-1]):
        super().__init__()
        c = POSE_HEAD_CHANNELS
        self.net = nn.ModuleList([nn.Conv2d(in_channels, c, 1), nn.Conv2d(c, c, 3, 1, 1), nn.Conv2d(c, c, 3, 1, 1),
                                  nn.Conv2d(c, out_channels, 1)])

    def forward(self, feat):
        x = feat  # (B,512,h,w)
        for conv in self.net[:-1]:
            x = F.relu(conv(x))  # (B,256,h,w)
        return self.net[-1](x).float().mean(dim=(2, 3))  # (B,out_channels) fp32 under autocast: poses are geometry


class AlignNet(nn.Module):
    """AlignNet (Sec. 3.1.1): (target, source) pair -> scale s (B,1) and residual translation dt (B,3), Eq. 2.

    Ours: log s = log s_0 + b tanh(raw_s / b) (b = LOG_SCALE_BOUND) and dt = 0.01 raw_dt, with a
    zero-initialised last conv, so s = s_0 (`init_scale`, default 1) and dt = 0 exactly at initialisation,
    s > 0 always, and log s moves as fast as the conv's output. authors_mode: their default init and
    s = 0.01 raw_s (starting near 0). Both read the authors' slot-0 channels: dt = 0-2, s = 3.
    The pair is stacked as given, (img_t, img_s); the authors stack frames in temporal order and
    negate dt for frame -1 (their trainer), which callers reproduce if they need it.
    """

    def __init__(self, authors_mode=False, init_scale=1.0):
        super().__init__()
        if not (math.isfinite(init_scale) and init_scale > 0):
            raise ValueError(f"AlignNet init_scale {init_scale}: give a positive finite scale")
        self.authors_mode, self.log_init_scale = authors_mode, math.log(init_scale)
        self.encoder = ResNetEncoder(num_input_images=2)
        self.decoder = PairHead(ALIGN_OUT_CHANNELS)
        if not authors_mode:
            zero_last_conv(self.decoder)

    def forward(self, img_t, img_s):
        raw = self.decoder(self.encoder(torch.cat([img_t, img_s], dim=1))[-1])  # (B,8)
        dt = OUTPUT_SCALE * raw[:, 0:3]  # (B,3)
        if self.authors_mode:
            return OUTPUT_SCALE * raw[:, 3:4], dt
        log_scale = self.log_init_scale + LOG_SCALE_BOUND * torch.tanh(raw[:, 3:4] / LOG_SCALE_BOUND)  # (B,1)
        return torch.exp(log_scale), dt  # Eq. 2 uses them as t* = s t_cp + dt


def zero_last_conv(head):
    """Zero a PairHead's output conv: the head then outputs exactly 0 until its first update."""
    nn.init.zeros_(head.net[-1].weight)
    nn.init.zeros_(head.net[-1].bias)


class PoseNet(nn.Module):
    """PoseNet (Monodepth2; Sec. 3.1.2 residual pose): pair -> axis-angle (B,3), translation (B,3), x 0.01.

    Monodepth2's initialisation; `residual=True` (Optim_R's T_r) zero-initialises the last conv, so T_r
    starts at the identity. Reads the authors' slot-0 channels 0-5 of their 14-channel head.
    """

    def __init__(self, residual=False):
        super().__init__()
        self.encoder = ResNetEncoder(num_input_images=2)
        self.decoder = PairHead(POSE_OUT_CHANNELS)
        if residual:
            zero_last_conv(self.decoder)

    def forward(self, img_t, img_s):
        raw = OUTPUT_SCALE * self.decoder(self.encoder(torch.cat([img_t, img_s], dim=1))[-1])  # (B,14)
        return raw[:, 0:3], raw[:, 3:6]


# ---------------------------------------------------------------------------
# Checkpoints: strict, validated loading from local files
# ---------------------------------------------------------------------------

class CheckpointError(ValueError):
    """A checkpoint file is unreadable or does not match its network; the message names the file and key."""


def read_checkpoint(path):
    """torch.load(path, weights_only=True) on CPU, with errors that name the file."""
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated, not a torch file, or holding arbitrary pickled objects
        raise CheckpointError(f"{path}: torch.load(weights_only=True) failed ({type(err).__name__}: {err}); "
                              "the file is truncated or not a PyTorch state dict") from err


def _classifier_prefix(module):
    return getattr(type(module), "CLASSIFIER_PREFIX", None)


def check_state_dict(module, state, source, ignore_prefix=None):
    """Validate `state` against `module` (names and shapes, strict) without loading; returns the tensors to load.

    Ignored: METADATA_KEYS and keys starting with ignore_prefix (an unused classifier).
    Raises CheckpointError naming `source` and the first mismatched key in the file's order
    (unexpected or shape mismatch), else the first missing key in the module's order.
    """
    if not isinstance(state, dict):
        raise CheckpointError(f"{source}: holds a {type(state).__name__}, not a state dict")
    expected = module.state_dict()
    kept = {k: v for k, v in state.items()
            if k not in METADATA_KEYS and not (ignore_prefix and k.startswith(ignore_prefix))}
    unexpected = [k for k in kept if k not in expected]
    wrong = [k for k in kept if k in expected and not (torch.is_tensor(kept[k]) and kept[k].shape == expected[k].shape)]
    missing = [k for k in expected if k not in kept]
    if not (unexpected or wrong or missing):
        return kept
    name = type(module).__name__
    bad = set(unexpected) | set(wrong)
    first = next((k for k in kept if k in bad), None)  # in the file's order
    if first is None:
        what = f"missing key '{missing[0]}' (expected shape {tuple(expected[missing[0]].shape)})"
    elif first not in expected:
        what = f"unexpected key '{first}' (not in {name})"
    else:
        got = tuple(kept[first].shape) if torch.is_tensor(kept[first]) else type(kept[first]).__name__
        what = f"shape mismatch at key '{first}': file {got}, {name} expects {tuple(expected[first].shape)}"
    raise CheckpointError(f"{source}: {what}; {len(unexpected)} unexpected, {len(missing)} missing, "
                          f"{len(wrong)} mis-shaped keys. Is this the file for this network and size?")


def load_checked(module, state, source, ignore_prefix=None):
    """Validate everything, then load_state_dict(strict=True): a mismatch leaves the module untouched."""
    module.load_state_dict(check_state_dict(module, state, source, ignore_prefix), strict=True)


def load_imagenet_weights(encoder, path):
    """Load ImageNet weights from a local file into a ResNetEncoder or an MPViTEncoder, strictly.

    ResNetEncoder: torchvision's resnet18 file (its `fc.*` ignored); with k stacked images the first
    conv is Monodepth2's: the ImageNet weight repeated k times along input channels, divided by k.
    MPViTEncoder: the MPViT authors' file, a dict with key `model` (its `cls_head.*` ignored).
    """
    state = read_checkpoint(path)
    if isinstance(encoder, MPViTEncoder):
        if not (isinstance(state, dict) and "model" in state):
            raise CheckpointError(f"{path}: expected the MPViT authors' ImageNet file, a dict with key 'model'")
        load_checked(encoder, state["model"], path, MPViTEncoder.CLASSIFIER_PREFIX)
    elif isinstance(encoder, ResNetEncoder):
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: holds a {type(state).__name__}, not torchvision's resnet18 state dict")
        state, k = dict(state), encoder.num_input_images
        w = state.get("conv1.weight")  # (64,3,7,7) in torchvision's file
        if k > 1 and torch.is_tensor(w) and w.shape[1] == 3:
            state["conv1.weight"] = w.repeat(1, k, 1, 1) / k  # Monodepth2: cat([w] * k, 1) / k, (64,3k,7,7)
        load_checked(encoder.encoder, state, path, TORCHVISION_CLASSIFIER_PREFIX)
    else:
        raise TypeError(f"ImageNet weights exist for ResNetEncoder and MPViTEncoder, not {type(encoder).__name__}")


def folder_nets(depth_net, align_net=None, pose_net=None):
    """The Monodepth2/GasMono model-folder names of each network part: {"encoder": ..., "depth": ..., ...}."""
    nets = {"encoder": depth_net.encoder, "depth": depth_net.decoder}
    if align_net is not None:
        nets.update(trans_encoder=align_net.encoder, trans=align_net.decoder)
    if pose_net is not None:
        nets.update(pose_encoder=pose_net.encoder, pose=pose_net.decoder)
    return nets


def load_model_folder(folder, nets):
    """Load <folder>/<name>.pth into each nets[name] strictly; every file is validated before any is loaded.

    Returns the metadata stored beside the encoder weights (Monodepth2's height/width/use_stereo), if any.
    """
    unknown = [name for name in nets if name not in FOLDER_NAMES]
    if unknown:
        raise ValueError(f"unknown model-folder names {unknown}; use {list(FOLDER_NAMES)}")
    states, metadata = {}, {}
    for name, module in nets.items():
        path = os.path.join(folder, name + ".pth")
        state = read_checkpoint(path)
        states[name] = check_state_dict(module, state, path, _classifier_prefix(module))
        if name == "encoder":
            metadata = {k: state[k] for k in METADATA_KEYS if k in state}
    for name, module in nets.items():
        module.load_state_dict(states[name], strict=True)
    return metadata


def save_model_folder(folder, nets, height=None, width=None):
    """Save each nets[name] as <folder>/<name>.pth (Monodepth2 convention, atomic); encoder.pth gets height/width."""
    os.makedirs(folder, exist_ok=True)
    for name, module in nets.items():
        state = module.state_dict()
        if name == "encoder" and height is not None:
            state.update(height=height, width=width, use_stereo=False)
        path = os.path.join(folder, name + ".pth")
        torch.save(state, path + ".tmp")
        os.replace(path + ".tmp", path)


def infer_depth_net(encoder_state, depth_state, source):
    """Which DEPTH_NETS entry an encoder.pth / depth.pth pair holds (from key names and shapes)."""
    convex = "decoder.2.fc.0.weight" in depth_state  # the SE block of the convex decoder's first level
    if "encoder.conv1.weight" in encoder_state:
        return "resnet18_convex" if convex else "resnet18"
    try:
        dims = tuple(encoder_state[f"mhca_stages.{i}.InvRes.conv1.conv.weight"].shape[0] for i in range(4))
    except KeyError as err:
        raise CheckpointError(f"{source}/encoder.pth: neither a ResNet-18 nor an MPViT encoder (no key {err})") from err
    for size, cfg in MPVIT_SIZES.items():
        if cfg["dims"] == dims:
            return f"mpvit_{size}"
    raise CheckpointError(f"{source}/encoder.pth: MPViT stage widths {dims} match no size in MPVIT_SIZES")


# ---------------------------------------------------------------------------
# Command line: --inspect and --benchmark
# ---------------------------------------------------------------------------

def inspect_folder(folder, depth_net=None):
    """Load a model folder strictly and print each network's parameter count."""
    if depth_net is None:
        depth_net = infer_depth_net(read_checkpoint(os.path.join(folder, "encoder.pth")),
                                    read_checkpoint(os.path.join(folder, "depth.pth")), folder)
    depth = build_depth_net(depth_net)
    def present(*names):
        return any(os.path.isfile(os.path.join(folder, f"{n}.pth")) for n in names)

    align = AlignNet() if present("trans_encoder", "trans") else None
    pose = PoseNet() if present("pose_encoder", "pose") else None
    nets = folder_nets(depth, align, pose)
    metadata = load_model_folder(folder, nets)
    print(f"{folder}: depth net {depth_net}" + "".join(f", {k}={v}" for k, v in metadata.items()))
    for name, module in nets.items():
        print(f"  {name + '.pth':18s} {type(module).__name__:15s} {count_parameters(module):>12,d} parameters")


def _bench_model(name):
    if name == AUTHORS_NET:
        return build_depth_net("mpvit_small", authors_mode=True)
    if name == "alignnet":
        return AlignNet()
    if name == "posenet":
        return PoseNet()
    return build_depth_net(name)


def _run(model, imgs, precision):
    with autocast(imgs[0].device, precision):
        out = model(*imgs)
    return sum(o.float().mean() for o in out)  # scalar touching every output


def alternated_times(fns, repeats, device):
    """Median wall-clock and process-CPU seconds of each fn, after one warm-up each, the fns run in turn
    (A B A B ...) so that a load change on a shared machine hits all alike."""
    for fn in fns:
        fn()
    wall, cpu = [[] for _ in fns], [[] for _ in fns]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            wall0, cpu0 = time.perf_counter(), time.process_time()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            wall[k].append(time.perf_counter() - wall0)
            cpu[k].append(time.process_time() - cpu0)
    return [(statistics.median(w), statistics.median(c)) for w, c in zip(wall, cpu)]


def _bench_case(name, precision, height, width, batch_size, gen, device, channels_last=False):
    """(forward, forward_backward, row) of one net at one precision."""
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    model = _bench_model(name).to(device, memory_format=memory_format)
    n_in = 2 if name in ("alignnet", "posenet") else 1
    imgs = [torch.rand(batch_size, 3, height, width, generator=gen).to(device) for _ in range(n_in)]  # (B,3,H,W)

    def forward():
        with torch.no_grad():
            _run(model.eval(), imgs, precision)

    def forward_backward():
        model.train().zero_grad()
        _run(model, imgs, precision).backward()

    row = {"net": name, "precision": precision, "channels_last": channels_last, "height": height, "width": width,
           "batch_size": batch_size, "params": count_parameters(model)}
    return forward, forward_backward, row


def benchmark(names, sizes, batch_size, repeats, precisions=("fp32",), base="resnet18", device=None,
              channels_last=False):
    """Time forward (eval, no grad) and forward+backward (train): wall-clock and process CPU seconds.

    Returns one dict per (size, net, precision); ratios are to `base` in fp32 (contiguous) at the same size,
    every case alternated with the others, of CPU seconds on CPU (robust on a shared machine), wall-clock on
    CUDA. channels_last: the other nets in that memory format.
    """
    device = device or torch.device("cpu")
    gen = torch.Generator().manual_seed(0)
    cases = [(base, "fp32")] + [(n, p) for n in names for p in precisions if (n, p) != (base, "fp32")]
    rows, col = [], 1 if device.type == "cpu" else 0  # which seconds the ratios use: (wall, cpu)[col]
    for height, width in sizes:
        built = [_bench_case(n, p, height, width, batch_size, gen, device, channels_last and k > 0)
                 for k, (n, p) in enumerate(cases)]
        fwd = alternated_times([b[0] for b in built], repeats, device)
        fb = alternated_times([b[1] for b in built], repeats, device)
        for (_, _, row), (f, f_cpu), (b, b_cpu) in zip(built, fwd, fb):
            row.update(forward_s=f, forward_cpu_s=f_cpu, forward_backward_s=b, forward_backward_cpu_s=b_cpu,
                       forward_ratio=(f, f_cpu)[col] / fwd[0][col],
                       forward_backward_ratio=(b, b_cpu)[col] / fb[0][col])
            rows.append(row)
            print(f"{row['net']:20s} {row['precision']:5s} {'cl' if row['channels_last'] else '':2s} "
                  f"{height:4d}x{width:<4d} {row['params']:>12,d} {f:8.3f} {f_cpu:8.3f} {b:8.3f} {b_cpu:8.3f} "
                  f"{row['forward_ratio']:7.2f} {row['forward_backward_ratio']:7.2f}", flush=True)
    return rows


def main(argv=None):
    bench_nets = list(DEPTH_NETS) + [AUTHORS_NET, "alignnet", "posenet"]
    parser = argparse.ArgumentParser(description="GasMono networks: inspect a model folder or benchmark them.")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--inspect", metavar="FOLDER", help="load a model folder strictly, print parameter counts")
    mode.add_argument("--benchmark", action="store_true", help="time forward and forward+backward")
    parser.add_argument("--depth_net", choices=list(DEPTH_NETS), help="depth net of the folder (default: inferred)")
    parser.add_argument("--nets", default=",".join(bench_nets), help=f"comma-separated, from {bench_nets} "
                        f"({AUTHORS_NET}: mpvit_small in authors_mode, the released forward)")
    parser.add_argument("--base", default="resnet18", choices=bench_nets, help="ratios are to this net in fp32")
    parser.add_argument("--precision", nargs="+", default=["fp32"], choices=list(PRECISIONS),
                        help="autocast precisions, each net timed at each (fp16: CUDA only)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--tuned", action="store_true", help="nets other than --base in channels_last (train.py's "
                        "--channels_last)")
    parser.add_argument("--height", type=int, help="benchmark one size (default: 256x320 and 128x160)")
    parser.add_argument("--width", type=int)
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (median), after 1 warm-up")
    parser.add_argument("--json", metavar="FILE", help="also write the benchmark rows as JSON")
    args = parser.parse_args(argv)
    if args.inspect:
        try:
            inspect_folder(args.inspect, args.depth_net)
        except CheckpointError as err:
            sys.exit(f"error: {err}")
        return
    names = [n for n in args.nets.split(",") if n]
    bad = [n for n in names if n not in bench_nets]
    if bad or (args.height is None) != (args.width is None):
        parser.error(f"unknown nets {bad}" if bad else "give both --height and --width")
    if "fp16" in args.precision and args.device == "cpu":
        parser.error("--precision fp16 needs --device cuda; use bf16 on CPU")
    device = torch.device(args.device)
    sizes = [(args.height, args.width)] if args.height else [(256, 320), (128, 160)]
    print(f"{device}, {torch.get_num_threads()} CPU threads, batch {args.batch_size}, median of {args.repeats} runs, "
          f"alternated; seconds wall-clock and CPU; ratios of CPU seconds to {args.base} in fp32 at the same size")
    print(f"{'net':20s} {'prec':5s} {'mf':2s} {'size':9s} {'params':>12s} {'fwd':>8s} {'fwd cpu':>8s} {'f+b':>8s} "
          f"{'f+b cpu':>8s} {'fwd x':>7s} {'f+b x':>7s}")
    rows = benchmark(names, sizes, args.batch_size, args.repeats, args.precision, args.base, device, args.tuned)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
