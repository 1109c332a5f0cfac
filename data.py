"""data.py: the frames NAS3R learns from, procedural and real, and the sampler that feeds training.

NAS3R (Huang et al., CVPR 2026) learns from raw multi-view frames alone; the cameras and depths
this module also returns are ground truth used only for evaluation. Three parts:

1. Procedural scenes, no download. A seeded generator describes a scene analytically (a textured
   box room, boxes, spheres, pillars and a camera path); `ray_cast` renders only the requested
   frames, exactly and in closed form, with z-depth. It is an independent renderer, not
   render.py, so the model cannot simply learn its own splatter. Two kinds:
   - "room", in the manner of RE10K: a walk through a room whose floating objects stand 1.5-4
     units from the camera and whose walls stand 3.5-6 units beyond the path; every frame the
     camera turns (yaw plus a slow wobble) and steps (forward to sideways).
   - "turntable", in the manner of DTU: an object with small satellites on a floor inside a
     textured backdrop, the cameras on an arc looking at its centre.
   At small resolution a yaw and a sideways step look alike when all surfaces are far (the
   rotation/translation ambiguity of small, narrow-view motions): the defaults put near objects
   in front of far walls (parallax), use 50-75 degree fields of view, turn 0.4-1.2 degrees per
   frame and orbit turntables, at 64 x 64.
   Textures live in world space (3D), so every view sees the same surface colour: multi-octave
   value noise (Perlin 1985), checkers, stripes and colour blobs, times fine-grain noise, shaded
   by a view-independent half-Lambert term. Default z-depths: rooms about 1.1-10.6 units
   (median 3.8), turntables 1.4-14 (median 3.3); `scale` multiplies them.
2. Real data, all returned as one `Scene` type: pixelSplat chunks (RE10K, ACID, DL3DV; Charatan
   et al. 2024), NeRF/Blender (Mildenhall et al. 2020), instant-ngp (Mueller et al. 2022), LLFF
   (Mildenhall et al. 2019) and a plain folder of photos; `load_scenes` detects the format and
   `resize_crop` fits a scene to the model resolution with K adjusted.
3. `ViewSampler` picks context and target frames with NAS3R's frame-gap curriculum (the
   authors' code); `TrainStream` turns a source into one deterministic `Batch` per training step.

Pipeline:  source (ProceduralDataset | ChunkDataset | SceneList) -> ViewSampler picks frames
-> source.scene(i, frames) -> random horizontal flip -> make_batch -> Batch (B, V, 3, H, W).
A source has len(source), .name(i), .find(name), .num_frames(i) and .scene(i, frames=None).

Conventions (shape letters, OpenCV cameras, K in pixels with pixel centres at +0.5, z-depth) are
written once, in render.py's docstring. In the ray caster R counts rays and F frames.
"""
import colorsys
import json
import math
import random
import warnings
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn.functional as F

from render import focal_from_fov, intrinsics, invert_rigid

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# OpenGL / Blender camera axes (x right, y up, z back) to OpenCV (x right, y down, z forward):
# c2w_cv = c2w_gl @ GL_TO_CV negates the camera's y and z axes (columns 1 and 2).
GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))


# ----------------------------------------------------------------------------- scenes and batches

@dataclass
class Scene:
    """The frames of one scene, as every loader and generator returns them."""
    images: torch.Tensor                  # (V, 3, H, W) float in [0, 1]
    c2w: Optional[torch.Tensor]           # (V, 4, 4) OpenCV camera-to-world; None: no cameras
    K: Optional[torch.Tensor]             # (V, 3, 3) intrinsics in pixels; None: no cameras
    depth: Optional[torch.Tensor] = None  # (V, H, W) ground-truth z-depth, where the source has it
    name: str = ""                        # unique key: the evaluation index is keyed by it

    def __post_init__(self):
        if self.images.ndim != 4 or self.images.shape[1] != 3:
            raise ValueError(f"scene {self.name!r}: images must be (V, 3, H, W), "
                             f"got {tuple(self.images.shape)}")
        V, _, H, W = self.images.shape
        for what, value, shape in (("c2w", self.c2w, (V, 4, 4)), ("K", self.K, (V, 3, 3)),
                                   ("depth", self.depth, (V, H, W))):
            if value is not None and tuple(value.shape) != shape:
                raise ValueError(f"scene {self.name!r}: {what} must be {shape}, "
                                 f"got {tuple(value.shape)}")
        if (self.c2w is None) != (self.K is None):
            raise ValueError(f"scene {self.name!r}: give both c2w and K, or neither")

    def __len__(self):
        return self.images.shape[0]

    def select(self, frames):
        """The scene restricted to the given frame indices, in that order."""
        frames = _check_frames(frames, len(self), self.name)
        pick = lambda x: None if x is None else x[frames]
        return Scene(self.images[frames], pick(self.c2w), pick(self.K), pick(self.depth),
                     self.name)


def _check_frames(frames, n_frames, name):
    frames = list(range(n_frames)) if frames is None else [int(f) for f in frames]
    bad = [f for f in frames if not 0 <= f < n_frames]
    if bad:
        raise ValueError(f"scene {name!r}: frames {bad} out of range 0..{n_frames - 1}")
    return frames


@dataclass
class Batch:
    """B scenes with the same views per scene, ordered [context..., target...]."""
    images: torch.Tensor           # (B, V, 3, H, W) in [0, 1]
    c2w: Optional[torch.Tensor]    # (B, V, 4, 4) relative to view 0 (I), as the model predicts
    K: Optional[torch.Tensor]      # (B, V, 3, 3) pixels
    depth: Optional[torch.Tensor]  # (B, V, H, W) ground-truth z-depth, for evaluation only
    n_context: int                 # the first n_context views are context views
    names: list                    # B scene names
    frames: list                   # B lists of V frame indices into each scene

    def to(self, device):
        move = lambda x: None if x is None else x.to(device)
        return replace(self, images=move(self.images), c2w=move(self.c2w), K=move(self.K),
                       depth=move(self.depth))


def make_batch(scenes, n_context, frames=None):
    """Stack scenes of equal view count and image size into a Batch.

    Poses are re-expressed relative to each scene's view 0 (c2w_v <- inv(c2w_0) c2w_v), the
    frame the model predicts in; z-depth does not change under this rigid change of frame.
    """
    shapes = {tuple(s.images.shape) for s in scenes}
    if len(shapes) != 1:
        raise ValueError(f"make_batch: scenes {[s.name for s in scenes]} differ in views or image "
                         f"size {sorted(shapes)}; resize them with resize_crop first")
    if not 1 <= n_context <= scenes[0].images.shape[0]:
        raise ValueError(f"make_batch: n_context must be in 1..V={scenes[0].images.shape[0]}, "
                         f"got {n_context}")
    stack = lambda xs: None if any(x is None for x in xs) else torch.stack(xs)
    c2w = stack([s.c2w for s in scenes])                           # (B, V, 4, 4)
    if c2w is not None:
        c2w = invert_rigid(c2w[:, :1]) @ c2w
    frames = frames or [list(range(len(s))) for s in scenes]
    return Batch(torch.stack([s.images for s in scenes]), c2w, stack([s.K for s in scenes]),
                 stack([s.depth for s in scenes]), n_context, [s.name for s in scenes], frames)


def hflip(scene):
    """Mirror a scene left-right, cameras included (the paper's 50% flip).

    Mirroring the world by S = diag(-1, 1, 1, 1) and every camera frame by S maps camera
    coordinates (x, y, z) to (-x, y, z): pixel u goes to W - u when cx goes to W - cx. The
    mirrored pose S c2w S is again a rotation (det S^2 = 1).
    """
    W = scene.images.shape[-1]
    c2w = K = depth = None
    if scene.c2w is not None:
        S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=scene.c2w.dtype))
        c2w = S @ scene.c2w @ S
        K = scene.K.clone()
        K[:, 0, 2] = W - K[:, 0, 2]
    if scene.depth is not None:
        depth = scene.depth.flip(-1)
    return Scene(scene.images.flip(-1), c2w, K, depth, scene.name)


