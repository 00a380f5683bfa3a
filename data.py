"""Synthetic indoor sequences and the training-data reader of GasMono.

Implements, for the paper (Zhao et al., "GasMono", ICCV 2023):
  * synthetic sequences (README "Datasets") -- rendered rooms of different sizes (so the arbitrary
    per-sequence scale of COLMAP, Sec. 3.1, really differs), walls from strongly textured to almost
    textureless (the low-texture challenge, Sec. 1), boxes inside, and handheld trajectories of
    2-3 degrees rotation per frame (NYUv2 averages 2.28, Sec. 1), with GT depth, poses and intrinsics;
    rendered by vectorised ray casting against axis-aligned boxes, with view-independent
    (Lambertian) shading so that brightness constancy, the premise of Eq. 1 and Eq. 4, holds,
    and mip-mapped textures (anti-aliasing, so that warped images match at low resolution too);
  * the training sample of Sec. 3.1 and Sec. 4.1 -- target frame 0 with neighbours -1 and +1,
    K at the network resolution, relative poses E_{t->s} = E_s E_t^-1 (Sec. 3.1) from ground truth
    and from COLMAP coarse poses (`MonoDataset`), split files (`read_split`);
  * Monodepth2's colour augmentation, which GasMono's training code inherits, with its hue jitter and the
    authors' per-frame draws as options (`color_jitter`), and the un-augmented frames for the losses;
  * the real datasets of Sec. 4.1 -- NYUv2 raw training sequences (the authors' normalised intrinsics),
    NYUv2's 654 labelled test images, 7-Scenes (test: the first of every 10 frames of the test sequences)
    and ScanNet (zero-shot test) -- and their evaluation protocols as named data (`EVAL_PROTOCOLS`;
    the scoring itself is train.score -> losses.evaluate_depths);
  * keyframes of your own video (`extract_video`), read up to the first damaged frame of a cut-off file
    (`VideoFrames`).

On-disk layout (shared with the NYUv2 reader):
  <root>/<scene>/<frame:06d>.jpg        RGB frames
  <root>/<scene>/depth/<frame:06d>.png  GT depth, uint16 millimetres, 0 = invalid
  <root>/<scene>/intrinsics.txt         `fx fy cx cy` in pixels of the stored jpgs
  <root>/<scene>/poses_gt.txt           GT cam_from_world in poses.txt format
  <root>/{train,val,test}_files.txt     lines `scene frame l`; test scenes are never in train/val
  <root>/colmap/<scene>/poses.txt       coarse poses written by `python poses.py`

World frame of the renderer: metres, z up; a room spans [0, size] on every axis.
Camera frame (OpenCV/COLMAP): x right, y down, z forward; pixel centres at integer coordinates.
"""
import argparse
import contextlib
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

import poses

# --- rooms and boxes (ranges are this project's choice) ---
ROOM_SIZE_RANGE = (2.5, 8.0)  # room length and width (m): the per-sequence scale really differs
ROOM_HEIGHT_RANGE = (2.5, 4.0)  # ceiling height (m)
NUM_BOXES_RANGE = (2, 5)  # boxes per room, inclusive
CABINET_PROBABILITY = 0.5  # a box is a tall cabinet against a wall, else a low free-standing box
LOW_BOX_SIZE_RANGE = (0.3, 1.2)  # footprint sides of free-standing boxes (m)
LOW_BOX_HEIGHT_RANGE = (0.3, 0.9)  # below CAMERA_HEIGHT_RANGE, so the camera never enters one
CABINET_DEPTH_RANGE = (0.3, 0.5)  # thinner than WALL_MARGIN, so the camera never enters one
CABINET_WIDTH_RANGE = (0.5, 1.5)
CABINET_HEIGHT_RANGE = (1.2, 2.2)
# --- surfaces: textures live in surface coordinates (metres), so every view sees the same texel ---
TEXELS_PER_METRE = 100  # 1 cm texels
PLANE_AXES = ((1, 2), (0, 2), (0, 1))  # world axes (u, v) of a face whose normal is x, y, z; walls: v = up
TEXTURED_KINDS = ("noise", "checker", "stripes")
FLOOR_KINDS = ("planks", "checker", "noise")
BOX_KINDS = ("plain",) + TEXTURED_KINDS
DARK_COLOUR_RANGE = (0.05, 0.45)  # textured surfaces blend a dark and a light colour ...
LIGHT_COLOUR_RANGE = (0.5, 0.95)  # ... so that the texture shows in grey (SIFT, COLMAP) as well as colour
PLAIN_VARIATION = 0.02  # relative albedo variation of "almost textureless" surfaces
NOISE_OCTAVES = 5  # fractal value noise: lattice halved per octave ...
NOISE_PERSISTENCE = 0.75  # ... and amplitude times this per octave (strong fine detail) ...
NOISE_MIN_CELL_M = 0.02  # ... down to this cell: finer ones only alias (a pixel covers 1-2 cm at 320x256, 2-4 m)
NOISE_CONTRAST = 2.0  # stretch of the noise blend weight around 1/2
GRAIN_CELL_M = 0.05  # fine grain that keeps flat checker/stripe cells from being textureless ...
GRAIN_AMPLITUDE = 0.4  # ... as a relative albedo variation
POSTERS_RANGE = (1, 3)  # posters per "posters" wall, inclusive
# --- sizes (m) and tones of each texture kind: ranges drawn per surface ---
PLAIN_ALBEDO_RANGE = (0.55, 0.9)  # light, almost textureless walls and ceilings ...
PLAIN_TINT = 0.08  # ... with a slight per-channel tint
NOISE_CELL_RANGE_M = (0.1, 0.4)  # coarsest cell of a "noise" surface
CHECKER_CELL_RANGE_M = (0.1, 0.4)  # checker square side
STRIPE_PERIOD_RANGE_M = (0.08, 0.35)  # a dark and a light stripe
PLANK_WIDTH_RANGE_M = (0.1, 0.25)
PLANK_TONE_BASE, PLANK_TONE_SPAN = 0.7, 0.3  # brightness of each plank: base + span * U(0, 1)
PLANK_JOINT_M, PLANK_JOINT_TONE = 0.01, 0.5  # dark joints between planks
WOOD_COLOUR, WOOD_COLOUR_VARIATION = (0.55, 0.38, 0.22), 0.2  # RGB of a floor's wood, times 1 +- variation
POSTER_HEIGHT_RANGE_M = (0.4, 1.0)
POSTER_WIDTH_RANGE_M = (0.4, 1.2)
POSTER_BOTTOM_RANGE_M = (0.9, 1.5)  # height of a poster's lower edge above the floor: eye level
POSTER_FRAME_TONE, POSTER_FRAME_TEXELS = 0.15, 2  # the dark frame around a poster
# --- light: one fixed point light; Lambertian shading is view-independent (brightness constancy) ---
AMBIENT = 0.3
DIFFUSE = 0.8
LIGHT_RANGE_M = 3.0  # distance at which the diffuse term falls to half: 1 / (1 + (r / range)^2)
LIGHT_BELOW_CEILING_M = 0.6
# --- handheld trajectories ---
WALL_MARGIN = 0.8  # the camera keeps this far from every wall (m)
CAMERA_HEIGHT_RANGE = (1.2, 1.6)  # handheld camera height (m)
BOB_M = 0.02  # vertical hand bob amplitude (m)
PATH_WOBBLE = 0.2  # relative radius modulation of the elliptic floor path
PATH_SAMPLES = 2048  # samples of the floor path for arc-length parametrisation
# mean camera speed (m per frame), as in video kept at keyframes: at 2-5 cm per frame a 64x96 network saw under
# 1 px of depth parallax between neighbours and learned nothing; 10-16 cm gives 2-7 px and learned faster than
# 6-10 cm (measured on validation rooms)
TRANSLATION_PER_FRAME_RANGE = (0.10, 0.16)
SPEED_VARIATION = 0.3  # relative speed modulation along the path
ROTATION_PER_FRAME_RANGE = (2.0, 3.0)  # mean degrees per frame; NYUv2 averages 2.28 (GasMono Sec. 1)
PITCH_MEAN_DEG = -5.0  # looking roughly horizontally, slightly down
PITCH_AMPLITUDE_DEG = 4.0
ROLL_AMPLITUDE_DEG = 2.0
START_YAW_SPREAD_DEG = 30.0  # the first view looks towards the room centre, within this spread
SIGNAL_PERIODS = (20.0, 80.0)  # periods (frames) of the smooth random signals driving the hand
SIGNAL_COMPONENTS = 3
RATE_CALIBRATION_STEPS = 3  # fixed-point steps scaling the yaw rate to the target mean rotation
FOCAL_FRACTION = 0.8  # fx = fy = 0.8 W (NYUv2: fx = 0.81 W, the authors' normalised K)
# --- a room filmed as a person films it (render_clip: the point-cloud benchmark's clips) ---
CLIP_FPS = 30  # a phone's frame rate
CLIP_SECONDS = 15
WALK_SPEED_RANGE = (0.3, 0.5)  # m/s, a clip's mean: a person filming as they walk (handheld cameras: 0.3-1 m/s)
WALK_RADIUS_RANGE = (0.6, 1.0)  # the walk's ellipse: its semi-axes as shares of the room's half-extents less
# WALL_MARGIN (so the camera keeps that far from the walls and at least 0.6 x it from the middle)
PAN_DEG = 20.0  # the view swings about the room's middle by this (std): the person looks around
HAND_PERIODS_S = (3.0, 10.0)  # periods of the hand's slow signals (speed, pan, pitch, roll, bob)
PITCH_RANGE_DEG = (-25.0, -15.0)  # a clip's mean pitch: down at the floor and the boxes (a plain far wall above
# them: at -5 to -15 degrees the end of one clip showed it alone, over a strip of floor, and COLMAP lost the path)
MIP_LEVELS = 7  # texture pyramid levels for anti-aliasing (footprints up to 64 texels per pixel)
MIN_INCIDENCE_COS = 0.05  # caps the footprint growth at grazing angles
RAY_EPS = 1e-9  # replaces zero ray components in the slab test
# --- files ---
JPEG_QUALITY = 95
DEPTH_PNG_SCALE = 1000.0  # stored depth unit: millimetres
UINT16_MAX = 65535
SPLIT_NAMES = ("train", "val", "test")
TEST_FRACTION = 0.2  # default share of held-out test scenes
VAL_EVERY = 10  # validation frames: frame % VAL_EVERY == VAL_OFFSET, in training scenes
VAL_OFFSET = 5
SIDE = "l"  # the monocular split-file side column (Monodepth2 format)
# --- statistics ---
LOW_TEXTURE_GRADIENT = 0.01  # low texture: mean |grad I| (intensity in [0,1] per pixel) below this
LOW_TEXTURE_WINDOW = 7  # ... over a 7x7 window
SOBEL_NORM = 8.0  # a 3x3 Sobel response of a unit ramp
# --- colour augmentation (Monodepth2: ColorJitter(0.2, 0.2, 0.2, 0.1) on half of the samples; hue optional) ---
BRIGHTNESS_JITTER = 0.2
CONTRAST_JITTER = 0.2
SATURATION_JITTER = 0.2
HUE_JITTER = 0.1  # a hue shift of up to 0.1 of the colour circle (with `hue`)
AUGMENT_PROBABILITY = 0.5
LUMA_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R 601 grey, as torchvision