def resize_crop(scene, image_size):
    """Resize on the short side to cover image_size (H, W), then centre-crop; K adjusted.

    With pixel centres at +0.5, resizing W -> W' maps every image coordinate x to x W' / W, so
    fx and cx scale by W' / W (fy, cy by H' / H); a crop starting at column `left` subtracts
    `left` from cx. Images use antialiased bilinear resampling; depth uses nearest samples so
    that no depth is invented across an edge.
    """
    H, W = scene.images.shape[-2:]
    H2, W2 = image_size
    if (H, W) == (H2, W2):
        return scene
    s = max(H2 / H, W2 / W)
    Hr, Wr = max(H2, round(H * s)), max(W2, round(W * s))
    top, left = (Hr - H2) // 2, (Wr - W2) // 2
    crop = lambda x: x[..., top:top + H2, left:left + W2]
    images = F.interpolate(scene.images, size=(Hr, Wr), mode="bilinear", align_corners=False,
                           antialias=True).clamp(0, 1)             # (V, 3, Hr, Wr)
    depth = K = None
    if scene.depth is not None:
        depth = crop(F.interpolate(scene.depth[:, None], size=(Hr, Wr),
                                   mode="nearest-exact")[:, 0])    # (V, H2, W2)
    if scene.K is not None:
        K = scene.K.clone()
        K[:, 0] *= Wr / W                                          # fx, cx
        K[:, 1] *= Hr / H                                          # fy, cy
        K[:, 0, 2] -= left
        K[:, 1, 2] -= top
    return Scene(crop(images), scene.c2w, K, depth, scene.name)


class SceneList:
    """A source over Scenes held in memory (e.g. from load_scenes), for TrainStream and eval."""

    def __init__(self, scenes):
        self.scenes = list(scenes)
        self._position = {s.name: i for i, s in enumerate(self.scenes)}

    def __len__(self):
        return len(self.scenes)

    def name(self, i):
        return self.scenes[i].name

    def find(self, name):
        if name not in self._position:
            raise KeyError(f"scene {name!r} is not in this SceneList")
        return self._position[name]

    def num_frames(self, i):
        return len(self.scenes[i])

    def scene(self, i, frames=None):
        return self.scenes[i].select(frames)


# ----------------------------------------------------------------------------- procedural textures

NOISE_GRID = 32  # the value-noise lattice is periodic with this many cells per axis (2^k)


def value_noise(q, lattice):
    """Trilinear value noise with Perlin's smoothstep fade. q (P, 3) in lattice cells -> (P,).

    lattice (G, G, G) holds one random value in [0, 1] per integer point, wrapped periodically
    (G a power of two, so `& (G - 1)` wraps negative indices too).
    """
    G = lattice.shape[0]
    base = torch.floor(q)
    w = q - base
    w = w * w * (3 - 2 * w)                                        # C1 across cell borders
    i0 = base.long()                                               # (P, 3)
    i1 = i0 + 1
    x = ((i0[:, 0] & (G - 1)) * G * G, (i1[:, 0] & (G - 1)) * G * G)
    y = ((i0[:, 1] & (G - 1)) * G, (i1[:, 1] & (G - 1)) * G)
    z = (i0[:, 2] & (G - 1), i1[:, 2] & (G - 1))
    flat = lattice.reshape(-1)                                     # (G^3,)
    corner = lambda a, b, c: flat[x[a] + y[b] + z[c]]              # (P,)
    wx, wy, wz = w.unbind(-1)
    along_x = [torch.lerp(corner(0, b, c), corner(1, b, c), wx) for b in (0, 1) for c in (0, 1)]
    along_y = [torch.lerp(along_x[c], along_x[2 + c], wy) for c in (0, 1)]
    return torch.lerp(along_y[0], along_y[1], wz)


def fbm(q, lattice, octaves):
    """Fractal noise: octave k has 2^k times the frequency and 2^-k the weight. (P, 3) -> (P,)."""
    total, norm = 0.0, 0.0
    for k in range(octaves):
        # the shift keeps octaves from sharing lattice points (which would correlate them)
        total = total + 0.5 ** k * value_noise(q * 2 ** k + 7.31 * k, lattice)
        norm += 0.5 ** k
    return total / norm


# Patterns: pattern coordinates q (P, 3), stripe directions (P, 3) -> mix weight (P,) in [0, 1].
def pattern_noise(q, direction, lattice):
    return (2.5 * (fbm(q, lattice, 4) - 0.5) + 0.5).clamp(0, 1)   # contrast-stretched fBm


def pattern_checker(q, direction, lattice):
    return torch.floor(q).sum(-1).remainder(2)                     # 3D checker: 2D on any plane


def pattern_stripes(q, direction, lattice):
    wave = torch.sin(2 * math.pi * (q * direction).sum(-1))
    return 0.5 + 0.5 * torch.tanh(3 * wave)                        # sharpened sine stripes


def pattern_blobs(q, direction, lattice):
    return ((value_noise(q, lattice) - 0.42) / 0.16).clamp(0, 1)   # sharp-edged colour blobs


PATTERNS = (pattern_noise, pattern_checker, pattern_stripes, pattern_blobs)


@dataclass
class Materials:
    """Per-material texture parameters of a procedural scene; Nm materials."""
    kind: torch.Tensor       # (Nm,) long, index into PATTERNS
    colours: torch.Tensor    # (Nm, 3, 3) RGB: dark pattern colour, bright pattern colour, accent
    frequency: torch.Tensor  # (Nm,) pattern cells per world unit
    direction: torch.Tensor  # (Nm, 3) unit stripe direction
    offset: torch.Tensor     # (Nm, 3) lattice offset, so materials sharing the lattice differ


def surface_colour(points, normals, material, spec):
    """Lambertian colour of surface points. points, normals (P, 3), material (P,) -> (P, 3).

    Everything depends on the world position and normal only, never on the viewer, so a point
    has one colour in every view (what the reprojection test checks).
    """
    m, lattice = spec.materials, spec.lattice
    q = points * m.frequency[material, None] + m.offset[material]  # (P, 3) pattern coordinates
    mix = torch.zeros_like(q[:, 0])
    for k, pattern in enumerate(PATTERNS):
        sel = (m.kind[material] == k).nonzero().squeeze(1)
        if len(sel):
            mix[sel] = pattern(q[sel], m.direction[material[sel]], lattice)
    c = m.colours[material]                                        # (P, 3, 3)
    colour = torch.lerp(c[:, 0], c[:, 1], mix[:, None])
    accent = ((value_noise(0.37 * q + 3.1, lattice) - 0.62) / 0.1).clamp(0, 1)  # rare big spots
    colour = torch.lerp(colour, c[:, 2], accent[:, None])
    colour = colour * (0.7 + 0.6 * fbm(3.7 * q + 1.3, lattice, 2)[:, None])  # fine grain
    # half-Lambert (0.5 + 0.5 n.l): every face stays lit, and brightness depends on orientation
    shade = 0.45 + 0.55 * (0.5 + 0.5 * normals @ spec.light)       # (P,)
    return (colour * shade[:, None]).clamp(0, 1)


# ----------------------------------------------------------------------------- exact ray caster

@dataclass
class SceneSpec:
    """Analytic description of a procedural scene: cheap to build; frames are ray cast on demand.

    The room is the inside of an axis-aligned box and encloses everything, so every ray hits.
    Nb boxes (rotated about the world y axis), Ns spheres, F frames on the camera path.
    """
    room_lo: torch.Tensor           # (3,) room corner with the smallest coordinates
    room_hi: torch.Tensor           # (3,) room corner with the largest coordinates
    room_materials: torch.Tensor    # (6,) long, material per face: -x, +x, -y (ceiling), +y, -z, +z
    box_centres: torch.Tensor       # (Nb, 3)
    box_half: torch.Tensor          # (Nb, 3) half-sizes along the box's own axes
    box_yaw: torch.Tensor           # (Nb,) rotation about the world y axis, radians
    box_materials: torch.Tensor     # (Nb,) long
    sphere_centres: torch.Tensor    # (Ns, 3)
    sphere_radii: torch.Tensor      # (Ns,)
    sphere_materials: torch.Tensor  # (Ns,) long
    materials: Materials
    lattice: torch.Tensor           # (G, G, G) value-noise lattice
    light: torch.Tensor             # (3,) unit vector towards the light
    c2w: torch.Tensor               # (F, 4, 4) OpenCV camera path
    fov: float                      # horizontal field of view, radians (square pixels, centred)
    kind: str                       # "room" or "turntable"
    centre: Optional[torch.Tensor] = None  # (3,) the point turntable cameras look at

    def intrinsics(self, image_size):
        """K (3, 3) in pixels for an image of size (H, W): the FOV is horizontal."""
        H, W = image_size
        f = focal_from_fov(torch.tensor(self.fov, dtype=self.c2w.dtype), W)
        return intrinsics(f, f, torch.tensor(W / 2.0).to(f), torch.tensor(H / 2.0).to(f))


HIT_EPS = 1e-4  # least ray parameter that counts as a hit (no self-intersection at the origin)


def camera_rays(c2w, K, image_size):
    """World rays through pixel centres. c2w (F, 4, 4), K (F, 3, 3) -> origins, dirs (F, H*W, 3).

    The camera-space direction is ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1): its z is 1, so
    the ray parameter t of a hit is its z-depth, exactly.
    """
    H, W = image_size
    v, u = torch.meshgrid(torch.arange(H, dtype=c2w.dtype) + 0.5,
                          torch.arange(W, dtype=c2w.dtype) + 0.5, indexing="ij")  # (H, W)
    fx, fy, cx, cy = (K[:, i, j, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))  # (F, 1)
    x = (u.reshape(1, -1) - cx) / fx                               # (F, H*W)
    y = (v.reshape(1, -1) - cy) / fy
    d_cam = torch.stack([x, y, torch.ones_like(x)], -1)            # (F, H*W, 3)
    d = d_cam @ c2w[:, :3, :3].transpose(-1, -2)                   # (F, H*W, 3) rotated to world
    return c2w[:, None, :3, 3].expand_as(d), d


def _nonzero(d):
    return torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)  # rays parallel to a slab


def hit_room(o, d, lo, hi):
    """Where rays from inside a box leave it. o, d (R, 3) -> t (R,), normal (R, 3), face (R,).

    The normal faces inwards; face numbers -x, +x, -y, +y, -z, +z as 0..5.
    """
    d = _nonzero(d)
    t_exit = torch.maximum((lo - o) / d, (hi - o) / d)             # (R, 3) exit per axis
    t, axis = t_exit.min(-1)
    d_axis = d.gather(-1, axis[:, None])                           # (R, 1)
    normal = -torch.sign(d_axis) * F.one_hot(axis, 3).to(d)        # (R, 3) faces the inside
    face = 2 * axis + (d_axis[:, 0] > 0).long()                    # -x, +x, -y, +y, -z, +z
    return t, normal, face


def yaw_matrix(yaw):
    """Rotations about the world y axis. (...,) -> (..., 3, 3); z turns towards +x for yaw > 0."""
    c, s, zero, one = torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, zero, s, zero, one, zero, -s, zero, c], -1).unflatten(-1, (3, 3))


def hit_boxes(o, d, centres, half, yaw):
    """Slab test (Kay and Kajiya 1986) in each box's frame.

    o, d (R, 3) -> t (Nb, R) (inf where missed), outward normal (Nb, R, 3).
    """
    rot = yaw_matrix(yaw)                                          # (Nb, 3, 3) box to world
    o_box = (o[None] - centres[:, None]) @ rot                     # (Nb, R, 3) = R^T (o - c)
    d_box = _nonzero(d[None] @ rot)                                # (Nb, R, 3)
    t1 = (-half[:, None] - o_box) / d_box
    t2 = (half[:, None] - o_box) / d_box
    t_near, axis = torch.minimum(t1, t2).max(-1)                   # (Nb, R) entry and its axis
    t_far = torch.maximum(t1, t2).min(-1).values
    hit = (t_near <= t_far) & (t_near > HIT_EPS)
    n_box = -torch.sign(d_box.gather(-1, axis[..., None])) * F.one_hot(axis, 3).to(d)
    normal = n_box @ rot.transpose(-1, -2)                         # (Nb, R, 3) back to world
    return torch.where(hit, t_near, torch.full_like(t_near, math.inf)), normal


def hit_spheres(o, d, centres, radii):
    """Nearer root of |o + t d - c|^2 = r^2. o, d (R, 3) -> t (Ns, R), normal (Ns, R, 3)."""
    oc = o[None] - centres[:, None]                                # (Ns, R, 3)
    a = (d * d).sum(-1)                                            # (R,)
    b = (oc * d[None]).sum(-1)                                     # (Ns, R) half the linear term
    c = (oc * oc).sum(-1) - radii[:, None] ** 2
    disc = b * b - a * c
    t = (-b - disc.clamp(min=0).sqrt()) / a
    hit = (disc >= 0) & (t > HIT_EPS)
    t = torch.where(hit, t, torch.full_like(t, math.inf))
    normal = (oc + torch.where(hit, t, 0)[..., None] * d[None]) / radii[:, None, None]
    return t, normal


def nearest_hit(spec, o, d):
    """First surface along each ray. o, d (R, 3) -> t (R,), normal (R, 3), material (R,)."""
    t_room, n_room, face = hit_room(o, d, spec.room_lo, spec.room_hi)
    t_box, n_box = hit_boxes(o, d, spec.box_centres, spec.box_half, spec.box_yaw)
    t_sph, n_sph = hit_spheres(o, d, spec.sphere_centres, spec.sphere_radii)
    R = o.shape[0]
    t_all = torch.cat([t_room[None], t_box, t_sph])                # (1 + Nb + Ns, R)
    n_all = torch.cat([n_room[None], n_box, n_sph])                # (1 + Nb + Ns, R, 3)
    m_all = torch.cat([spec.room_materials[face][None],
                       spec.box_materials[:, None].expand(-1, R),
                       spec.sphere_materials[:, None].expand(-1, R)])  # (1 + Nb + Ns, R)
    t, k = t_all.min(0)
    normal = n_all.gather(0, k[None, :, None].expand(1, R, 3))[0]  # (R, 3)
    return t, normal, m_all.gather(0, k[None])[0]


def ray_cast(spec, c2w, K, image_size):
    """Render frames of a procedural scene exactly: one ray per pixel centre, closed-form hits.

    c2w (F, 4, 4), K (F, 3, 3) or (3, 3) pixels, image_size (H, W)
    -> images (F, 3, H, W) in [0, 1], depth (F, H, W) z-depth.
    """
    H, W = image_size
    K = K.expand(c2w.shape[0], 3, 3)
    o, d = camera_rays(c2w, K, image_size)                         # (F, H*W, 3) each
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)                      # (R, 3), R = F*H*W
    t, normal, material = nearest_hit(spec, o, d)
    colour = surface_colour(o + t[:, None] * d, normal, material, spec)  # (R, 3)
    images = colour.reshape(-1, H, W, 3).permute(0, 3, 1, 2)       # (F, 3, H, W)
    return images.contiguous(), t.reshape(-1, H, W)


# ----------------------------------------------------------------------------- scene generators

@dataclass
class ProceduralConfig:
    """Parameters of the procedural generators. Ranges (lo, hi) are drawn uniformly per scene.

    Lengths are in scene units before `scale`; angles in degrees.
    """
    fov_deg: tuple = (50.0, 75.0)         # horizontal FOV of rooms: wide views tell yaw from a step
    turntable_fov_deg: tuple = (40.0, 60.0)  # horizontal FOV of turntables: the object fills more
    scale: float = 1.0                    # multiplies every length, hence every depth
    wall_texture: tuple = (0.6, 1.6)      # pattern cells per unit on walls, floor and ceiling
    object_texture: tuple = (1.5, 4.0)    # pattern cells per unit on objects
    # rooms (RE10K-like walks)
    room_margin: tuple = (3.5, 6.0)       # distance from the camera path's bounding box to a wall
    room_floor: tuple = (1.2, 1.8)        # floor below the camera
    room_ceiling: tuple = (1.4, 2.4)      # ceiling above the camera
    room_objects: tuple = (3, 6)          # number of spheres, boxes and pillars (inclusive)
    object_distance: tuple = (1.5, 4.0)   # from the camera that is made to see it to its centre
    object_size: tuple = (0.25, 0.6)      # sphere radius or box half-size
    object_height: tuple = (-0.6, 0.6)    # centre height relative to the camera (y points down)
    clearance: float = 1.25               # least distance from any camera to any object's surface
    step: tuple = (0.03, 0.08)            # camera translation per frame
    yaw_rate: tuple = (0.4, 1.2)          # mean turn per frame, either direction
    sideways_deg: float = 90.0            # motion direction within +-this of the view direction
    wobble_deg: float = 4.0               # amplitude of the slow yaw and pitch oscillation
    pure_motion: float = 0.0              # chance that a room's camera only turns or only steps
    # turntables (DTU-like orbits around an object)
    orbit_radius: tuple = (2.2, 3.5)      # camera distance to the object's centre (kept clear)
    elevation_deg: tuple = (15.0, 35.0)   # camera elevation above the centre
    arc_deg: tuple = (45.0, 100.0)        # azimuth covered by the whole path
    object_radius: tuple = (0.5, 0.8)     # the central object's radius or half-size
    satellites: tuple = (1, 3)            # small objects around the central one (inclusive)
    backdrop: tuple = (5.5, 8.0)          # half-size of the room around the turntable