# ---------------------------------------------------------------------------
# Textures (surface coordinates in metres)
# ---------------------------------------------------------------------------

def texel_coords(shape):
    """Surface coordinates (u, v) in metres of the texel centres of a (h, w) texture."""
    v, u = np.meshgrid((np.arange(shape[0]) + 0.5) / TEXELS_PER_METRE,
                       (np.arange(shape[1]) + 0.5) / TEXELS_PER_METRE, indexing="ij")  # (h,w)
    return u, v


def value_noise(rng, shape, cell_m):
    """Fractal value noise in [0,1]: bicubic random lattices of `cell_m` metres, halved per octave."""
    total = np.zeros(shape, np.float32)  # (h,w)
    for octave in range(NOISE_OCTAVES):
        cell = max(cell_m / 2 ** octave, NOISE_MIN_CELL_M) * TEXELS_PER_METRE  # lattice spacing in texels
        lattice = rng.random((int(shape[0] / cell) + 2, int(shape[1] / cell) + 2)).astype(np.float32)
        upsampled = cv2.resize(lattice, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)  # (h,w)
        total += upsampled * NOISE_PERSISTENCE ** octave
    total -= total.min()
    return total / max(float(total.max()), 1e-6)


def mix(c1, c2, weight):
    """Per-texel blend (1 - w) c1 + w c2: colours (3,), weight (h,w) -> (h,w,3)."""
    return (c1 * (1 - weight[..., None]) + c2 * weight[..., None]).astype(np.float32)


def plain_texture(rng, shape):
    """An almost textureless, light, slightly tinted surface."""
    colour = rng.uniform(*PLAIN_ALBEDO_RANGE) * (1 + rng.uniform(-PLAIN_TINT, PLAIN_TINT, 3))
    variation = 1 + PLAIN_VARIATION * (value_noise(rng, shape, 1.0) - 0.5)  # (h,w)
    return (colour * variation[..., None]).astype(np.float32)


def pattern_texture(rng, kind, shape):
    """Strongly textured surfaces: "noise", "checker", "stripes" or "planks" (a wooden floor)."""
    u, v = texel_coords(shape)
    c1, c2 = rng.uniform(*DARK_COLOUR_RANGE, 3), rng.uniform(*LIGHT_COLOUR_RANGE, 3)  # contrast in grey too
    grain = 1 + GRAIN_AMPLITUDE * (value_noise(rng, shape, GRAIN_CELL_M) - 0.5)  # (h,w)
    if kind == "noise":
        weight = np.clip((value_noise(rng, shape, rng.uniform(*NOISE_CELL_RANGE_M)) - 0.5) * NOISE_CONTRAST + 0.5,
                         0, 1)
        return mix(c1, c2, weight) * grain[..., None]
    if kind == "checker":
        size = rng.uniform(*CHECKER_CELL_RANGE_M)
        cells = (np.floor(u / size) + np.floor(v / size)) % 2  # (h,w)
        return mix(c1, c2, cells) * grain[..., None]
    if kind == "stripes":
        period = rng.uniform(*STRIPE_PERIOD_RANGE_M)
        stripes = np.floor((u if rng.random() < 0.5 else v) / (period / 2)) % 2  # (h,w)
        return mix(c1, c2, stripes) * grain[..., None]
    if kind == "planks":
        width = rng.uniform(*PLANK_WIDTH_RANGE_M)
        plank = np.floor(v / width).astype(int)  # (h,w) plank index
        tone = PLANK_TONE_BASE + PLANK_TONE_SPAN * rng.random(plank.max() + 1)
        gap = np.where(v % width < PLANK_JOINT_M, PLANK_JOINT_TONE, 1.0)  # (h,w)
        wood = np.array(WOOD_COLOUR) * rng.uniform(1 - WOOD_COLOUR_VARIATION, 1 + WOOD_COLOUR_VARIATION)
        return (wood * (tone[plank] * gap * grain)[..., None]).astype(np.float32)
    raise ValueError(f"unknown texture kind {kind!r}")