# Procedural training scenes by name (train.py --train-scenes). "walks" are the test rooms' own
# distribution. "well_posed" is for learning pose at 64 px: a wide view (at 90 degrees what tells
# a yaw from a sideways step is as large as the motion itself, at 60 about a third), near objects
# before far walls for parallax, longer steps, turn and step drawn independently, and a third of
# the paths turning on the spot or stepping without turning. Validation and test stay walks.
SCENE_CONFIGS = {
    "walks": ProceduralConfig(),
    "well_posed": ProceduralConfig(fov_deg=(75.0, 100.0), step=(0.05, 0.12), yaw_rate=(0.2, 1.5),
                                   room_objects=(5, 8), object_distance=(1.0, 3.0),
                                   clearance=0.8, pure_motion=0.3),
}


def _random_material(rng, frequency):
    """Texture parameters of one material: a pattern, a contrasting palette, a scale."""
    hue = rng.random()
    colours = [colorsys.hsv_to_rgb(hue, rng.uniform(0.4, 1.0), rng.uniform(0.1, 0.4)),
               colorsys.hsv_to_rgb((hue + rng.uniform(0.2, 0.8)) % 1, rng.uniform(0.3, 1.0),
                                   rng.uniform(0.75, 1.0)),
               colorsys.hsv_to_rgb(rng.random(), 1.0, rng.uniform(0.6, 1.0))]
    return dict(kind=rng.randrange(len(PATTERNS)), colours=colours,
                frequency=rng.uniform(*frequency), direction=_random_unit(rng),
                offset=[rng.uniform(0, NOISE_GRID) for _ in range(3)])


def _random_unit(rng):
    v = [rng.gauss(0, 1) for _ in range(3)]
    n = math.sqrt(sum(x * x for x in v)) or 1.0
    return [x / n for x in v]


def _materials(dicts):
    t = lambda key, dtype=torch.float32: torch.tensor([m[key] for m in dicts], dtype=dtype)
    return Materials(t("kind", torch.long), t("colours"), t("frequency"), t("direction"),
                     t("offset"))


def _euler_c2w(yaw, pitch, roll, position):
    """c2w (F, 4, 4) from yaw (about world y), pitch (camera x), roll (camera z), each (F,)."""
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    cp, sp, cr, sr = torch.cos(pitch), torch.sin(pitch), torch.cos(roll), torch.sin(roll)
    rx = torch.stack([one, zero, zero, zero, cp, -sp, zero, sp, cp], -1).unflatten(-1, (3, 3))
    rz = torch.stack([cr, -sr, zero, sr, cr, zero, zero, zero, one], -1).unflatten(-1, (3, 3))
    return _pose(yaw_matrix(yaw) @ rx @ rz, position)


def _pose(rotation, position):
    """c2w (F, 4, 4) from rotations (F, 3, 3) and camera centres (F, 3)."""
    c2w = torch.eye(4).repeat(len(rotation), 1, 1)
    c2w[:, :3, :3], c2w[:, :3, 3] = rotation, position
    return c2w


def look_at(eye, target):
    """OpenCV c2w (F, 4, 4) for cameras at eye (F, 3) looking at target (3,), world y down."""
    z = F.normalize(target - eye, dim=-1)                          # forward
    down = torch.tensor([0.0, 1.0, 0.0]).expand_as(z)
    x = F.normalize(torch.linalg.cross(down, z), dim=-1)           # right = down x forward
    y = torch.linalg.cross(z, x)                                   # down, orthogonal to both
    return _pose(torch.stack([x, y, z], -1), eye)


def _room_path(rng, n, cfg):
    """A smooth walk: the camera turns and steps in a direction fixed relative to its heading."""
    s = torch.linspace(0, 1, n)                                    # (F,) path parameter
    wob = math.radians(cfg.wobble_deg)
    phase = [rng.uniform(0, 2 * math.pi) for _ in range(4)]
    rate = math.radians(rng.uniform(*cfg.yaw_rate)) * rng.choice((-1, 1))
    yaw = rng.uniform(0, 2 * math.pi) + rate * torch.arange(n) + wob * torch.sin(2 * math.pi * s
                                                                                  + phase[0])
    pitch = 0.5 * wob * torch.sin(2 * math.pi * 1.3 * s + phase[1])
    roll = 0.2 * wob * torch.sin(2 * math.pi * 0.7 * s + phase[2])
    offset = math.radians(rng.uniform(-cfg.sideways_deg, cfg.sideways_deg))
    length = rng.uniform(*cfg.step)
    bob = 0.05 * torch.sin(2 * math.pi * 2 * s + phase[3])          # a slight walking bob
    pure = rng.random() if cfg.pure_motion > 0 else 1.0  # no draw: the default rooms unchanged
    if pure < cfg.pure_motion / 2:                                 # turn on the spot
        length, bob = 0.0, torch.zeros_like(bob)
    elif pure < cfg.pure_motion:                                   # step without turning
        yaw, pitch, roll = torch.full_like(yaw, yaw[0].item()), 0 * pitch, 0 * roll
    heading = yaw + offset
    step = length * torch.stack([torch.sin(heading), torch.zeros(n), torch.cos(heading)],
                                -1)  # (F, 3)
    position = torch.cumsum(step, 0) - step[0]                     # starts at the origin
    position[:, 1] = bob
    return _euler_c2w(yaw, pitch, roll, position)


def _fits(obj, placed, cams, lo, hi, clearance):
    """Whether an object (kind, centre, size) keeps clear of the walls, cameras and others."""
    kind, c, r = obj
    flat = kind == "pillar"                                        # pillars span floor to ceiling
    inside = all(lo[a] + r + 0.1 < c[a] < hi[a] - r - 0.1 for a in ((0, 2) if flat else range(3)))
    dist = lambda p: math.dist((p[0], p[2]), (c[0], c[2])) if flat else math.dist(p, c)
    if not inside or min(dist(p) for p in cams) < r + clearance:
        return False
    for kind2, c2, r2 in placed:
        gap = math.dist((c[0], c[2]), (c2[0], c2[2])) if flat or kind2 == "pillar" \
            else math.dist(c, c2)
        if gap < r + r2 + 0.1:
            return False
    return True


def _room_object(rng, centre, size, lo, hi):
    """A random sphere, box or pillar at centre -> (kind, primitive, bounding radius)."""
    kind, yaw = rng.choice(("sphere", "box", "pillar")), rng.uniform(0, math.pi)
    if kind == "sphere":
        return kind, (centre, size), size
    if kind == "box":
        half = [size * rng.uniform(0.6, 1.4) for _ in range(3)]
        return kind, (centre, half, yaw), math.hypot(*half)
    half = [0.5 * size, (hi[1] - lo[1]) / 2, 0.5 * size]           # pillar: floor to ceiling
    return kind, ([centre[0], (lo[1] + hi[1]) / 2, centre[2]], half, yaw), 0.5 * size * 2 ** 0.5


def _room_objects(rng, c2w, lo, hi, fov, cfg):
    """Objects each in view of one path camera, clear of every camera, wall and other object.

    Returns boxes [(centre, half-sizes, yaw)] and spheres [(centre, radius)].
    """
    cams = c2w[:, :3, 3].tolist()
    count, placed, boxes, spheres = rng.randint(*cfg.room_objects), [], [], []
    for _ in range(30 * count):                                    # rejection sampling
        if len(placed) == count:
            break
        f = rng.randrange(len(c2w))
        forward = c2w[f, :3, 2]
        az = math.atan2(forward[0], forward[2]) + rng.uniform(-0.4, 0.4) * fov  # inside the view
        dist = rng.uniform(*cfg.object_distance)
        centre = [cams[f][0] + dist * math.sin(az), rng.uniform(*cfg.object_height),
                  cams[f][2] + dist * math.cos(az)]
        kind, primitive, bound = _room_object(rng, centre, rng.uniform(*cfg.object_size), lo, hi)
        if _fits((kind, centre, bound), placed, cams, lo, hi, cfg.clearance):
            placed.append((kind, centre, bound))
            (spheres if kind == "sphere" else boxes).append(primitive)
    return boxes, spheres


def _room(rng, n, fov, cfg):
    """An RE10K-like walk: a box room, floating objects and pillars, a turning, stepping camera."""
    c2w = _room_path(rng, n, cfg)
    pos = c2w[:, :3, 3]
    lo = [pos[:, 0].min().item() - rng.uniform(*cfg.room_margin), -rng.uniform(*cfg.room_ceiling),
          pos[:, 2].min().item() - rng.uniform(*cfg.room_margin)]
    hi = [pos[:, 0].max().item() + rng.uniform(*cfg.room_margin), rng.uniform(*cfg.room_floor),
          pos[:, 2].max().item() + rng.uniform(*cfg.room_margin)]
    boxes, spheres = _room_objects(rng, c2w, lo, hi, fov, cfg)
    return c2w, lo, hi, boxes, spheres, None


def _turntable_objects(rng, cfg):
    """A central object resting on the floor, with satellites around it -> boxes, spheres, floor."""
    size = rng.uniform(*cfg.object_radius)
    boxes, spheres = [], []
    if rng.random() < 0.5:
        spheres.append(([0.0, 0.0, 0.0], size))
    else:
        boxes.append(([0.0, 0.0, 0.0], [size * rng.uniform(0.7, 1.0) for _ in range(3)],
                      rng.uniform(0, math.pi)))
    floor = boxes[0][1][1] if boxes else size                      # the object rests on it
    for _ in range(rng.randint(*cfg.satellites)):
        r, phi = rng.uniform(0.15, 0.35), rng.uniform(0, 2 * math.pi)
        rho = size + r + rng.uniform(0.0, 0.3)
        c = [rho * math.cos(phi), rng.uniform(-0.5 * size, floor - r), rho * math.sin(phi)]
        if rng.random() < 0.5:
            spheres.append((c, r))
        else:
            boxes.append((c, [r] * 3, rng.uniform(0, math.pi)))
    return boxes, spheres, floor


def _turntable(rng, n, fov, cfg):
    """A DTU-like orbit: cameras on an arc looking at an object with satellites on a floor."""
    boxes, spheres, floor = _turntable_objects(rng, cfg)
    bound = max(math.dist(c, (0, 0, 0)) + r * math.sqrt(3) for c, r, _ in
                [(b[0], max(b[1]), 0) for b in boxes] + [(c, r, 0) for c, r in spheres])
    s = torch.linspace(0, 1, n)                                    # (F,) path parameter
    phase = [rng.uniform(0, 2 * math.pi) for _ in range(2)]
    az = rng.uniform(0, 2 * math.pi) + math.radians(rng.uniform(*cfg.arc_deg)) * s \
        * rng.choice((-1, 1))
    elev = torch.deg2rad(rng.uniform(*cfg.elevation_deg)
                         + cfg.wobble_deg * torch.sin(2 * math.pi * s + phase[0]))
    # the orbit keeps `clearance` from the objects' bounding sphere at its closest (-8%)
    r0 = max(rng.uniform(*cfg.orbit_radius), (bound + cfg.clearance) / 0.92)
    radius = r0 * (1 + 0.08 * torch.sin(2 * math.pi * s + phase[1]))
    eye = radius[:, None] * torch.stack([torch.cos(elev) * torch.sin(az), -torch.sin(elev),
                                         torch.cos(elev) * torch.cos(az)], -1)  # (F, 3)
    half = max(rng.uniform(*cfg.backdrop), r0 * 1.08 + cfg.clearance)
    lo, hi = [-half, -rng.uniform(2.5, 4.0), -half], [half, floor, half]
    centre = torch.zeros(3)
    return look_at(eye, centre), lo, hi, boxes, spheres, centre


def build_spec(seed, kind, n_frames, cfg):
    """The SceneSpec of one procedural scene, fully determined by (seed, kind, n_frames, cfg)."""
    rng = random.Random(seed)
    fov = math.radians(rng.uniform(*(cfg.fov_deg if kind == "room" else cfg.turntable_fov_deg)))
    make = {"room": _room, "turntable": _turntable}[kind]
    c2w, lo, hi, boxes, spheres, centre = make(rng, n_frames, fov, cfg)
    wall = [_random_material(rng, cfg.wall_texture) for _ in range(6)]
    objects = [_random_material(rng, cfg.object_texture) for _ in boxes + spheres]
    mats = _materials(wall + objects)
    mats.frequency = mats.frequency / cfg.scale                    # textures scale with the scene
    light = torch.tensor([rng.uniform(-1, 1), rng.uniform(-1.5, -0.5), rng.uniform(-1, 1)])
    f32 = lambda x, shape: torch.tensor(x, dtype=torch.float32).reshape(shape)
    nb, ns = len(boxes), len(spheres)
    ids = torch.arange(6, 6 + nb + ns)
    c2w[:, :3, 3] *= cfg.scale
    return SceneSpec(
        room_lo=f32(lo, (3,)) * cfg.scale, room_hi=f32(hi, (3,)) * cfg.scale,
        room_materials=torch.arange(6),
        box_centres=f32([b[0] for b in boxes], (nb, 3)) * cfg.scale,
        box_half=f32([b[1] for b in boxes], (nb, 3)) * cfg.scale,
        box_yaw=f32([b[2] for b in boxes], (nb,)), box_materials=ids[:nb],
        sphere_centres=f32([c for c, _ in spheres], (ns, 3)) * cfg.scale,
        sphere_radii=f32([r for _, r in spheres], (ns,)) * cfg.scale, sphere_materials=ids[nb:],
        materials=mats, lattice=torch.rand((NOISE_GRID,) * 3,
                                           generator=torch.Generator().manual_seed(seed)),
        light=F.normalize(light, dim=0), c2w=c2w, fov=fov, kind=kind,
        centre=None if centre is None else centre * cfg.scale)


TEST_SEED_OFFSET = 10 ** 9  # train scene i has seed i < 10^9; test scene i has seed 10^9 + i
VAL_SEED_OFFSET = 2 * 10 ** 9  # validation scene i has seed 2 10^9 + i
SPLIT_OFFSETS = {"train": 0, "test": TEST_SEED_OFFSET, "val": VAL_SEED_OFFSET}


class ProceduralDataset:
    """Procedural scenes, generated on the fly and deterministic per seed.

    split: "train" (10^9 scenes, seeds 0..10^9-1: effectively unbounded), "test" (n_scenes,
    default 30, seeds from 10^9 on: disjoint from training) or "val" (n_scenes, default 30,
    seeds from 2 10^9 on: disjoint from both; what train.py validates on, so that schedules and
    measures are chosen without looking at the test scenes). kind: "room", "turntable" or
    "mixed" (each scene's kind drawn from its seed). n_frames: an int or an inclusive (lo, hi)
    range drawn per scene. scene(i, frames) ray casts only the requested frames.
    """

    def __init__(self, split="train", kind="mixed", image_size=(64, 64), n_frames=(30, 60),
                 n_scenes=None, config=None):
        if split not in SPLIT_OFFSETS:
            raise ValueError(f"split must be 'train', 'test' or 'val', got {split!r}")
        if kind not in ("room", "turntable", "mixed"):
            raise ValueError(f"kind must be 'room', 'turntable' or 'mixed', got {kind!r}")
        self.n_frames = (n_frames, n_frames) if isinstance(n_frames, int) else tuple(n_frames)
        if len(self.n_frames) != 2 or not 2 <= self.n_frames[0] <= self.n_frames[1]:
            raise ValueError(f"n_frames must be an int >= 2 or a range (lo, hi), got {n_frames}")
        self.split, self.kind, self.image_size = split, kind, tuple(image_size)
        self.n_scenes = n_scenes or (TEST_SEED_OFFSET if split == "train" else 30)
        if self.n_scenes > TEST_SEED_OFFSET:
            raise ValueError(f"n_scenes must be <= {TEST_SEED_OFFSET}, got {self.n_scenes}")
        self.config = config or ProceduralConfig()

    def __len__(self):
        return self.n_scenes

    def seed(self, i):
        if not 0 <= i < self.n_scenes:
            raise IndexError(f"scene index {i} out of range 0..{self.n_scenes - 1}")
        return i + SPLIT_OFFSETS[self.split]

    def name(self, i):
        """e.g. "test-000000012"; the scene also depends on kind, n_frames and config."""
        return f"{self.split}-{i:09d}"

    def find(self, name):
        split, _, number = name.partition("-")
        if split != self.split or not number.isdigit() or int(number) >= self.n_scenes:
            raise KeyError(f"scene {name!r} is not in this {self.split} ProceduralDataset")
        return int(number)

    def _layout(self, i):
        """(kind, n_frames) of scene i, from a generator of its own seed."""
        rng = random.Random(f"layout:{self.seed(i)}")
        kind = rng.choice(("room", "turntable"))
        return (kind if self.kind == "mixed" else self.kind), rng.randint(*self.n_frames)

    def spec(self, i):
        """The analytic scene (geometry, textures, camera path): cheap, no rendering."""
        return build_spec(self.seed(i), *self._layout(i), self.config)

    def num_frames(self, i):
        return self._layout(i)[1]

    def scene(self, i, frames=None):
        spec = self.spec(i)
        frames = _check_frames(frames, spec.c2w.shape[0], self.name(i))
        c2w = spec.c2w[frames]                                     # (V, 4, 4)
        K = spec.intrinsics(self.image_size).expand(len(frames), 3, 3)
        images, depth = ray_cast(spec, c2w, K, self.image_size)
        return Scene(images, c2w, K.clone(), depth, self.name(i))