def posters_texture(rng, shape):
    """A plain wall with 1-3 strongly textured, dark-framed posters at eye height."""
    texture = plain_texture(rng, shape)  # (h,w,3)
    h, w = shape
    for _ in range(rng.integers(POSTERS_RANGE[0], POSTERS_RANGE[1] + 1)):
        ph = min(int(rng.uniform(*POSTER_HEIGHT_RANGE_M) * TEXELS_PER_METRE), h // 2)
        pw = min(int(rng.uniform(*POSTER_WIDTH_RANGE_M) * TEXELS_PER_METRE), w - 2)
        top = min(int(rng.uniform(*POSTER_BOTTOM_RANGE_M) * TEXELS_PER_METRE), h - ph)  # v grows upwards
        left = rng.integers(0, w - pw)
        poster = pattern_texture(rng, rng.choice(TEXTURED_KINDS), (ph, pw))
        f = POSTER_FRAME_TEXELS
        texture[top:top + ph, left:left + pw] = POSTER_FRAME_TONE
        texture[top + f:top + ph - f, left + f:left + pw - f] = poster[f:-f, f:-f]
    return texture


def make_texture(rng, kind, shape):
    """Albedo (h,w,3) in [0,1] of a surface of `kind` covering `shape` texels."""
    if kind == "plain":
        return plain_texture(rng, shape)
    if kind == "posters":
        return posters_texture(rng, shape)
    return pattern_texture(rng, kind, shape)


# ---------------------------------------------------------------------------
# Rooms
# ---------------------------------------------------------------------------

@dataclass
class Room:
    """Object 0 is the room interior [0, size], objects 1.. are boxes; face id = 6 object + 2 axis + side."""
    lo: np.ndarray  # (M,3) min corners of the room and the boxes (m)
    hi: np.ndarray  # (M,3) max corners
    textures: list  # per face id: mip pyramid of (h,w,3) float32 albedo, texel (0,0) at the face's min corner
    light: np.ndarray  # (3,) point light position (m)

    @property
    def size(self):
        return self.hi[0]


def sample_boxes(rng, size):
    """2-5 boxes: low free-standing ones anywhere, tall cabinets against a wall -> lo, hi (N,3)."""
    lo, hi = [], []
    for _ in range(rng.integers(NUM_BOXES_RANGE[0], NUM_BOXES_RANGE[1] + 1)):
        if rng.random() < CABINET_PROBABILITY:
            axis = rng.integers(2)  # normal axis of the wall it stands against
            along = 1 - axis
            extent = np.zeros(3)
            extent[axis] = rng.uniform(*CABINET_DEPTH_RANGE)
            extent[along] = min(rng.uniform(*CABINET_WIDTH_RANGE), size[along])
            extent[2] = min(rng.uniform(*CABINET_HEIGHT_RANGE), size[2])
            corner = np.zeros(3)
            corner[along] = rng.uniform(0, size[along] - extent[along])
            corner[axis] = 0.0 if rng.random() < 0.5 else size[axis] - extent[axis]
        else:
            extent = np.array([rng.uniform(*LOW_BOX_SIZE_RANGE), rng.uniform(*LOW_BOX_SIZE_RANGE),
                               rng.uniform(*LOW_BOX_HEIGHT_RANGE)])
            corner = np.array([rng.uniform(0, size[0] - extent[0]), rng.uniform(0, size[1] - extent[1]), 0.0])
        lo.append(corner)
        hi.append(corner + extent)
    return np.array(lo), np.array(hi)


def surface_kinds(rng, num_boxes):
    """Texture kind per face id: one plain wall (the low-texture challenge), one textured or with posters, two
    textured; plain ceiling. (With two random walls of any kind, half of the pixels were low-texture and a
    network trained from scratch learned little from them, measured.)"""
    walls = ["plain", rng.choice(("posters",) + TEXTURED_KINDS)] + list(rng.choice(TEXTURED_KINDS, 2))
    walls = [walls[i] for i in rng.permutation(4)]
    room = walls + [rng.choice(FLOOR_KINDS), "plain"]  # faces x-, x+, y-, y+, floor, ceiling
    boxes = [kind for kind in rng.choice(BOX_KINDS, num_boxes) for _ in range(6)]  # one kind per box
    return room + boxes


def sample_room_size(rng):
    """Room length, width and height (3,) in metres."""
    length, width = rng.uniform(*ROOM_SIZE_RANGE, 2)
    return np.array([length, width, rng.uniform(*ROOM_HEIGHT_RANGE)])


def sample_room(rng):
    """A random room: size, boxes, per-face textures and a light below the ceiling."""
    size = sample_room_size(rng)
    box_lo, box_hi = sample_boxes(rng, size)
    lo = np.vstack([np.zeros(3), box_lo])  # (M,3)
    hi = np.vstack([size, box_hi])  # (M,3)
    textures = []
    for face, kind in enumerate(surface_kinds(rng, len(box_lo))):
        u_axis, v_axis = PLANE_AXES[face % 6 // 2]
        extent = hi[face // 6] - lo[face // 6]  # (3,)
        shape = (max(math.ceil(extent[v_axis] * TEXELS_PER_METRE), 2),
                 max(math.ceil(extent[u_axis] * TEXELS_PER_METRE), 2))
        textures.append(mip_pyramid(make_texture(rng, kind, shape)))
    light = np.array([size[0] * rng.uniform(0.3, 0.7), size[1] * rng.uniform(0.3, 0.7),
                      size[2] - LIGHT_BELOW_CEILING_M])
    return Room(lo, hi, textures, light)


# ---------------------------------------------------------------------------
# Ray casting and shading
# ---------------------------------------------------------------------------

def distance_to_room(points, room):
    """Distance (N,) of points (N,3) metres to the nearest face of a rendered room (Room: box 0 the room's
    inside, then its boxes): outside a box the distance to it, inside the distance to its nearest face."""
    distances = []
    for lo, hi in zip(room.lo, room.hi):
        outside = np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0), axis=1)  # (N,)
        inside = np.minimum(points - lo, hi - points).min(1)  # (N,)
        distances.append(np.where(outside > 0, outside, inside))
    return np.min(distances, 0)


def cast_rays(origin, dirs, lo, hi):
    """Nearest hit of rays o + t d inside the room (object 0) among boxes (objects 1..).

    origin (3,), dirs (N,3), lo/hi (M,3) -> t (N,), face id (N,). Exit of the room interior:
    t = min_a max((lo_a - o_a)/d_a, (hi_a - o_a)/d_a); box entry (slab test): t = max_a min(...) < min_a max(...).
    Arrays are axis-first (3,N,M) so that reductions over the 3 axes are elementwise (fast in NumPy).
    """
    d = np.where(np.abs(dirs) < RAY_EPS, RAY_EPS, dirs).T[:, :, None]  # (3,N,1)
    t_lo = (lo.T[:, None, :] - origin[:, None, None]) / d  # (3,N,M)
    t_hi = (hi.T[:, None, :] - origin[:, None, None]) / d  # (3,N,M)
    t_min, t_max = np.minimum(t_lo, t_hi), np.maximum(t_lo, t_hi)  # (3,N,M)
    rows = np.arange(d.shape[1])
    axis = t_max[:, :, 0].argmin(0)  # (N,) room wall the ray leaves through
    t = t_max[axis, rows, 0]  # (N,)
    face = 2 * axis + (d[axis, rows, 0] > 0)  # leaving through the max side when moving up the axis
    if lo.shape[0] > 1:
        t_near = np.maximum(np.maximum(t_min[0, :, 1:], t_min[1, :, 1:]), t_min[2, :, 1:])  # (N,M-1)
        t_far = np.minimum(np.minimum(t_max[0, :, 1:], t_max[1, :, 1:]), t_max[2, :, 1:])  # (N,M-1)
        t_box = np.where((t_near < t_far) & (t_near > 0), t_near, np.inf)  # (N,M-1)
        box = t_box.argmin(1)  # (N,)
        closer = t_box[rows, box] < t  # (N,)
        box_axis = t_min[:, rows, box + 1].argmax(0)  # (N,) entry face axis
        box_face = 6 * (box + 1) + 2 * box_axis + (d[box_axis, rows, 0] < 0)  # max side when moving down
        t = np.where(closer, t_box[rows, box], t)
        face = np.where(closer, box_face, face)
    return t, face


def bilinear(texture, x, y):
    """Bilinear lookup of texture (h,w,3) at texel coordinates x, y (N,), clamped to the edge -> (N,3)."""
    h, w = texture.shape[:2]
    x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    x0, y0 = np.minimum(x.astype(int), w - 2), np.minimum(y.astype(int), h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]  # (N,1)
    top = texture[y0, x0] * (1 - fx) + texture[y0, x0 + 1] * fx  # (N,3)
    bottom = texture[y0 + 1, x0] * (1 - fx) + texture[y0 + 1, x0 + 1] * fx  # (N,3)
    return top * (1 - fy) + bottom * fy


def mip_pyramid(texture):
    """Gaussian pyramid [level 0 = texture, level l = 2^l texels per texel] for anti-aliased lookups."""
    pyramid = [texture]
    while len(pyramid) < MIP_LEVELS and min(pyramid[-1].shape[:2]) >= 4:
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    return pyramid


def sample_mipmap(pyramid, x, y, footprint):
    """Trilinear lookup: level log2(footprint), bilinear in the two nearest levels, blended.
    x, y (N,) level-0 texel coordinates, footprint (N,) texels per pixel -> (N,3).
    (cv2.pyrDown centres texel i of level l on texel 2^l i of level 0.)"""
    if len(pyramid) == 1:
        return bilinear(pyramid[0], x, y)
    level = np.clip(np.log2(np.maximum(footprint, 1.0)), 0, len(pyramid) - 1)  # (N,)
    lower = np.minimum(level.astype(int), len(pyramid) - 2)  # (N,)
    out = np.empty((len(x), 3), np.float32)  # (N,3)
    for l in np.unique(lower):
        sel = lower == l
        a = bilinear(pyramid[l], x[sel] / 2 ** l, y[sel] / 2 ** l)  # (n,3)
        b = bilinear(pyramid[l + 1], x[sel] / 2 ** (l + 1), y[sel] / 2 ** (l + 1))  # (n,3)
        frac = (level[sel] - l)[:, None]  # (n,1)
        out[sel] = a * (1 - frac) + b * frac
    return out


def face_normals(face):
    """Unit normals (N,3) of face ids (N,): room faces point inwards, box faces outwards."""
    axis, side = face % 6 // 2, face % 2  # (N,)
    normals = np.zeros((len(face), 3), np.float32)  # (N,3)
    normals[np.arange(len(face)), axis] = np.where(face < 6, 1.0 - 2 * side, 2 * side - 1.0)
    return normals


def albedo_at(room, points, face, footprint):
    """Texture colour (N,3) of hit points (N,3) on faces (N,), footprint (N,) in metres per pixel."""
    albedo = np.empty(points.shape, np.float32)  # (N,3)
    for f in np.unique(face):
        sel = face == f
        obj = f // 6
        u_axis, v_axis = PLANE_AXES[f % 6 // 2]
        x = (points[sel, u_axis] - room.lo[obj, u_axis]) * TEXELS_PER_METRE - 0.5  # texel centres at integers
        y = (points[sel, v_axis] - room.lo[obj, v_axis]) * TEXELS_PER_METRE - 0.5
        albedo[sel] = sample_mipmap(room.textures[f], x, y, footprint[sel] * TEXELS_PER_METRE)
    return albedo


def shade(room, points, normals, albedo):
    """Lambertian c = albedo (AMBIENT + DIFFUSE max(0, n.l) / (1 + (r/range)^2)), view-independent -> (N,3)."""
    to_light = room.light - points  # (N,3)
    r = np.linalg.norm(to_light, axis=1)  # (N,)
    cos = np.maximum((normals * to_light).sum(1) / np.maximum(r, 1e-6), 0)  # (N,)
    light = AMBIENT + DIFFUSE * cos / (1 + (r / LIGHT_RANGE_M) ** 2)  # (N,)
    return albedo * light[:, None]


def render_frame(room, cam_from_world, K, height, width):
    """Render one view -> RGB (H,W,3) uint8 and z-depth (H,W) float32 metres, rays through pixel centres.
    Texture anti-aliasing: a pixel covers depth / (f sqrt(cos(incidence))) metres of the surface."""
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")  # (H,W)
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ np.linalg.inv(K).T  # (N,3), camera z = 1
    R = cam_from_world[:3, :3]
    origin = poses.camera_centres(cam_from_world[None])[0].astype(np.float32)  # (3,) camera centre -R^T t
    dirs = (rays @ R).astype(np.float32)  # (N,3) = (R^T rays^T)^T in world coordinates; float32 for speed
    depth, face = cast_rays(origin, dirs, room.lo.astype(np.float32), room.hi.astype(np.float32))  # (N,)
    points = origin + depth[:, None] * dirs  # (N,3); z = 1 rays: the ray parameter is the z-depth
    normals = face_normals(face)  # (N,3)
    cos = np.abs((normals * dirs).sum(1)) / np.linalg.norm(dirs, axis=1)  # (N,)
    footprint = depth / K[0, 0] / np.sqrt(np.maximum(cos, MIN_INCIDENCE_COS))  # (N,) metres per pixel
    colour = shade(room, points, normals, albedo_at(room, points, face, footprint))  # (N,3)
    rgb = np.clip(np.round(colour * 255), 0, 255).astype(np.uint8).reshape(height, width, 3)
    return rgb, depth.astype(np.float32).reshape(height, width)


# ---------------------------------------------------------------------------
# Handheld trajectories
# ---------------------------------------------------------------------------

def smooth_signal(rng, frames):
    """Zero-mean, unit-std sum of sinusoids with random periods in SIGNAL_PERIODS and phases -> (F,)."""
    i = np.arange(frames)[:, None]  # (F,1)
    periods = rng.uniform(*SIGNAL_PERIODS, SIGNAL_COMPONENTS)
    phases = rng.uniform(0, 2 * np.pi, SIGNAL_COMPONENTS)
    signal = np.sin(2 * np.pi * i / periods + phases).sum(1)  # (F,)
    return signal / np.sqrt(SIGNAL_COMPONENTS / 2)  # unit std in expectation


def sample_positions(rng, size, frames):
    """Camera centres (F,3) along a wobbly ellipse on the floor plan, WALL_MARGIN from every wall."""
    half = size[:2] / 2 - WALL_MARGIN  # (2,)
    amp = half / (1 + PATH_WOBBLE) * rng.uniform(0.5, 1.0, 2)  # (2,)
    theta = np.linspace(0, 2 * np.pi, PATH_SAMPLES)
    radius = 1 + PATH_WOBBLE * np.sin(2 * theta + rng.uniform(0, 2 * np.pi))  # (S,)
    curve = size[:2] / 2 + amp * radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)  # (S,2)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])  # (S,)
    modulation = 1 + SPEED_VARIATION * np.tanh(smooth_signal(rng, frames))  # (F,)
    speed = rng.uniform(*TRANSLATION_PER_FRAME_RANGE) * modulation  # (F,) metres per frame
    direction = 1.0 if rng.random() < 0.5 else -1.0
    s = (rng.uniform(0, arc[-1]) + direction * np.concatenate([[0.0], np.cumsum(speed[1:])])) % arc[-1]  # (F,)
    z = rng.uniform(*CAMERA_HEIGHT_RANGE) + BOB_M * np.tanh(smooth_signal(rng, frames))  # (F,)
    return np.stack([np.interp(s, arc, curve[:, 0]), np.interp(s, arc, curve[:, 1]), z], 1)


def world_from_camera(yaw, pitch, roll):
    """R_wc = Rz(yaw) B Rx(pitch) Rz(roll), angles (F,) radians -> (F,3,3); B: camera z -> world x, y -> -z."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: camera x, y, z in world
    c, s = np.cos(yaw), np.sin(yaw)
    zeros, ones = np.zeros_like(yaw), np.ones_like(yaw)
    rz = np.stack([c, -s, zeros, s, c, zeros, zeros, zeros, ones], 1).reshape(-1, 3, 3)  # (F,3,3)
    c, s = np.cos(pitch), np.sin(pitch)
    rx = np.stack([ones, zeros, zeros, zeros, c, -s, zeros, s, c], 1).reshape(-1, 3, 3)  # positive: look up
    c, s = np.cos(roll), np.sin(roll)
    rr = np.stack([c, -s, zeros, s, c, zeros, zeros, zeros, ones], 1).reshape(-1, 3, 3)
    return rz @ base @ rx @ rr


def rotation_per_frame_deg(R):
    """Geodesic angle between consecutive rotations, R (F,3,3) -> (F-1,) degrees."""
    R = torch.from_numpy(np.asarray(R, dtype=np.float64))
    return poses.rotation_error_deg(R[:-1], R[1:]).numpy()


def sample_orientations(rng, frames, start_yaw):
    """World-from-camera rotations (F,3,3): smooth yaw panning, pitch and roll jitter, scaled so that
    the mean rotation per frame is a target drawn from ROTATION_PER_FRAME_RANGE."""
    target = rng.uniform(*ROTATION_PER_FRAME_RANGE)
    yaw_rate = rng.uniform(-1, 1) + smooth_signal(rng, frames)  # (F,) arbitrary units; sign changes pan back
    pitch = np.deg2rad(PITCH_MEAN_DEG + PITCH_AMPLITUDE_DEG * smooth_signal(rng, frames))  # (F,)
    roll = np.deg2rad(ROLL_AMPLITUDE_DEG * smooth_signal(rng, frames))  # (F,)
    turned = np.concatenate([[0.0], np.cumsum(yaw_rate[1:])])  # (F,) yaw before scaling
    rate_scale = np.deg2rad(target) / max(np.abs(yaw_rate[1:]).mean(), 1e-6)
    for _ in range(RATE_CALIBRATION_STEPS if frames > 1 else 0):
        R = world_from_camera(start_yaw + rate_scale * turned, pitch, roll)  # (F,3,3)
        rate_scale *= target / max(rotation_per_frame_deg(R).mean(), 1e-6)
    return world_from_camera(start_yaw + rate_scale * turned, pitch, roll)


def sample_trajectory(rng, size, frames):
    """Handheld camera path in a room of `size` (3,) -> cam_from_world poses (F,4,4)."""
    centres = sample_positions(rng, size, frames)  # (F,3)
    to_centre = size[:2] / 2 - centres[0, :2]
    start_yaw = math.atan2(to_centre[1], to_centre[0]) + np.deg2rad(rng.uniform(-1, 1) * START_YAW_SPREAD_DEG)
    R_wc = sample_orientations(rng, frames, start_yaw)  # (F,3,3)
    E = np.tile(np.eye(4), (frames, 1, 1))  # (F,4,4)
    E[:, :3, :3] = R_wc.transpose(0, 2, 1)  # R = R_wc^T
    E[:, :3, 3] = -np.einsum("fij,fj->fi", E[:, :3, :3], centres)  # t = -R c
    return E


def hand_signal(rng, frames):
    """A slow signal (F,) of a CLIP_FPS clip, zero-mean and of unit std: smooth_signal's sum of sinusoids, with
    periods HAND_PERIODS_S (SIGNAL_PERIODS, 20-80 frames, would be 0.7-2.7 s at 30 fps: a shaking hand)."""
    t = np.arange(frames)[:, None] / CLIP_FPS  # (F,1) seconds
    periods = rng.uniform(*HAND_PERIODS_S, SIGNAL_COMPONENTS)
    phases = rng.uniform(0, 2 * np.pi, SIGNAL_COMPONENTS)
    return np.sin(2 * np.pi * t / periods + phases).sum(1) / np.sqrt(SIGNAL_COMPONENTS / 2)


def walk_centres(rng, size, frames):
    """Camera centres (F,3) of a walk along an ellipse about the middle of a room of `size` (3,), at a clip's
    WALK_SPEED_RANGE varied by SPEED_VARIATION, at a hand's height that bobs by BOB_M."""
    half = size[:2] / 2 - WALL_MARGIN  # (2,)
    axes = half * rng.uniform(*WALK_RADIUS_RANGE, 2)  # (2,)
    theta = np.linspace(0, 2 * np.pi, PATH_SAMPLES)
    curve = size[:2] / 2 + axes * np.stack([np.cos(theta), np.sin(theta)], 1)  # (S,2)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])  # (S,)
    speed = rng.uniform(*WALK_SPEED_RANGE) / CLIP_FPS * (1 + SPEED_VARIATION * np.tanh(hand_signal(rng, frames)))
    direction = 1.0 if rng.random() < 0.5 else -1.0
    s = (rng.uniform(0, arc[-1]) + direction * np.concatenate([[0.0], np.cumsum(speed[1:])])) % arc[-1]  # (F,)
    z = rng.uniform(*CAMERA_HEIGHT_RANGE) + BOB_M * np.tanh(hand_signal(rng, frames))  # (F,)
    return np.stack([np.interp(s, arc, curve[:, 0]), np.interp(s, arc, curve[:, 1]), z], 1)


def clip_poses(rng, size, frames):
    """cam_from_world poses (F,4,4) of a person filming a room of `size` (3,) as they walk (`walk_centres`): the
    camera points at the room's middle, panned by PAN_DEG, pitched by a clip's PITCH_RANGE_DEG and jittered by
    PITCH_AMPLITUDE_DEG, rolled by ROLL_AMPLITUDE_DEG."""
    centres = walk_centres(rng, size, frames)  # (F,3)
    to_middle = size[:2] / 2 - centres[:, :2]  # (F,2)
    yaw = np.arctan2(to_middle[:, 1], to_middle[:, 0]) + np.deg2rad(PAN_DEG) * hand_signal(rng, frames)  # (F,)
    pitch = np.deg2rad(rng.uniform(*PITCH_RANGE_DEG) + PITCH_AMPLITUDE_DEG * hand_signal(rng, frames))  # (F,)
    roll = np.deg2rad(ROLL_AMPLITUDE_DEG * hand_signal(rng, frames))  # (F,)
    E = np.tile(np.eye(4), (frames, 1, 1))  # (F,4,4)
    E[:, :3, :3] = world_from_camera(yaw, pitch, roll).transpose(0, 2, 1)  # R = R_wc^T
    E[:, :3, 3] = -np.einsum("fij,fj->fi", E[:, :3, :3], centres)  # t = -R c
    return E


# ---------------------------------------------------------------------------
# Sequences and the on-disk dataset
# ---------------------------------------------------------------------------

@dataclass
class SyntheticSequence:
    images: np.ndarray  # (F,H,W,3) uint8 RGB
    depths: np.ndarray  # (F,H,W) float32 z-depth in metres
    poses: np.ndarray  # (F,4,4) float64 GT cam_from_world
    K: np.ndarray  # (3,3) pinhole intrinsics in pixels
    room_size: np.ndarray  # (3,) metres


def synthetic_intrinsics(height, width):
    """Pinhole K (3,3): fx = fy = FOCAL_FRACTION W, principal point at the image centre ((W-1)/2, (H-1)/2)."""
    f = FOCAL_FRACTION * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def render_sequence(seed, frames, height, width):
    """Render a random room along a handheld path. `seed`: int or ints for np.random.default_rng.
    The room and the path do not depend on the resolution (only on seed and frames)."""
    rng = np.random.default_rng(seed)
    room = sample_room(rng)
    E = sample_trajectory(rng, room.size, frames)  # (F,4,4)
    K = synthetic_intrinsics(height, width)
    views = [render_frame(room, E[i], K, height, width) for i in range(frames)]
    images = np.stack([rgb for rgb, _ in views])  # (F,H,W,3)
    depths = np.stack([depth for _, depth in views])  # (F,H,W)
    return SyntheticSequence(images, depths, E, K, room.size.copy())


def render_clip(seed, frames, height, width):
    """A room of render_sequence's (sample_room: the seed's first draw) filmed as a person films it, along
    `clip_poses` at CLIP_FPS -> SyntheticSequence of `frames` frames at height x width."""
    rng = np.random.default_rng(seed)
    room = sample_room(rng)
    E = clip_poses(rng, room.size, frames)  # (F,4,4)
    K = synthetic_intrinsics(height, width)
    views = [render_frame(room, E[i], K, height, width) for i in range(frames)]
    return SyntheticSequence(np.stack([rgb for rgb, _ in views]), np.stack([depth for _, depth in views]), E, K,
                             room.size.copy())


def image_name(frame):
    """File name of a frame in a scene folder and in pose files."""
    return f"{frame:06d}.jpg"


def write_sequence(scene_dir, sequence):
    """Write one sequence in the on-disk layout (jpgs, depth/ PNGs in mm, intrinsics.txt, poses_gt.txt)."""
    (scene_dir / "depth").mkdir(parents=True)
    for i, (rgb, depth) in enumerate(zip(sequence.images, sequence.depths)):
        write_image(scene_dir / image_name(i), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        write_image(scene_dir / "depth" / f"{i:06d}.png", depth_to_png16(depth))
    fx, fy, cx, cy = sequence.K[0, 0], sequence.K[1, 1], sequence.K[0, 2], sequence.K[1, 2]
    (scene_dir / "intrinsics.txt").write_text(f"{fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f}\n")
    gt = {image_name(i): E for i, E in enumerate(sequence.poses)}
    poses.write_poses_txt(str(scene_dir / "poses_gt.txt"), gt)


def prepare_output(out, overwrite):
    """Create `out`; an existing non-empty folder is replaced only with overwrite and only if it is a dataset."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise FileExistsError(f"output folder {out} exists and is not empty; pass --overwrite "
                                  f"(overwrite=True) to replace it, or choose another --out")
        if not (out / "train_files.txt").is_file():
            raise FileExistsError(f"refusing to overwrite {out}: it holds no train_files.txt, so it does not "
                                  f"look like a dataset written by `data.py synthetic`; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def make_splits(scene_names, frames, test_scenes, val_scenes=0):
    """Split lines {train, val, test: [(scene, frame, side)]}: frames 1..F-2 (both neighbours exist), F =
    `frames`, one count for every scene or one per scene.
    The last `test_scenes` scenes are test only, the `val_scenes` before them validation only (rooms the
    network never trains on, so that validation measures depth, not memorisation); with val_scenes = 0 the
    val split is the frames f % VAL_EVERY == VAL_OFFSET of the training scenes (Monodepth2's style)."""
    splits = {name: [] for name in SPLIT_NAMES}
    counts = [frames] * len(scene_names) if isinstance(frames, int) else list(frames)
    first_test, first_val = len(scene_names) - test_scenes, len(scene_names) - test_scenes - val_scenes
    for index, (scene, count) in enumerate(zip(scene_names, counts)):
        for frame in range(1, count - 1):
            if index >= first_test:
                split = "test"
            elif index >= first_val or (val_scenes == 0 and frame % VAL_EVERY == VAL_OFFSET):
                split = "val"
            else:
                split = "train"
            splits[split].append((scene, frame, SIDE))
    return splits


def write_synthetic_dataset(out, scenes, frames, height, width, seed, test_scenes=None, overwrite=False,
                            val_scenes=0):
    """Render `scenes` sequences of `frames` frames into `out` with split files -> {split: lines}.
    Scene i is rendered from seed [seed, i]; test_scenes defaults to round(TEST_FRACTION scenes),
    at least 1 (0 for a single scene); `val_scenes` rooms before them are validation only (make_splits)."""
    if scenes < 1 or frames < 3:
        raise ValueError(f"need scenes >= 1 and frames >= 3 (every split frame needs neighbours -1 and +1), "
                         f"got scenes={scenes}, frames={frames}")
    if test_scenes is None:
        test_scenes = max(1, round(TEST_FRACTION * scenes)) if scenes > 1 else 0
    if not 0 <= test_scenes < scenes or not 0 <= val_scenes < scenes - test_scenes:
        raise ValueError(f"test_scenes={test_scenes} and val_scenes={val_scenes} must leave at least one scene "
                         f"of the {scenes} for training")
    out = prepare_output(out, overwrite)
    names = [f"scene_{i:03d}" for i in range(scenes)]
    for i, name in enumerate(names):
        write_sequence(out / name, render_sequence([seed, i], frames, height, width))
    splits = make_splits(names, frames, test_scenes, val_scenes)
    write_splits(out, splits)
    return splits


def write_splits(out, splits):
    """Write {split: [(scene, frame, side)]} as <out>/<split>_files.txt, one `scene frame side` a line."""
    for split, lines in splits.items():
        (Path(out) / f"{split}_files.txt").write_text("".join(f"{s} {f} {side}\n" for s, f, side in lines))


def read_split(path):
    """Split file lines `scene frame side` -> list of (scene, frame, side)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"split file {path} does not exist; write a dataset with "
                                f"`python data.py synthetic --out DIR` or check --data_path")
    lines = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 3 or not fields[1].lstrip("-").isdigit():
            raise poses.InputError(f"{path}:{number}: expected `scene frame side`, got {line!r}; fix or delete the line")
        lines.append((fields[0], int(fields[1]), fields[2]))
    return lines


# ---------------------------------------------------------------------------
# Reading the dataset
# ---------------------------------------------------------------------------

def scene_K_from_txt(scene_dir, image_size):
    """Synthetic (and exported 7-Scenes) intrinsics: <scene>/intrinsics.txt `fx fy cx cy` in stored pixels
    -> K (3,3). `image_size` is unused: the file is already in stored pixels."""
    fx, fy, cx, cy = poses.read_intrinsics_txt(str(Path(scene_dir) / "intrinsics.txt"))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scene_K_colmap(scene_dir, image_size, colmap_dir=None):
    """Your own sequences (`python data.py video`): the intrinsics COLMAP used, given or estimated, from
    <root>/colmap/<scene>/intrinsics.txt (<colmap_dir>/<scene>/ when given) `fx fy cx cy` in stored pixels ->
    K (3,3). `image_size` is unused."""
    scene_dir = Path(scene_dir)
    path = Path(poses.scene_output_dir(str(scene_dir.parent), scene_dir.name, colmap_dir)) / poses.INTRINSICS_NAME
    fx, fy, cx, cy = poses.read_intrinsics_txt(str(path))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K, sx, sy):
    """K (3,3) after resizing by sx, sy with pixel centres at integers: f' = s f, c' = s (c + 1/2) - 1/2."""
    K = K.copy()
    K[0, 0], K[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    K[0, 2], K[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    return K


def read_image(path):
    """RGB uint8 (H,W,3) of an image file. Missing, truncated or undecodable files, and files the decoder
    warns about (libjpeg's "Corrupt JPEG data", which still returns damaged pixels), raise naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist; check the split file and --data_path")
    raw = np.fromfile(path, np.uint8)
    truncated = path.suffix.lower() in (".jpg", ".jpeg") and raw[-2:].tolist() != [0xFF, 0xD9]
    with decoder_messages() as messages:
        bgr = None if truncated else cv2.imdecode(raw, cv2.IMREAD_COLOR)
    if bgr is None or messages:
        raise corrupt_image(path, f" (decoder: {messages[0]})" if messages else "")
    return np.ascontiguousarray(bgr[..., ::-1])


def corrupt_image(path, why=""):
    """The one-line error of a corrupt frame: the file, why, and the fix."""
    return poses.InputError(f"image {path} is corrupt or truncated{why}; replace it from its source, or remove the "
                            f"split-file lines that use it")


JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"  # JPEG's SOI and EOI markers (ITU-T T.81, B.2.1)


def check_frames(root, lines, frame_ids):
    """Every frame the split lines use (targets and their frame_ids neighbours, `image_name`'s JPEGs) starts and
    ends with JPEG's markers, as read_image requires: 4 bytes read per file, so that an empty or cut-off frame stops
    the run before its first step (a frame damaged inside still fails when read_image decodes it)."""
    for path in sorted({Path(root) / scene / image_name(frame + i) for scene, frame, _ in lines for i in frame_ids}):
        with open(path, "rb") as f:
            start = f.read(len(JPEG_START))
            f.seek(max(f.seek(0, os.SEEK_END) - len(JPEG_END), len(start)))
            end = f.read(len(JPEG_END))
        if start != JPEG_START or end != JPEG_END:
            raise corrupt_image(path, " (an empty file)" if not start else " (no JPEG start or end marker)")


@contextlib.contextmanager
def decoder_messages():
    """The lines C libraries (libjpeg) write to file descriptor 2 while the block runs, as a list filled on
    exit; Python cannot catch those warnings otherwise."""
    messages = []
    with tempfile.TemporaryFile() as capture:
        try:
            with poses.redirected_fd(2, capture):
                yield messages
        finally:
            capture.seek(0)
            messages.extend(line for line in capture.read().decode(errors="replace").splitlines() if line.strip())


def write_image(path, image, params=()):
    """cv2.imwrite's arguments (BGR or single-channel image, format by the extension), encoded in memory and
    written atomically: a failed write raises (cv2.imwrite only returns False), a full disk as poses.NoSpace."""
    ok, encoded = cv2.imencode(os.path.splitext(str(path))[1], image, params)
    if not ok:
        raise ValueError(f"OpenCV cannot encode an image of shape {image.shape} as {path}")
    poses.atomic_write_bytes(str(path), encoded.tobytes())


def depth_to_png16(depth):
    """Depth (H,W) metres -> uint16 millimetres for a 16-bit PNG (clipped to the uint16 range)."""
    return np.clip(np.round(depth * DEPTH_PNG_SCALE), 0, UINT16_MAX).astype(np.uint16)


def read_depth_png(path):
    """GT depth (H,W) float32 metres of a uint16 millimetre PNG (0 = invalid)."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
        raise poses.InputError(f"depth map {path} is missing or not a 16-bit single-channel PNG")
    return depth.astype(np.float32) / DEPTH_PNG_SCALE


def color_jitter(images, generator=None, hue=False, per_frame=False):
    """Monodepth2 colour augmentation of half of the samples: x <- b x; x <- c (x - mean grey) + mean;
    x <- s (x - grey) + grey, each clamped to [0,1]; with `hue`, the hue then shifted by h (`shift_hue`). (F,3,H,W).
    By default one draw of the factors serves all frames, around the target's mean grey (brightness constancy
    across frames holds); `per_frame` draws them for each frame, around its own mean grey (the authors'
    albumentations chain is drawn per frame, mono_dataset.py:204)."""
    spreads = torch.tensor([BRIGHTNESS_JITTER, CONTRAST_JITTER, SATURATION_JITTER] + ([HUE_JITTER] if hue else []))
    rows = len(images) if per_frame else 1
    draws = torch.rand(1 + rows * len(spreads), generator=generator)  # the same count every call: reproducible streams
    if draws[0] >= AUGMENT_PROBABILITY:
        return images
    offsets = ((2 * draws[1:] - 1).view(rows, -1) * spreads).view(rows, -1, 1, 1, 1)  # (rows,P,1,1,1)
    b, c, s = 1 + offsets[:, 0], 1 + offsets[:, 1], 1 + offsets[:, 2]  # (rows,1,1,1) each
    luma = torch.tensor(LUMA_WEIGHTS).view(1, 3, 1, 1)
    x = (images * b).clamp(0, 1)  # (F,3,H,W)
    if per_frame:
        mean = (x * luma).sum(1).mean((1, 2)).view(-1, 1, 1, 1)  # (F,1,1,1) each frame's mean grey
    else:
        mean = (x[:1] * luma).sum(1).mean()  # () the target frame's mean grey, shared by all frames
    x = ((x - mean) * c + mean).clamp(0, 1)  # (F,3,H,W)
    grey = (x * luma).sum(1, keepdim=True)  # (F,1,H,W)
    x = ((x - grey) * s + grey).clamp(0, 1)  # (F,3,H,W)
    return shift_hue(x, offsets[:, 3]) if hue else x


def shift_hue(rgb, shift):
    """torchvision's adjust_hue: to HSV, hue + shift (a fraction of the colour circle, mod 1), back to RGB.
    rgb (F,3,H,W) in [0,1], shift broadcastable to (F,1,H,W)."""
    value = rgb.max(1, keepdim=True)[0]  # (F,1,H,W)
    chroma = value - rgb.min(1, keepdim=True)[0]  # (F,1,H,W)
    saturation = chroma / torch.where(value > 0, value, 1.0)  # (F,1,H,W)
    r, g, b = ((value - rgb) / torch.where(chroma > 0, chroma, 1.0)).split(1, 1)  # (F,1,H,W) each
    sector = torch.where(value == rgb[:, :1], b - g, torch.where(value == rgb[:, 1:2], 2 + r - b, 4 + g - r))
    hue = torch.where(chroma > 0, sector / 6 % 1, 0.0) + shift  # (F,1,H,W)
    k = (torch.tensor([5.0, 3.0, 1.0]).view(1, 3, 1, 1) + 6 * hue) % 6  # (F,3,H,W)
    return value - value * saturation * torch.minimum(k, 4 - k).clamp(0, 1)


class MonoDataset(torch.utils.data.Dataset):
    """Training/evaluation samples of target frame 0 and its neighbours from the on-disk layout.

    No horizontal flips: a flipped image pair no longer matches its coarse COLMAP pose T_cp.
    `intrinsics_fn(scene_dir, (H0, W0)) -> K (3,3)` in stored pixels is the per-dataset hook.
    `aug_generator`: torch.Generator for the colour augmentation; None uses torch's global RNG, which
    DataLoader workers seed per worker and epoch (a shared generator would repeat across workers).
    `aug_hue`, `aug_per_frame`: `color_jitter`'s hue and per-frame draws. `keep_raw`: training samples also
    hold "raw_images", the frames before augmentation, for losses computed on them (Monodepth2, the authors).
    """

    def __init__(self, root, split_lines, height, width, frame_ids=(0, -1, 1), coarse_pose_dir=None,
                 is_train=False, intrinsics_fn=scene_K_from_txt, aug_generator=None, aug_hue=False,
                 aug_per_frame=False, keep_raw=False):
        if frame_ids[0] != 0:
            raise ValueError(f"frame_ids must start with the target frame 0, got {frame_ids}")
        self.root, self.lines, self.height, self.width = Path(root), list(split_lines), height, width
        self.frame_ids, self.is_train, self.intrinsics_fn = tuple(frame_ids), is_train, intrinsics_fn
        self.coarse_pose_dir = None if coarse_pose_dir is None else Path(coarse_pose_dir)
        self.aug_generator, self.aug_hue, self.aug_per_frame = aug_generator, aug_hue, aug_per_frame
        self.keep_raw = keep_raw
        scenes = sorted({scene for scene, _, _ in self.lines})
        self.gt_poses = {s: self._optional_poses(self.root / s / "poses_gt.txt") for s in scenes}
        self.coarse_poses = {} if self.coarse_pose_dir is None else {
            s: poses.read_poses_txt(str(self.coarse_pose_dir / s / "poses.txt")) for s in scenes}
        self._check_lines()

    @staticmethod
    def _optional_poses(path):
        return poses.read_poses_txt(str(path)) if path.is_file() else None

    def _check_lines(self):
        """Fail at construction, naming the file, if a needed frame or pose is missing."""
        pose_files = [(self.gt_poses, "poses_gt.txt", self.root)]
        if self.coarse_pose_dir is not None:
            pose_files.append((self.coarse_poses, "poses.txt", self.coarse_pose_dir))
        for scene, frame, _ in self.lines:
            for i in self.frame_ids:
                name = image_name(frame + i)
                if not (self.root / scene / name).is_file():
                    raise FileNotFoundError(f"frame {self.root / scene / name} (frame {frame} offset {i}) does "
                                            f"not exist; drop `{scene} {frame}` from the split file")
                for table, file_name, folder in pose_files:
                    if table[scene] is not None and name not in table[scene]:
                        raise poses.InputError(f"pose file {folder / scene / file_name} has no pose for {name} (COLMAP "
                                       f"may not have registered it); drop `{scene} {frame}` from the split file")

    def __len__(self):
        return len(self.lines)

    def _relative_poses(self, table, frame):
        """E_{t->s} = E_s E_t^-1 (Sec. 3.1) for every source id -> (F-1,4,4) float32."""
        E = torch.from_numpy(np.stack([table[image_name(frame + i)] for i in self.frame_ids]))  # (F,4,4)
        return poses.relative_pose(E[:1].expand(len(E) - 1, 4, 4), E[1:]).float()  # (F-1,4,4)

    def intrinsics(self, scene, stored_size):
        """K (4,4) in pixels at the network size of a scene whose frames are stored at (H0, W0)."""
        return poses.homogeneous_K(scale_intrinsics(self.intrinsics_fn(self.root / scene, stored_size),
                                                    self.width / stored_size[1], self.height / stored_size[0]))

    def __getitem__(self, index):
        scene, frame, _ = self.lines[index]
        frames = [read_image(self.root / scene / image_name(frame + i)) for i in self.frame_ids]  # (H0,W0,3) each
        h0, w0 = frames[0].shape[:2]
        resized = np.stack([cv2.resize(f, (self.width, self.height), interpolation=cv2.INTER_AREA)
                            for f in frames])  # (F,H,W,3)
        raw = torch.from_numpy(resized).permute(0, 3, 1, 2).float() / 255  # (F,3,H,W)
        images = color_jitter(raw, self.aug_generator, self.aug_hue, self.aug_per_frame) if self.is_train else raw
        K = self.intrinsics(scene, (h0, w0))
        sample = {"images": images, "K": torch.from_numpy(K).float(),
                  "inv_K": torch.from_numpy(np.linalg.inv(K)).float(), "scene": scene, "frame": frame}
        if self.is_train and self.keep_raw:
            sample["raw_images"] = raw
        if self.gt_poses[scene] is not None:
            sample["T_gt"] = self._relative_poses(self.gt_poses[scene], frame)
        if self.coarse_pose_dir is not None:
            sample["T_cp"] = self._relative_poses(self.coarse_poses[scene], frame)
        depth_path = self.root / scene / "depth" / f"{frame:06d}.png"
        if depth_path.parent.is_dir():
            sample["depth_gt"] = torch.from_numpy(read_depth_png(depth_path))[None]  # (1,H0,W0)
        return sample


# ---------------------------------------------------------------------------
# Real datasets: NYUv2, 7-Scenes, ScanNet (Sec. 4.1) and their evaluation protocols
# ---------------------------------------------------------------------------

NYU_FULL_SIZE = (480, 640)  # (H, W) of NYUv2's Kinect frames
NYU_EVAL_CROP = (45, 471, 41, 601)  # rows 45:471, cols 41:601 of 480x640 GT (Eigen crop, SC-Depth/GasMono)
SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
SEVEN_SCENES_K = (585.0, 585.0, 320.0, 240.0)  # fx fy cx cy at 640x480 (the dataset's published values)
SEVEN_SCENES_INVALID = 65535  # depth value of missing measurements
SEVEN_SCENES_TEST_EVERY = 10  # test frames: the first of every 10 (SC-Depthv2, followed by the paper)
MAT_EXTRA = "pip install h5py scipy"  # the optional packages that read NYUv2's official .mat files


def scene_K_nyu(scene_dir, image_size):
    """NYUv2 raw frames: the authors' normalised K times the stored size (H0, W0) -> K (3,3) in pixels."""
    fx, fy, cx, cy = poses.nyu_intrinsics(image_size[1], image_size[0])
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def link_target(link):
    """Where a symbolic link points, as written, and resolved when written relative to its folder."""
    target = os.readlink(link)
    resolved = os.path.normpath(os.path.join(os.path.dirname(link), target))
    return target if os.path.isabs(target) else f"{target} (= {resolved})"


def unreadable_frames(root, lines, frame_ids):
    """The frames split lines use that should be there and cannot be read -> one description each (sorted by
    path): a frame, target or neighbour, that is a broken link or lies in a scene folder that is one (the link's
    target does not exist), and a target (frame id 0) that does not exist. A missing neighbour that is no link is
    absent by design (the first and last frames of a sequence lack neighbours): drop_unusable skips its lines."""
    root = Path(root)
    targets = {root / scene / image_name(frame) for scene, frame, _ in lines}
    used = sorted({root / scene / image_name(frame + i) for scene, frame, _ in lines for i in frame_ids})
    faults = []
    for path in used:
        if path.is_file():
            continue
        link = next((p for p in (path.parent, path) if p.is_symlink() and not p.exists()), None)
        if link == path:
            faults.append(f"{path}, a broken link to {link_target(link)}, which does not exist")
        elif link is not None:
            faults.append(f"{path}, in {link}, a broken link to {link_target(link)}, which does not exist")
        elif path in targets:
            faults.append(f"{path}, which " + ("is not a file" if path.exists() else "does not exist"))
    return faults


def check_listed_frames(split, root, lines, frame_ids):
    """Raise naming the first of the unreadable_frames of a split file's lines, and their count."""
    faults = unreadable_frames(root, lines, frame_ids)
    if faults:
        count = f" ({len(faults)} such frames, the first named)" if len(faults) > 1 else ""
        raise poses.InputError(f"{split} uses {faults[0]}{count}: restore the frames (relink them to where the "
                               f"files are now), or remove the split-file lines that use them")


def drop_unusable(root, lines, frame_ids):
    """Split lines whose frames (target and every neighbour) all exist -> (kept lines, {scene: lines dropped}),
    so that the caller can say what it left out."""
    root, kept, dropped = Path(root), [], {}
    for scene, frame, side in lines:
        if all((root / scene / image_name(frame + i)).is_file() for i in frame_ids):
            kept.append((scene, frame, side))
        else:
            dropped[scene] = dropped.get(scene, 0) + 1
    return kept, dropped


@dataclass(frozen=True)
class EvalProtocol:
    """How a test set is scored: GT validity range, crop (top, bottom, left, right) in GT pixels or None,
    per-image median scaling. Predictions are clamped to [min_depth, max_depth] after scaling."""
    min_depth: float = 0.1
    max_depth: float = 10.0
    crop: tuple = None
    median_scaling: bool = True


EVAL_PROTOCOLS = {
    "synthetic": EvalProtocol(),
    "nyu": EvalProtocol(crop=NYU_EVAL_CROP),
    "7scenes": EvalProtocol(),
    "scannet": EvalProtocol(),
}



@dataclass
class TestSample:
    """One evaluation image: RGB uint8 (H,W,3), GT depth float32 (H,W) metres (0 = invalid), a name."""
    image: np.ndarray
    depth: np.ndarray
    name: str


def nyu_test_set(root):
    """NYUv2's 654 labelled test images in the authors' pre-extracted layout:
    <root>/color/<idx:04d>.png and <root>/gt_depths.npz (key `data`, (N,480,640) metres, test-list order)."""
    root = Path(root)
    gt_path = root / "gt_depths.npz"
    if not gt_path.is_file():
        raise FileNotFoundError(f"{gt_path} does not exist; extract the labelled test set with "
                                f"`python data.py nyu_test --mat nyu_depth_v2_labeled.mat --splits splits.mat "
                                f"--out {root}`")
    with np.load(gt_path) as npz:
        if "data" not in npz:
            raise poses.InputError(f"{gt_path} has no key `data` (keys: {list(npz.keys())})")
        depths = npz["data"]
    images = sorted((root / "color").glob("*.png"))
    if len(images) != len(depths):
        raise poses.InputError(f"{root / 'color'} holds {len(images)} images but {gt_path} {len(depths)} depth maps")
    for path, depth in zip(images, depths):
        if depth.shape != NYU_FULL_SIZE:
            raise poses.InputError(f"{gt_path}: depth for {path.name} is {depth.shape}, expected {NYU_FULL_SIZE}")
        yield TestSample(read_image(path), depth.astype(np.float32), path.stem)


def import_mat_readers():
    """h5py (NYUv2's labelled .mat is HDF5) and scipy (splits.mat is MATLAB v5): an optional extra."""
    try:
        import h5py
        import scipy.io
    except ImportError as error:
        raise ImportError(f"reading NYUv2's .mat files needs h5py and scipy: {MAT_EXTRA}") from error
    return h5py, scipy.io


def extract_nyu_test(mat_path, splits_path, out):
    """Write the 654 test images of nyu_depth_v2_labeled.mat (indices `testNdxs` of splits.mat, 1-based)
    in the pre-extracted layout read by `nyu_test_set`."""
    h5py, sio = import_mat_readers()
    for path in (mat_path, splits_path):
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path} does not exist")
    indices = sio.loadmat(str(splits_path))["testNdxs"].ravel() - 1  # (654,) 0-based
    out = Path(out)
    (out / "color").mkdir(parents=True, exist_ok=True)
    with h5py.File(mat_path, "r") as mat:
        images, depths = mat["images"], mat["depths"]  # (N,3,W,H) uint8, (N,W,H) metres: MATLAB order
        gt = np.stack([np.asarray(depths[i]).T for i in indices]).astype(np.float32)  # (654,480,640)
        for k, i in enumerate(indices):
            rgb = np.asarray(images[i]).transpose(2, 1, 0)  # (480,640,3)
            cv2.imwrite(str(out / "color" / f"{k:04d}.png"), np.ascontiguousarray(rgb[..., ::-1]))
    np.savez_compressed(out / "gt_depths.npz", data=gt)
    return len(indices)


def read_split_sequences(path):
    """7-Scenes TrainSplit.txt / TestSplit.txt lines `sequenceN` -> folder names ['seq-0N', ...]."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"7-Scenes split file {path} does not exist; check --data_path")
    names = [line.strip() for line in Path(path).read_text().splitlines() if line.strip()]
    bad = [n for n in names if not (n.startswith("sequence") and n[len("sequence"):].isdigit())]
    if bad:
        raise poses.InputError(f"{path}: expected lines `sequenceN`, got {bad[0]!r}")
    return [f"seq-{int(n[len('sequence'):]):02d}" for n in names]


def read_7scenes_depth(path):
    """7-Scenes depth PNG (uint16 mm, 65535 = invalid) -> float32 metres with 0 where invalid."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        raise poses.InputError(f"depth map {path} is missing or not a 16-bit single-channel PNG")
    depth = raw.astype(np.float32) / DEPTH_PNG_SCALE
    depth[raw == SEVEN_SCENES_INVALID] = 0.0
    return depth


def seven_scenes_test_set(root, scene):
    """7-Scenes test frames of one scene: the first of every SEVEN_SCENES_TEST_EVERY frames of each
    sequence in TestSplit.txt, from <root>/<scene>/seq-XX/frame-NNNNNN.{color,depth}.png."""
    scene_dir = Path(root) / scene
    for seq in read_split_sequences(scene_dir / "TestSplit.txt"):
        colors = sorted((scene_dir / seq).glob("frame-*.color.png"))
        if not colors:
            raise FileNotFoundError(f"no frame-*.color.png in {scene_dir / seq}; check the 7-Scenes layout")
        for color in colors[::SEVEN_SCENES_TEST_EVERY]:
            depth = color.with_name(color.name.replace(".color.png", ".depth.png"))
            yield TestSample(read_image(color), read_7scenes_depth(depth), f"{scene}/{seq}/{color.stem}")


def scannet_test_set(root, list_file):
    """ScanNet test images from lines `sceneXXXX_XX N` over the exported layout
    <root>/<scene>/color/N.jpg, depth/N.png (uint16 mm); colour is resized to the depth resolution."""
    root = Path(root)
    for number, line in enumerate(Path(list_file).read_text().splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 2:
            raise poses.InputError(f"{list_file}:{number}: expected `scene frame`, got {line!r}")
        scene, frame = fields
        depth = read_depth_png(root / scene / "depth" / f"{frame}.png")
        rgb = read_image(root / scene / "color" / f"{frame}.jpg")
        rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        yield TestSample(rgb, depth, f"{scene}/{frame}")


def synthetic_test_set(root, split="test"):
    """Held-out synthetic frames of <root>/<split>_files.txt with their GT depth."""
    root = Path(root)
    for scene, frame, _ in read_split(root / f"{split}_files.txt"):
        yield TestSample(read_image(root / scene / image_name(frame)),
                         read_depth_png(root / scene / "depth" / f"{frame:06d}.png"), f"{scene}/{frame}")


def export_7scenes_sequences(root, scene, out, stride=1):
    """Write the training sequences (TrainSplit.txt) of one 7-Scenes scene in the layout of this module
    (<out>/<scene>_seq-XX/<frame:06d>.jpg, intrinsics.txt, poses_gt.txt, split files), so that COLMAP
    (`python poses.py`) and training run on it unchanged; every `stride`-th frame is kept."""
    scene_dir, out = Path(root) / scene, Path(out)
    names, counts = [], []
    for seq in read_split_sequences(scene_dir / "TrainSplit.txt"):
        colors = sorted((scene_dir / seq).glob("frame-*.color.png"))[::stride]
        if len(colors) < 3:
            raise ValueError(f"{scene_dir / seq} has fewer than 3 frames at stride {stride}")
        dest = out / f"{scene}_{seq}"
        dest.mkdir(parents=True, exist_ok=True)
        gt = {}
        for k, color in enumerate(colors):
            cv2.imwrite(str(dest / image_name(k)), read_image(color)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            world_from_cam = np.loadtxt(color.with_name(color.name.replace(".color.png", ".pose.txt")))  # (4,4)
            gt[image_name(k)] = np.linalg.inv(world_from_cam)  # cam_from_world
        (dest / "intrinsics.txt").write_text(" ".join(f"{v:.6f}" for v in SEVEN_SCENES_K) + "\n")
        poses.write_poses_txt(str(dest / "poses_gt.txt"), gt)
        names.append(dest.name)
        counts.append(len(colors))
    splits = make_splits(names, counts, test_scenes=0)  # test frames come from TestSplit.txt
    write_splits(out, splits)
    return splits


# ---------------------------------------------------------------------------
# Your own video: keyframes of any video OpenCV reads, in the layout above
# ---------------------------------------------------------------------------

VIDEO_MAX_WIDTH = 640  # ours: frames are stored at the video's own size, down to at most 640 px wide
MIN_KEPT_FRAMES = poses.MIN_FRAMES  # frame ids -1, 0, +1
BLUR_FRACTION = 0.2  # ours: a frame whose variance of the Laplacian is under 0.2x its neighbours' median is blurred
BLUR_WINDOW = 9  # ours: neighbours = 9 frames around it; the clip's median flagged sharp views of plain walls
DUPLICATE_MOTION_PX = 0.5  # ours: a median feature displacement under half a pixel is a repeated frame
MIN_MOTION_FRACTION = 0.02  # ours: default --min_motion, 2% of the stored width (13 px at 640)
MAX_CORNERS = 300  # Shi-Tomasi corners tracked from the last kept frame (cv2.goodFeaturesToTrack)
CORNER_QUALITY = 0.01  # relative corner quality (OpenCV's sample value)
CORNER_MIN_DISTANCE_PX = 5
MIN_TRACKED = 8  # ours: with fewer corners tracked the motion is unknown and the frame is kept
FRAMES_TXT = "frames.txt"  # <out>/<stem>/frames.txt: `name source_index time_s` per kept frame
DECODER_THREADS = 1  # ours: with FFmpeg's frame threads a damaged frame's error came with the read of the frame
# before it (measured on a cut-off mp4); decoded in one thread, each error comes with its own frame


def read_frame(capture):
    """capture.read() -> (ok, BGR frame or None, the decoder's error lines while it decoded that frame)."""
    with decoder_messages() as messages:
        ok, bgr = capture.read()
    return ok, bgr, messages


class VideoFrames:
    """Opened video: its decoded frames in order as RGB uint8 at the storage size, with its frame rate. Reading
    ends at the first frame that does not decode or that the decoder reports an error for, as at the cut of a
    file copied halfway: frames past it are never made up (`__iter__`). After a full read, `read` is the frames
    read and `damage` the decoder's first error line there (None: the file ended cleanly)."""

    def __init__(self, path, height=None, width=None):
        self.path = str(path)
        if not os.path.isfile(self.path):
            raise FileNotFoundError(f"video {self.path} does not exist")
        capture = cv2.VideoCapture(self.path, cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, DECODER_THREADS])
        ok, first, messages = read_frame(capture) if capture.isOpened() else (False, None, [])
        self.fps = capture.get(cv2.CAP_PROP_FPS) if ok else 0.0
        self.frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0  # the container's count (may be off)
        capture.release()
        if not ok or messages:
            why = f" (decoder: {messages[0]})" if messages else ""
            raise poses.InputError(f"{self.path} is not a video OpenCV can read (no frame could be decoded{why})")
        self.read, self.damage = None, None
        h0, w0 = first.shape[:2]
        scale = min(1.0, VIDEO_MAX_WIDTH / w0)
        self.height = height or (round(h0 * width / w0) if width else round(h0 * scale))
        self.width = width or (round(w0 * height / h0) if height else round(w0 * scale))

    def __iter__(self):
        """Yield (source index, time in seconds, RGB (H,W,3)) for every frame up to the end or the damage. A frame
        is yielded once the next read has shown it whole: when the read after it finds the file's end damaged (no
        frame, an error), its own data may be cut short, and it decodes without an error (measured on a cut-off
        mp4), so it is dropped too; a frame the next one was read after lies wholly before it in the file."""
        capture = cv2.VideoCapture(self.path, cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, DECODER_THREADS])
        index, held = 0, None
        try:
            while True:
                ok, bgr, messages = read_frame(capture)
                if held is not None and (ok or not messages):
                    yield held
                    index += 1
                if not ok or messages:  # a decoder that stops returning frames, or reports damage, ends the read
                    break
                held = (index, self.frame_time(capture, index), self.stored(bgr))
        finally:
            capture.release()
        self.read, self.damage = index, messages[0] if messages else None

    def frame_time(self, capture, index):
        """Seconds from the start of the frame just read, the index-th."""
        return index / self.fps if self.fps > 0 else capture.get(cv2.CAP_PROP_POS_MSEC) / 1000

    def stored(self, bgr):
        """A decoded BGR frame -> RGB (H,W,3) at the storage size."""
        if bgr.shape[:2] != (self.height, self.width):
            bgr = cv2.resize(bgr, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(bgr[..., ::-1])

    def ended_early(self):
        """The line that says where a damaged file's frames end (after a full read with `damage`)."""
        listed = f" of the {self.frames} the container lists" if self.frames > self.read else ""
        return (f"{self.path} ended early: read {self.read} frames{listed}; the next could not be decoded "
                f"(decoder: {self.damage}): the file was cut off or damaged there")


def grey(rgb):
    """RGB uint8 (H,W,3) -> grey uint8 (H,W)."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def sharpness(grey_image):
    """Variance of the Laplacian (Pech-Pacheco et al. 2000): low on blurred frames."""
    return float(cv2.Laplacian(grey_image, cv2.CV_64F).var())


def feature_motion_px(previous, current):
    """Median displacement (px) of Shi-Tomasi corners of `previous` tracked into `current` (pyramidal
    Lucas-Kanade) -> float, or inf when too few corners are found or tracked to tell."""
    corners = cv2.goodFeaturesToTrack(previous, MAX_CORNERS, CORNER_QUALITY, CORNER_MIN_DISTANCE_PX)  # (N,1,2)
    if corners is None or len(corners) < MIN_TRACKED:
        return math.inf
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, corners, None)  # (N,1,2), (N,1)
    found = status[:, 0] == 1
    if found.sum() < MIN_TRACKED:
        return math.inf
    return float(np.median(np.linalg.norm((tracked - corners)[found, 0], axis=1)))


@dataclass
class Keyframes:
    """What `select_keyframes` kept, as (source index, time_s) in order, and why it skipped the rest."""
    kept: list
    read: int
    skipped: dict  # reason -> count
    ended_early: str = None  # VideoFrames.ended_early's line when the file was cut off or damaged


def frame_verdict(index, motion, blurred, last_index, every, min_motion):
    """Why a frame is skipped (a Keyframes.skipped reason), or None to keep it."""
    if blurred:
        return "blurred"
    if last_index is None:
        return None
    if motion < DUPLICATE_MOTION_PX:
        return "duplicate"
    if every:
        return None if index - last_index >= every else "between --every"
    return None if motion >= min_motion else "too little motion"


def blurred_frames(scores):
    """Per frame: is its sharpness under BLUR_FRACTION x the median of the BLUR_WINDOW frames around it?"""
    half = BLUR_WINDOW // 2
    return [score < BLUR_FRACTION * np.median(scores[max(0, i - half):i + half + 1])
            for i, score in enumerate(scores)]


def select_keyframes(video, min_motion=None, every=None, max_frames=None, keep=None):
    """Keyframes of a VideoFrames: a first pass measures every frame's sharpness (`blurred_frames`); the
    second keeps a sharp frame when its corners moved `min_motion` px (median) since the last kept frame, or,
    with `every`, every N-th source frame that is no duplicate. `keep(k, rgb)` receives the k-th kept frame
    as it is found (frames are never all held in memory)."""
    scores = [sharpness(grey(rgb)) for _, _, rgb in video]
    ended_early = video.ended_early() if video.damage else None
    blurred = blurred_frames(scores)
    min_motion = MIN_MOTION_FRACTION * video.width if min_motion is None else min_motion
    kept, skipped, last = [], {}, None
    for index, time_s, rgb in video:
        if max_frames and len(kept) >= max_frames:
            break
        current = grey(rgb)
        motion = feature_motion_px(last, current) if last is not None else math.inf
        why = frame_verdict(index, motion, blurred[index], kept[-1][0] if kept else None, every, min_motion)
        if why:
            skipped[why] = skipped.get(why, 0) + 1
            continue
        if keep is not None:
            keep(len(kept), rgb)
        kept.append((index, time_s))
        last = current
    return Keyframes(kept, len(scores), skipped, ended_early)


def jpg_writer(folder):
    """keep(k, rgb) for select_keyframes: the k-th kept frame as <folder>/<k:06d>.jpg."""
    def keep(k, rgb):
        write_image(folder / image_name(k), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return keep


EXTRACTION_FIX = "use a longer video, a lower --min_motion or --every"  # how `data.py video` keeps more frames


def check_enough_frames(video_path, keyframes, min_frames=MIN_KEPT_FRAMES, fix=EXTRACTION_FIX):
    """A clip that kept fewer than min_frames frames is an error naming the file, the counts, the reasons and
    `fix`."""
    if len(keyframes.kept) >= min_frames:
        return
    skipped = ", ".join(f"{n} {why}" for why, n in keyframes.skipped.items()) or "none skipped"
    static = " (a static camera: no motion to learn depth from)" if keyframes.skipped.get("duplicate", 0) \
        + keyframes.skipped.get("too little motion", 0) > keyframes.read / 2 else ""
    ended = f" ({keyframes.ended_early})" if keyframes.ended_early else ""
    raise poses.InputError(f"{video_path}: kept {len(keyframes.kept)} of {keyframes.read} frames ({skipped})"
                           f"{static}{ended}; need at least {min_frames}: {fix}")


def read_frames_txt(path):
    """<stem>/frames.txt -> list of (name, source index, time_s)."""
    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    return [(name, int(index), float(time_s)) for name, index, time_s in rows]


def video_sequences(out):
    """{sequence name: kept frames} of the video sequences under `out` (the folders with a frames.txt)."""
    return {p.name: len(read_frames_txt(p / FRAMES_TXT)) for p in sorted(Path(out).iterdir())
            if (p / FRAMES_TXT).is_file()}


def extract_video(video_path, out, height=None, width=None, max_frames=None, min_motion=None, every=None,
                  overwrite=False, min_frames=MIN_KEPT_FRAMES, fix=EXTRACTION_FIX):
    """`python data.py video`: keyframes of a video -> <out>/<stem>/<frame:06d>.jpg + frames.txt, and split
    files over every video sequence in <out> (train, and val frames % VAL_EVERY == VAL_OFFSET). Written into
    <out>/<stem>.tmp_<pid> and renamed when complete -> (Keyframes, sequence folder). Fewer than `min_frames`
    kept frames is check_enough_frames's error (with `fix`), and nothing is written."""
    stem = Path(video_path).stem
    out = Path(out)
    dest = out / stem
    if dest.exists() and not overwrite:
        raise FileExistsError(f"{dest} exists; pass --overwrite to replace it, or choose another --out")
    video = VideoFrames(video_path, height, width)
    for stale in out.glob(f"{stem}.tmp_*"):  # left by a killed extraction
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out / f"{stem}.tmp_{os.getpid()}"
    tmp.mkdir(parents=True)
    try:
        keyframes = select_keyframes(video, min_motion, every, max_frames, keep=jpg_writer(tmp))
        check_enough_frames(video_path, keyframes, min_frames, fix)
        poses.atomic_write_text(str(tmp / FRAMES_TXT), "".join(f"{image_name(k)} {index} {time_s:.6f}\n"
                                                               for k, (index, time_s) in enumerate(keyframes.kept)))
        if dest.exists():
            shutil.rmtree(dest)
        os.rename(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    sequences = video_sequences(out)
    splits = {split: [] for split in SPLIT_NAMES}
    for name, frames in sequences.items():
        for split, lines in make_splits([name], frames, test_scenes=0).items():
            splits[split] += lines
    for split, lines in splits.items():  # atomically: a killed run leaves the previous split files
        poses.atomic_write_text(str(out / f"{split}_files.txt"), "".join(f"{s} {f} {side}\n" for s, f, side in lines))
    return keyframes, dest


def keyframes_report(video_path, keyframes, dest):
    """The one-paragraph report of `python data.py video`."""
    skipped = sum(keyframes.skipped.values())
    reasons = ", ".join(f"{n} {why}" for why, n in sorted(keyframes.skipped.items())) or "none"
    ended = f"\n{keyframes.ended_early}" if keyframes.ended_early else ""
    return (f"{video_path}: read {keyframes.read} frames, kept {len(keyframes.kept)}, skipped {skipped} ({reasons}) "
            f"-> {dest}/<frame:06d>.jpg, {dest / FRAMES_TXT}{ended}")


# ---------------------------------------------------------------------------
# Statistics and command line
# ---------------------------------------------------------------------------

def low_texture_mask(grey):
    """Low-texture pixels: mean Sobel gradient magnitude (per pixel, intensity in [0,1]) over a
    LOW_TEXTURE_WINDOW window below LOW_TEXTURE_GRADIENT. grey (H,W) float32 -> bool (H,W)."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / SOBEL_NORM  # (H,W)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / SOBEL_NORM
    local = cv2.blur(np.sqrt(gx * gx + gy * gy), (LOW_TEXTURE_WINDOW, LOW_TEXTURE_WINDOW))
    return local < LOW_TEXTURE_GRADIENT


def scene_stats(scene_dir):
    """Motion, depth range and low-texture fraction of one scene folder with poses_gt.txt and depth/."""
    gt = poses.read_poses_txt(str(scene_dir / "poses_gt.txt"))
    E = np.stack([gt[name] for name in sorted(gt)])  # (F,4,4)
    rotation = rotation_per_frame_deg(E[:, :3, :3])  # (F-1,)
    centres = poses.camera_centres(E)  # (F,3) c = -R^T t
    translation = np.linalg.norm(np.diff(centres, axis=0), axis=1)  # (F-1,)
    depth_files = sorted((scene_dir / "depth").glob("*.png"))
    if not depth_files:
        raise FileNotFoundError(f"no GT depth PNGs in {scene_dir / 'depth'}; stats needs the synthetic layout")
    valid = np.concatenate([d[d > 0] for d in map(read_depth_png, depth_files)])
    low = [low_texture_mask(cv2.cvtColor(read_image(scene_dir / name), cv2.COLOR_RGB2GRAY)
                            .astype(np.float32) / 255).mean() for name in sorted(gt)]
    return {"frames": len(E), "rot_mean": rotation.mean(), "rot_max": rotation.max(),
            "trans_mean": translation.mean(), "depth_min": valid.min(), "depth_max": valid.max(),
            "low_texture": float(np.mean(low))}


def stats_row(name, r):
    """One line of the stats table."""
    return (f"{name:<12}{r['frames']:>7}{r['rot_mean']:>9.2f} d{r['rot_max']:>7.2f} d"
            f"{r['trans_mean'] * 100:>10.1f} cm{r['depth_min']:>9.2f} - {r['depth_max']:<5.2f}"
            f"{r['low_texture']:>12.1%}")


def print_stats(data_path):
    """Print per-scene and overall renderer statistics of a dataset folder."""
    root = Path(data_path)
    scene_dirs = sorted(p for p in root.iterdir() if (p / "poses_gt.txt").is_file()) if root.is_dir() else []
    if not scene_dirs:
        raise FileNotFoundError(f"no scene folders with poses_gt.txt under {root}; "
                                f"write one with `python data.py synthetic --out {root}`")
    print(f"{'scene':<12}{'frames':>7}{'rot/frame':>11}{'rot max':>9}{'trans/frame':>13}"
          f"{'depth range (m)':>17}{'low-texture':>13}")
    rows = [scene_stats(d) for d in scene_dirs]
    for d, r in zip(scene_dirs, rows):
        print(stats_row(d.name, r))
    weights = np.array([r["frames"] for r in rows], float)
    overall = {key: np.average([r[key] for r in rows], weights=weights)
               for key in ("rot_mean", "trans_mean", "low_texture")}
    overall.update(frames=int(weights.sum()), rot_max=max(r["rot_max"] for r in rows),
                   depth_min=min(r["depth_min"] for r in rows), depth_max=max(r["depth_max"] for r in rows))
    print(stats_row("all", overall))
    print(f"low-texture: mean |grad I| over {LOW_TEXTURE_WINDOW}x{LOW_TEXTURE_WINDOW} below "
          f"{LOW_TEXTURE_GRADIENT} per pixel (I in [0,1])")


def main(argv=None):
    parser = argparse.ArgumentParser(description="GasMono synthetic indoor sequences")
    commands = parser.add_subparsers(dest="command", required=True)
    synth = commands.add_parser("synthetic", help="render a synthetic dataset in the on-disk layout")
    synth.add_argument("--out", required=True)
    synth.add_argument("--scenes", type=int, default=8)
    synth.add_argument("--frames", type=int, default=60)
    synth.add_argument("--height", type=int, default=256)
    synth.add_argument("--width", type=int, default=320)
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--test_scenes", type=int, default=None, help="held-out scenes (default 20%%)")
    synth.add_argument("--val_scenes", type=int, default=0, help="validation-only scenes before the test ones "
                                                                 "(0: val frames of the training scenes)")
    synth.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    stats = commands.add_parser("stats", help="print renderer statistics of a dataset folder")
    stats.add_argument("--data_path", required=True)
    nyu = commands.add_parser("nyu_test", help="extract NYUv2's 654 labelled test images from the official "
                                               f".mat files (needs `{MAT_EXTRA}`)")
    nyu.add_argument("--mat", required=True, help="nyu_depth_v2_labeled.mat")
    nyu.add_argument("--splits", required=True, help="splits.mat (holds testNdxs)")
    nyu.add_argument("--out", required=True)
    seven = commands.add_parser("7scenes", help="write one 7-Scenes scene's training sequences in this layout")
    seven.add_argument("--data_path", required=True, help="7-Scenes root holding <scene>/seq-XX/")
    seven.add_argument("--scene", required=True, choices=SEVEN_SCENES)
    seven.add_argument("--out", required=True)
    seven.add_argument("--stride", type=int, default=1, help="keep every stride-th frame")
    video = commands.add_parser("video", help="keyframes of your own video in this layout")
    video.add_argument("--video", required=True, help="any video file OpenCV reads")
    video.add_argument("--out", required=True, help="frames go to OUT/<video stem>/, split files to OUT/")
    video.add_argument("--height", type=int, help="stored height (default: the video's, scaled with --width)")
    video.add_argument("--width", type=int, help=f"stored width (default: the video's, at most {VIDEO_MAX_WIDTH})")
    video.add_argument("--max_frames", type=int, help="stop after keeping this many frames")
    video.add_argument("--min_motion", type=float, help="keep a frame when the median feature moved this many "
                                                        f"px since the last kept one (default {MIN_MOTION_FRACTION} "
                                                        "x width)")
    video.add_argument("--every", type=int, help="keep every N-th frame instead (blurred and repeated ones skipped)")
    video.add_argument("--overwrite", action="store_true", help="replace OUT/<video stem>/")
    args = parser.parse_args(argv)
    if args.command == "synthetic":
        start = time.perf_counter()
        splits = write_synthetic_dataset(args.out, args.scenes, args.frames, args.height, args.width,
                                         args.seed, args.test_scenes, args.overwrite, args.val_scenes)
        counts = ", ".join(f"{k} {len(v)}" for k, v in splits.items())
        print(f"wrote {args.scenes} scenes x {args.frames} frames ({args.height}x{args.width}) to {args.out} "
              f"in {time.perf_counter() - start:.1f} s; split lines: {counts}")
    elif args.command == "stats":
        print_stats(args.data_path)
    elif args.command == "nyu_test":
        print(f"wrote {extract_nyu_test(args.mat, args.splits, args.out)} test images to {args.out}")
    elif args.command == "video":
        keyframes, dest = extract_video(args.video, args.out, args.height, args.width, args.max_frames,
                                        args.min_motion, args.every, args.overwrite)
        print(keyframes_report(args.video, keyframes, dest))
    else:
        splits = export_7scenes_sequences(args.data_path, args.scene, args.out, args.stride)
        print(f"wrote {args.scene} training sequences to {args.out}: {len(splits['train'])} train, "
              f"{len(splits['val'])} val lines")


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, FileExistsError, ValueError, poses.NoSpace) as error:  # bad inputs, a full disk
        sys.exit(f"data.py: error: {error}")