# ----------------------------------------------------------------------------- view sampling

@dataclass
class ViewSampler:
    """Context and target frames of one scene, with NAS3R's frame-gap curriculum (authors' code).

    The outer context frames are `gap` frames apart, gap uniform in [gap_min, gap_max]; both
    bounds ramp linearly from *_start to *_end over ramp_steps (the paper, on 30 fps video:
    min 10 -> 25, max 10 -> 90 over 200k steps; CURRICULA["paper"]). Targets are uniform strictly
    between the outer frames (or between and on them, target_inclusive), extra context frames
    uniform in between; no frame is used twice. The gap is clamped to the scene's length.
    fixed_gap replaces the curriculum, for evaluation.
    """
    n_context: int = 2                 # context views (>= 2); the outer two define the gap
    n_target: int = 1                  # target views
    gap_min_start: int = 4             # lower gap bound at step 0, frames
    gap_min_end: int = 8               # lower gap bound from ramp_steps on
    gap_max_start: int = 6             # upper gap bound at step 0
    gap_max_end: int = 16              # upper gap bound from ramp_steps on
    ramp_steps: int = 10_000           # training steps over which the bounds ramp
    fixed_gap: Optional[int] = None    # evaluation: always this gap (clamped to the scene)
    target_inclusive: bool = False     # targets may also be the outer frames (pixelSplat's choice)

    def __post_init__(self):
        if self.n_context < 2 or self.n_target < 0:
            raise ValueError(f"need n_context >= 2 and n_target >= 0, got {self.n_context}, "
                             f"{self.n_target}")
        if not (1 <= self.gap_min_start <= self.gap_max_start
                and 1 <= self.gap_min_end <= self.gap_max_end):
            raise ValueError(f"gap bounds must satisfy 1 <= min <= max at both ends of the ramp, "
                             f"got {self}")

    def gap_bounds(self, step):
        """(gap_min, gap_max) at a training step: linear ramp, then constant."""
        a = min(max(step / self.ramp_steps, 0.0), 1.0) if self.ramp_steps > 0 else 1.0
        lerp = lambda start, end: round(start + a * (end - start))
        return (lerp(self.gap_min_start, self.gap_min_end),
                lerp(self.gap_max_start, self.gap_max_end))

    def min_gap(self):
        """The least gap that leaves room for every view without using a frame twice."""
        if self.target_inclusive:   # extra context inside, targets anywhere else in [start, end]
            return max(self.n_context - 1, self.n_context - 3 + self.n_target)
        return self.n_context - 1 + self.n_target   # extra context and targets strictly inside

    def sample(self, n_frames, step, rng):
        """-> (context frames sorted, target frames sorted); rng is a random.Random."""
        need = self.min_gap()
        if n_frames - 1 < need:
            raise ValueError(f"a scene of {n_frames} frames is too short for {self.n_context} "
                             f"context + {self.n_target} target views (needs {need + 1})")
        if self.fixed_gap is not None:
            gap = max(min(self.fixed_gap, n_frames - 1), need)
        else:
            lo, hi = self.gap_bounds(step)
            hi = max(min(hi, n_frames - 1), need)
            gap = rng.randint(min(max(lo, need), hi), hi)
        start = rng.randint(0, n_frames - 1 - gap)
        inner = list(range(start + 1, start + gap))
        extra = rng.sample(inner, self.n_context - 2)
        context = sorted([start, start + gap] + extra)
        pool = [f for f in range(start, start + gap + 1) if f not in extra] \
            if self.target_inclusive else [f for f in inner if f not in extra]
        return context, sorted(rng.sample(pool, self.n_target))


CURRICULA = {
    # procedural paths have 30-60 frames of 0.4-1.2 degrees (rooms) or 0.75-3.3 degrees
    # (turntables) each: gaps of 4-6 frames at first, 8-16 at the end, keep the context pair
    # overlapping at 50-75 degree FOV while the baseline grows 4x
    "procedural": ViewSampler(),
    "paper": ViewSampler(gap_min_start=10, gap_min_end=25, gap_max_start=10, gap_max_end=90,
                         ramp_steps=200_000),
}


class TrainStream:
    """One Batch per training step, deterministic given (seed, step, rank, world_size).

    Each step's randomness comes from its own generator seeded by (seed, step, rank,
    world_size), so resuming at step s reproduces the batches exactly and state_dict() only
    carries the skipped count. Under DDP, rank r draws only scenes i with i % world_size == r,
    so ranks never share a scene. A scene that fails to load (a missing or corrupt file, too
    few frames) is skipped, counted in n_skipped and reported in a one-line warning.
    """

    def __init__(self, source, sampler, batch_size, seed, rank=0, world_size=1, flip_prob=0.5,
                 max_skips=100):
        if not 0 <= rank < world_size or len(source) < world_size:
            raise ValueError(f"need 0 <= rank < world_size <= len(source), got rank {rank}, "
                             f"world_size {world_size}, {len(source)} scenes")
        self.source, self.sampler, self.batch_size = source, sampler, batch_size
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.flip_prob = flip_prob      # chance of a left-right mirror per scene (paper: 0.5)
        self.max_skips = max_skips      # failed draws in one step before giving up
        self.n_skipped = 0

    def _draw(self, rng):
        n = (len(self.source) - self.rank + self.world_size - 1) // self.world_size
        return rng.randrange(n) * self.world_size + self.rank

    def _load(self, i, step, rng):
        context, target = self.sampler.sample(self.source.num_frames(i), step, rng)
        scene = self.source.scene(i, context + target)
        return (hflip(scene) if rng.random() < self.flip_prob else scene), context + target

    def next(self, step):
        rng = random.Random(f"{self.seed}:{step}:{self.rank}:{self.world_size}")
        scenes, frames, failures = [], [], 0
        while len(scenes) < self.batch_size:
            i = self._draw(rng)
            try:
                scene, views = self._load(i, step, rng)
            except (ValueError, OSError) as err:   # FileNotFoundError is an OSError
                self.n_skipped += 1
                failures += 1
                warnings.warn(f"skipping scene {i} ({self.n_skipped} skipped so far): {err}")
                if failures >= self.max_skips:
                    raise RuntimeError(f"step {step}: {failures} scene draws failed to load; "
                                       f"last error: {err}") from err
                continue
            scenes.append(scene)
            frames.append(views)
        return make_batch(scenes, self.sampler.n_context, frames)

    def state_dict(self):
        return {"seed": self.seed, "n_skipped": self.n_skipped}

    def load_state_dict(self, state):
        if state["seed"] != self.seed:
            raise ValueError(f"state is for seed {state['seed']}, this stream has {self.seed}")
        self.n_skipped = state["n_skipped"]


# ----------------------------------------------------------------------------- evaluation index

def make_eval_index(dataset, gaps=(5, 10, 15), n_targets=3, seed=0, n_context=2):
    """{scene name: {"context": [i, .., j], "target": [k, ...], "gap": g}} for every scene.

    The same JSON form as the real datasets' evaluation index files, plus a "gap" per entry so
    evaluation can bin by it; scene k gets gaps[k % len(gaps)]. n_context views: the first and
    last frames of the gap and the others uniform between them (the paper's protocol for 5 and 10
    views), no frame used twice (ViewSampler); the gap grows where it leaves too little room.
    Scenes too short get None (null: skipped, as in the real files). Evaluate an entry with
    make_batch([dataset.scene(dataset.find(name), e["context"] + e["target"])], len(e["context"])).
    """
    if len(dataset) > 100_000:
        raise ValueError(f"make_eval_index needs a finite dataset (e.g. split='test'), "
                         f"got {len(dataset)} scenes")
    index = {}
    for k in range(len(dataset)):
        name = dataset.name(k)
        sampler = ViewSampler(n_context, n_targets, fixed_gap=gaps[k % len(gaps)])
        try:
            context, target = sampler.sample(dataset.num_frames(k), 0,
                                             random.Random(f"{seed}:{name}"))
        except ValueError:
            index[name] = None
            continue
        index[name] = {"context": context, "target": target, "gap": context[-1] - context[0]}
    return index


def save_index(index, path):
    Path(path).write_text(json.dumps(index, indent=1))


def load_index(path):
    """Read an evaluation index (ours or pixelSplat's evaluation_index_*.json), checking entries."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: evaluation index not found")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(index, dict):
        raise ValueError(f"{path}: expected a JSON object {{scene: entry}}, "
                         f"got {type(index).__name__}")
    for name, entry in index.items():
        if entry is None:
            continue
        ok = isinstance(entry, dict) and all(
            isinstance(entry.get(key), list) and all(isinstance(f, int) for f in entry[key])
            for key in ("context", "target"))
        if not ok or len(entry["context"]) < 2:
            raise ValueError(f"{path}: entry {name!r} must be null or {{'context': [>= 2 ints], "
                             f"'target': [ints]}}, got {entry}")
    return index


load_eval_index = load_index  # the name pixelSplat users look for


# ----------------------------------------------------------------------------- reading images

def _float_image(array, source):
    """uint8 / uint16 / float array (H, W[, C]) -> float tensor (H, W, C) in [0, 1]."""
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[-1] not in (1, 2, 3, 4):
        raise ValueError(f"{source}: expected a single image (H, W[, 1-4 channels]), "
                         f"got shape {array.shape}")
    if array.dtype == np.uint8:
        return torch.from_numpy(array.astype(np.float32) / 255)
    if array.dtype == np.uint16:
        return torch.from_numpy(array.astype(np.float32) / 65535)
    return torch.from_numpy(array.astype(np.float32)).clamp(0, 1)


def _rgb(image, background):
    """(H, W, C) -> (3, H, W): grey repeated, alpha composited over background (or dropped)."""
    colour, alpha = image[..., :3 if image.shape[-1] >= 3 else 1], None
    if image.shape[-1] in (2, 4):
        alpha = image[..., -1:]
    colour = colour.expand(*colour.shape[:2], 3)
    if alpha is not None and background is not None:
        colour = colour * alpha + torch.tensor(background, dtype=colour.dtype) * (1 - alpha)
    return colour.permute(2, 0, 1).contiguous()


def read_image(path, background=None):
    """An image file -> (3, H, W) float in [0, 1]; RGBA is composited over background (RGB)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    try:
        array = iio.imread(path)
    except Exception as err:  # imageio raises many types; name the file whatever went wrong
        raise ValueError(f"{path}: not a readable image file ({type(err).__name__})") from err
    return _rgb(_float_image(array, path), background)


def decode_jpeg(encoded, source):
    """Encoded image bytes (a uint8 tensor, as in pixelSplat chunks) -> (3, H, W) in [0, 1]."""
    try:
        array = iio.imread(encoded.numpy().tobytes(), extension=".jpg")
    except Exception as err:
        raise ValueError(f"{source}: cannot decode JPEG ({err})") from err
    return _rgb(_float_image(array, source), None)


def _stack_images(images, files):
    sizes = {tuple(im.shape) for im in images}
    if len(sizes) != 1:
        raise ValueError(f"images differ in size {sorted(sizes)} (e.g. {files[0]}); "
                         f"pass image_size to resize them")
    return torch.stack(images)                                     # (V, 3, H, W)


def _fit(scene, image_size):
    return scene if image_size is None else resize_crop(scene, image_size)


# ----------------------------------------------------------------------------- pixelSplat chunks

def _read_chunk(path):
    """A pixelSplat chunk: a list of dicts (key, url, timestamps, cameras, images), checked."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: chunk file not found")
    try:
        chunk = torch.load(path, weights_only=True)                # never executes code
    except Exception as err:
        raise ValueError(f"{path}: cannot read chunk ({err})") from err
    if not isinstance(chunk, list):
        raise ValueError(f"{path}: a chunk must be a list of scene dicts, "
                         f"got {type(chunk).__name__}")
    for k, item in enumerate(chunk):
        if not isinstance(item, dict) or not {"key", "cameras", "images"} <= item.keys():
            raise ValueError(f"{path}: entry {k} must be a dict with key, cameras and images")
        cams = item["cameras"]
        if not isinstance(cams, torch.Tensor) or cams.ndim != 2 or cams.shape[1] != 18:
            got = tuple(cams.shape) if isinstance(cams, torch.Tensor) else type(cams).__name__
            raise ValueError(f"{path}: scene {item['key']!r}: cameras must be (N, 18), got {got}")
        if len(item["images"]) != len(cams):
            raise ValueError(f"{path}: scene {item['key']!r}: {len(item['images'])} images for "
                             f"{len(cams)} cameras")
    return chunk


def chunk_scene(item, frames=None, source=""):
    """One chunk entry -> Scene, decoding only the requested frames' JPEGs.

    cameras (N, 18): fx/W, fy/H, cx/W, cy/H, 0, 0, then the OpenCV world-to-camera 3x4 row by
    row. Normalised intrinsics times the decoded image's W, H give pixels with centres at +0.5.
    """
    key = item["key"]
    frames = _check_frames(frames, len(item["cameras"]), key)
    images = _stack_images([decode_jpeg(item["images"][f], f"{source}: scene {key!r} frame {f}")
                            for f in frames], [source])
    H, W = images.shape[-2:]
    cams = item["cameras"][frames].to(torch.float32)               # (V, 18)
    w2c = torch.eye(4).repeat(len(frames), 1, 1)
    w2c[:, :3] = cams[:, 6:].reshape(-1, 3, 4)
    K = intrinsics(cams[:, 0] * W, cams[:, 1] * H, cams[:, 2] * W, cams[:, 3] * H)
    return Scene(images, invert_rigid(w2c), K, None, key)


def _split_dir(root, split):
    root = Path(root)
    if (root / split).is_dir():
        return root / split
    if root.is_dir() and any(root.glob("*.torch")):
        return root                                                # already a split folder
    raise FileNotFoundError(f"{root}: no {split}/ folder of .torch chunks")


class ChunkDataset:
    """Random access to pixelSplat chunks (RE10K, ACID, DL3DV) through {split}/index.json.

    Chunks are read lazily; the last `cache_size` are kept. Scenes are resized and centre-cropped
    to image_size (H, W) when given.
    """

    def __init__(self, root, split="train", image_size=None, cache_size=2):
        self.folder = _split_dir(root, split)
        index_path = self.folder / "index.json"
        if not index_path.is_file():
            raise FileNotFoundError(f"{index_path}: not found (pixelSplat chunks come with an "
                                    f"index.json mapping scene key -> chunk file)")
        self.files = json.loads(index_path.read_text())
        self.keys = sorted(self.files)
        self._position = {k: i for i, k in enumerate(self.keys)}
        self.image_size, self.cache_size = image_size, cache_size
        self._cache = OrderedDict()

    def __len__(self):
        return len(self.keys)

    def name(self, i):
        return self.keys[i]

    def find(self, name):
        if name not in self._position:
            raise KeyError(f"scene {name!r} is not in {self.folder / 'index.json'}")
        return self._position[name]

    def _item(self, i):
        path = self.folder / self.files[self.keys[i]]
        if path not in self._cache:
            self._cache[path] = {item["key"]: item for item in _read_chunk(path)}
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        self._cache.move_to_end(path)
        if self.keys[i] not in self._cache[path]:
            raise ValueError(f"{path}: scene {self.keys[i]!r} listed in index.json is missing")
        return self._cache[path][self.keys[i]], path

    def num_frames(self, i):
        return len(self._item(i)[0]["cameras"])

    def scene(self, i, frames=None):
        item, path = self._item(i)
        return _fit(chunk_scene(item, frames, str(path)), self.image_size)


def load_chunks(root, split="train", image_size=None):
    """Every scene of a chunk folder ({root}/{split}/*.torch), all frames, in file order."""
    for path in sorted(_split_dir(root, split).glob("*.torch")):
        for item in _read_chunk(path):
            yield _fit(chunk_scene(item, None, str(path)), image_size)


# ----------------------------------------------------------------------------- NeRF-style formats

def _read_json(path, what):
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found (expected {what})")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err


def _gl_c2w(matrix, source):
    """A 4x4 (or 3x4) OpenGL camera-to-world matrix -> OpenCV c2w (4, 4)."""
    m = torch.tensor(matrix, dtype=torch.float32)
    if m.shape not in ((4, 4), (3, 4)):
        raise ValueError(f"{source}: transform_matrix must be 4x4 or 3x4, got {tuple(m.shape)}")
    c2w = torch.eye(4)
    c2w[:3] = m[:3]
    return c2w @ GL_TO_CV


def _image_path(root, file_path):
    path = root / file_path
    if path.suffix.lower() not in IMAGE_SUFFIXES and not path.is_file():
        path = path.with_name(path.name + ".png")                  # Blender files omit ".png"
    return path


def _frame_list(meta, path):
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not frames:
        raise ValueError(f"{path}: no 'frames' list")
    return frames


def load_blender(path, split="train", background=(1.0, 1.0, 1.0), image_size=None):
    """NeRF synthetic / Blender: {path}/transforms_{split}.json (Mildenhall et al. 2020).

    fx = fy = W / (2 tan(camera_angle_x / 2)), principal point at the image centre. c2w is
    OpenGL (x right, y up, z back): negating the camera's y and z axes gives OpenCV. RGBA images
    are composited over `background` (RGB in [0, 1]; NeRF uses white).
    """
    root = Path(path)
    file = root / f"transforms_{split}.json"
    meta = _read_json(file, f"a NeRF/Blender transforms_{split}.json")
    if "camera_angle_x" not in meta:
        raise ValueError(f"{file}: missing 'camera_angle_x'")
    frames = _frame_list(meta, file)
    files = [_image_path(root, f["file_path"]) for f in frames]
    images = _stack_images([read_image(f, background) for f in files], files)
    H, W = images.shape[-2:]
    c2w = torch.stack([_gl_c2w(f["transform_matrix"], f"{file}: frame {k}")
                       for k, f in enumerate(frames)])
    fx = focal_from_fov(torch.tensor(float(meta["camera_angle_x"])), W)
    K = intrinsics(fx, fx, torch.tensor(W / 2), torch.tensor(H / 2)).expand(len(files), 3, 3)
    return _fit(Scene(images, c2w, K.clone(), None, f"{root.name}_{split}"), image_size)


def _ngp_intrinsics(meta, frame, H, W, source):
    """K for one frame: per-frame keys override the file's; rescaled if the image was resized."""
    get = lambda key: frame.get(key, meta.get(key))
    w, h = float(get("w") or W), float(get("h") or H)
    if get("fl_x") is not None:
        fx = float(get("fl_x"))
    elif get("camera_angle_x") is not None:
        fx = w / (2 * math.tan(float(get("camera_angle_x")) / 2))
    else:
        raise ValueError(f"{source}: needs 'fl_x' or 'camera_angle_x'")
    fy = float(get("fl_y") or fx)
    cx, cy = float(get("cx") or w / 2), float(get("cy") or h / 2)
    sx, sy = W / w, H / h
    return torch.tensor([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1]])


def load_ngp(path, image_size=None):
    """instant-ngp / nerfstudio transforms.json (Mueller et al. 2022).

    Intrinsics fl_x, fl_y, cx, cy in pixels for an image of w x h (optional; per-frame values
    override); images of another size rescale them. c2w is OpenGL, converted as in load_blender.
    instant-ngp's own internal re-axing (nerf_matrix_to_ngp) is a loader detail, not part of the
    file. Distortion coefficients (k1, k2, p1, p2) are ignored.
    """
    path = Path(path)
    file = path if path.suffix == ".json" else path / "transforms.json"
    meta = _read_json(file, "an instant-ngp transforms.json")
    frames = _frame_list(meta, file)
    files = [_image_path(file.parent, f["file_path"]) for f in frames]
    images = _stack_images([read_image(f, (1.0, 1.0, 1.0)) for f in files], files)
    H, W = images.shape[-2:]
    K = torch.stack([_ngp_intrinsics(meta, f, H, W, f"{file}: frame {k}")
                     for k, f in enumerate(frames)])
    c2w = torch.stack([_gl_c2w(f["transform_matrix"], f"{file}: frame {k}")
                       for k, f in enumerate(frames)])
    return _fit(Scene(images, c2w, K, None, file.parent.name), image_size)


def image_files(folder):
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def llff_folder(root, factor, image_size, full_h, full_w):
    """The LLFF image folder to read: images_{factor} when a factor is given; else images/ where
    it exists; else, of the downsampled copies images_N/ there, the smallest that still covers
    image_size (the full-resolution h, w of poses_bounds.npy divided by N), or the largest copy."""
    if factor is not None:
        folder = root / f"images_{factor}"
        if not folder.is_dir():
            raise FileNotFoundError(f"--llff-factor {factor}: {folder} not found")
        return folder
    if (root / "images").is_dir():
        return root / "images"
    copies = sorted((int(p.name[7:]), p) for p in root.glob("images_*")
                    if p.is_dir() and p.name[7:].isdigit())
    if not copies:
        raise FileNotFoundError(f"{root}: no images/ or images_N/ folder beside poses_bounds.npy")
    need_h, need_w = image_size or (full_h, full_w)
    covering = [p for n, p in copies if full_h / n >= need_h and full_w / n >= need_w]
    return covering[-1] if covering else copies[0][1]


def load_llff(path, factor=None, image_size=None):
    """LLFF forward-facing captures: poses_bounds.npy with images/ or images_N/ (llff_folder).

    poses_bounds.npy is (N, 17): a 3x5 matrix per image, row-major, [R | t | hwf], then near and
    far bounds (unused here). R's columns are the camera's [down, right, back] axes in the world;
    OpenCV's (right, down, forward) are therefore (column 1, column 0, -column 2). hwf is height,
    width and focal of the full-resolution images: the focal is rescaled to the images actually
    loaded, and the principal point is the image centre.
    """
    root = Path(path)
    file = root / "poses_bounds.npy"
    if not file.is_file():
        raise FileNotFoundError(f"{file}: not found (expected an LLFF poses_bounds.npy)")
    arr = np.load(file)
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise ValueError(f"{file}: expected shape (N, 17), got {arr.shape}")
    folder = llff_folder(root, factor, image_size, arr[0, 4], arr[0, 9])
    files = image_files(folder)
    if len(files) != len(arr):
        raise ValueError(f"{folder}: {len(files)} images for {len(arr)} poses in {file}")
    images = _stack_images([read_image(f) for f in files], files)
    H, W = images.shape[-2:]
    poses = torch.from_numpy(arr[:, :15]).to(torch.float32).reshape(-1, 3, 5)  # (N, 3, 5)
    h, w, f = poses[:, 0, 4], poses[:, 1, 4], poses[:, 2, 4]
    R = torch.stack([poses[:, :, 1], poses[:, :, 0], -poses[:, :, 2]], -1)  # (N, 3, 3) columns
    K = intrinsics(f * W / w, f * H / h, torch.full_like(f, W / 2), torch.full_like(f, H / 2))
    return _fit(Scene(images, _pose(R, poses[:, :, 3]), K, None, root.name), image_size)


def load_image_folder(path, image_size=None):
    """A plain folder of photos, no cameras (c2w = K = None): what inference starts from."""
    folder = Path(path)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: image folder not found")
    files = image_files(folder)
    if not files:
        raise ValueError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    images = [read_image(f, (1.0, 1.0, 1.0)) for f in files]
    if image_size is not None:
        images = [resize_crop(Scene(im[None], None, None), image_size).images[0] for im in images]
    return Scene(_stack_images(images, files), None, None, None, folder.name)


def load_scenes(path, split="train", image_size=None, background=(1.0, 1.0, 1.0), factor=None):
    """Detect a folder's format and iterate over its Scenes.

    Checked in order: pixelSplat chunks ({split}/*.torch or *.torch), NeRF/Blender
    (transforms_{split}.json), instant-ngp (transforms.json), LLFF (poses_bounds.npy), a plain
    folder of images. A path to a transforms*.json or poses_bounds.npy file also works.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: not found")
    if path.is_file():
        if path.name == "poses_bounds.npy":
            return iter([load_llff(path.parent, factor, image_size)])
        if path.name.startswith("transforms_") and path.suffix == ".json":
            return iter([load_blender(path.parent, path.stem[len("transforms_"):], background,
                                      image_size)])
        if path.suffix == ".json":
            return iter([load_ngp(path, image_size)])
        raise ValueError(f"{path}: unknown dataset file (expected transforms*.json or "
                         f"poses_bounds.npy, or a folder)")
    if (path / split).is_dir() and any((path / split).glob("*.torch")) or any(path.glob("*.torch")):
        return load_chunks(path, split, image_size)
    if (path / f"transforms_{split}.json").is_file():
        return iter([load_blender(path, split, background, image_size)])
    if (path / "transforms.json").is_file():
        return iter([load_ngp(path, image_size)])
    if (path / "poses_bounds.npy").is_file():
        return iter([load_llff(path, factor, image_size)])
    if image_files(path):
        return iter([load_image_folder(path, image_size)])
    raise ValueError(f"{path}: unknown dataset format; expected pixelSplat chunks "
                     f"({split}/*.torch), transforms_{split}.json, transforms.json, "
                     f"poses_bounds.npy or image files")
