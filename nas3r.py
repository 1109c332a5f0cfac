"""nas3r.py: the NAS3R model (Huang, Luo, Mao, Mikolajczyk, "From None to All: Self-Supervised 3D
Reconstruction via Novel View Synthesis", CVPR 2026).

One feed-forward pass maps V unposed, uncalibrated images of a scene to every view's camera and to
the context views' depth maps and pixel-aligned 3D Gaussians. Views are ordered
[context..., target...]; only the context views get Gaussians, the targets only a camera, and no
context output may depend on a target image (the targets are what the photometric loss renders).

    images (B, V, 3, H, W) in [0, 1]
      -> ImageNet normalisation, patchify, ViT shared by all views          Encoder
      -> masked multi-view decoder: context tokens never attend to target   AlternatingDecoder
         tokens                                                             or CrossDecoder
      -> camera head: each view's world-to-camera pose and field of view;   CameraTrunkHead
         poses relative to view 0 (c2w exactly I), one focal per scene      or CameraMLPHead
         (eval mode, pose_refine_steps: bundle-adjusted against view 0)     refine_poses
      -> DPT depth head on the context views:                               DPTHead
         depth = near + (far - near) sigmoid(x)
         (or, with depth_sweep, a soft-argmax over a plane sweep)            plane_sweep_cost
      -> lift every pixel along its ray with the predicted camera:          lift_depth
         the Gaussian centres
      -> DPT Gaussian head (+ a conv branch on the raw image): opacity,     DPTHead,
         scale, rotation, spherical-harmonic colour                         gaussian_parameters
    -> NAS3ROutput, ready for render.rasterize

Two backbones, as in the paper:
- "vggt" (default): VGGT (Wang et al. 2025). DINOv2-style encoder with register tokens (Oquab et al.
  2024; Darcet et al. 2024); per view the tokens [camera, registers, patches], with one learned
  camera/register slot for view 0 and one shared by all other views, so the model knows the
  reference view; a decoder alternating frame attention (one view) and global attention (all views).
- "croco": CroCo / DUSt3R / MASt3R (Weinzaepfel et al. 2022; Wang et al. 2024; Leroy et al. 2024),
  NAS3R-M in the paper. Two decoder stacks (view 0 and the others) of self-attention plus
  cross-attention to the other views, separate heads per stack, an MLP camera head on pooled tokens.

Positions: 2D rotary embeddings (RoPE, Su et al. 2021, in 2D as in CroCo v2 and VGGT, frequency 100)
in every attention over image tokens, so any image size divisible by the patch size works.
Heads: DPT (Ranftl et al. 2021); 6D rotations (Zhou et al. 2019); Gaussians as in 3DGS (Kerbl et
al. 2023) and pixel-aligned feed-forward splatting (pixelSplat, Charatan et al. 2024).

Choices this file makes (each explained where it is made): one field of view per scene, measured
across the image's larger side (focal = max(H, W) at init); Gaussian scales relative to the pixel
footprint by default (gaussian_parameters); RoPE instead of DINOv2's position table in the encoder;
a single context view in the CroCo decoder cross-attends to itself (cross_view_mask); the mask
is applied in every cross-view attention, the camera head's included, so the invariance is exact.

Measures for the tiny scale, off in the paper's presets: correlation_radius > 0 adds a
parameter-free cost volume of each view against view 0 (correlation_features) to the patch tokens
and, summarised per image quarter (correlation_summary), to the camera head's input; the tiny
preset uses it because without it the tiny camera tokens learnt no pose at all in our runs (README).
correlation_symmetric compares view 0 with view 1 instead of itself, so view 0's tokens see
parallax too. context_baseline > 0 fixes the scene's free scale by the context cameras' mean
distance from view 0 (normalise_baseline): without it the tiny model's translations stayed short
and its depth sat on the sigmoid's near bound. depth_sweep > 0 replaces the sigmoid depth by a
soft-argmax over inverse-depth planes of a plane-sweep cost volume between the context views,
warped with the predicted cameras (plane_sweep_cost, sweep_depth), to which the depth head adds
per-plane logits: depth then comes from matching, as in MVS networks, and the matching's gradient
reaches the cameras. pose_refine_steps > 0 refines the predicted cameras in eval mode by
photometric bundle adjustment against view 0 (refine_poses): normalised gradient descent on the
plane sweep's matching score (match_cost); the tiny preset takes 40 steps, since its camera head
alone did not beat the pose prior on new rooms (README), and, since a descent stays in the basin
it starts in, starts them also from the 16 best of 408 planar motions of each view (yaw x
heading, pose_refine_grid, planar_grid), scored before the descent, and judges the candidates at
the end at full resolution in colour, its matching cost aggregated semi-globally
(pose_refine_judge, judge_terms, sgm_aggregate); pose_refine_starts
restarts them from the axis directions of the translation instead (start_directions).
depth_stereo replaces the context depth in eval mode by two-view semi-global stereo with those
cameras, left-right checked, where the views agree, and the head's depth rescaled elsewhere
(stereo_depth): the tiny head's depth is one average room for every scene. translation_scale
multiplies the translations.

Size, from count_params / count_gmacs (2 views, meta device): "vggt" 1221.9 M parameters and
613.4 GMac (paper: 1223.2 M, 607.65 GMac); "mast3r" 607.7 M and 394.0 GMac (613.47 M, 404.52).

Conventions (shape letters, OpenCV cameras, c2w/w2c, K in pixels with pixel centres at +0.5, wxyz
quaternions, z-depth) are written once, in render.py's docstring.
"""
import contextlib
import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint
from torch.utils.flop_counter import FlopCounterMode

import render
from render import focal_from_fov, invert_rigid, quat_to_rotmat

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SH_C0 = 0.28209479177387814  # Y_0^0 = 1 / (2 sqrt(pi)); render.py's colour is SH_C0 * dc + 0.5
SWEEP_TEMPERATURE = 0.02  # softmax temperature over a plane sweep's costs (sweep_depth, match_cost)
# pose_refine_starts -> which points of the cube grid {-1, 0, 1}^3 (by their number of non-zero
# entries) refine_poses restarts the translations from: the axes, and the diagonals, all of them
START_NONZERO = {0: (), 6: (1,), 14: (1, 3), 26: (1, 2, 3)}
START_COUNTS = tuple(START_NONZERO)
# pose_refine_grid -> the planar motions refine_poses scores before its descent (planar_grid): yaw
# offsets in +-24 deg (17, every 3 deg: over a 15-frame gap the procedural walks turn by up to
# 18 deg, data.ProceduralConfig.yaw_rate, plus a 4 deg wobble) times 24 headings of the
# translation (every 15 deg)
GRID_YAW_DEG, GRID_YAWS, GRID_HEADINGS = 24.0, 17, 24
GRID_SIZE = GRID_YAWS * GRID_HEADINGS
# pose_refine_judge -> how refine_poses re-judges its candidates at the end (judge_terms): full
# resolution, each colour channel locally normalised on its own and their products averaged, a
# 5 x 5 window, 32 planes, and the matching cost aggregated along 4 scanlines with penalties P1
# for a step of one plane and P2 for a larger jump (sgm_aggregate; chosen on 100 validation pairs
# and two models among windows 3-9, 16-64 planes, penalties, colour and scores, then checked on two
# more: README)
JUDGE_WINDOW, JUDGE_PLANES = 5, 32
JUDGE_P1, JUDGE_P2 = 0.03, 0.3
# depth_stereo -> stereo_depth: the context pair's plane sweep with the (refined) cameras at full
# resolution in colour, 48 planes, 5 x 5 window, aggregated semi-globally with heavier penalties
# than the judge's (a depth map, not a score); a pixel keeps its stereo depth where its partner
# view agrees within one plane step of inverse depth, and a scene keeps any only where more than
# half of its pixels agree (chosen on 30 validation rooms and two models: README)
STEREO_PLANES, STEREO_WINDOW, STEREO_P1, STEREO_P2 = 48, 5, 0.4, 2.0
STEREO_TOLERANCE, STEREO_MIN_AGREEMENT = 1.0, 0.5
IDENTITY_FOV = 2 * math.atan(0.5)  # about 53.13 deg: focal = image size (NAS3R's camera init)


# ----------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class NAS3RConfig:
    """Everything that defines a NAS3R model. Defaults: the "tiny" preset's sizes, with the
    paper's depth range [1, 100] and none of the tiny scale's measures (PRESETS["tiny"])."""
    # backbone
    arch: str = "vggt"               # "vggt" (frame/global decoder) or "croco" (2 cross stacks)
    image_size: tuple = (64, 64)     # (H, W) the preset is sized for; any multiple of the patch
    patch_size: int = 8              # patch side in pixels (VGGT 14, CroCo 16)
    enc_dim: int = 128               # encoder width
    enc_depth: int = 2               # encoder blocks
    enc_heads: int = 4               # encoder attention heads
    enc_registers: int = 0           # encoder register tokens (DINOv2-reg: 4)
    enc_layerscale: Optional[float] = None  # encoder LayerScale init; None: no LayerScale
    dec_dim: int = 128               # decoder width
    dec_depth: int = 2               # vggt: frame+global block pairs; croco: blocks per stack
    dec_heads: int = 4               # decoder attention heads
    n_registers: int = 2             # vggt: register tokens per view in the decoder
    dec_layerscale: Optional[float] = 0.01  # decoder LayerScale init (VGGT 0.01, CroCo None)
    qk_norm: bool = True             # LayerNorm on each head's queries and keys in the decoder
    #                                  (VGGT True, CroCo False)
    mlp_ratio: float = 4.0           # MLP hidden width / block width
    rope_freq: float = 100.0         # RoPE base frequency
    # camera head
    camera_depth: int = 1            # vggt: attention blocks of the camera trunk (VGGT 4)
    camera_heads: int = 4            # vggt: heads of the camera trunk
    camera_iterations: int = 1       # vggt: refinement iterations (NAS3R 1, VGGT 4)
    # DPT heads
    dpt_hooks: tuple = (0, 0, 1, 1)  # decoder depths the DPT heads read (croco: 0 = encoder)
    dpt_layer_dims: tuple = (16, 32, 64, 64)  # channels of the 4 reassembled maps
    dpt_features: int = 16           # channels of the fusion stages (VGGT and CroCo 256)
    dpt_hidden: int = 8              # channels of the last 3x3 conv (VGGT 32, CroCo 128)
    gs_merge_full_width: bool = False  # Gaussian head: upsample before its first conv and add
    #                                    the image branch there, at dpt_features (CroCo); False:
    #                                    after the first conv, at dpt_features / 2 (VGGT)
    # NAS3R outputs and the switches the ablations need
    near: float = 1.0                # smallest depth of the sigmoid activation (scene units)
    far: float = 100.0               # largest depth of the sigmoid activation
    depth_activation: str = "sigmoid"  # "sigmoid": near + (far - near) sigmoid(x); "exp": exp(x)
    centres: str = "depth"           # "depth": lift depth along rays; "points": regress 3D points
    point_head: bool = False         # also build the point-map head with centres="depth", where
    #                                  nothing reads it (see PRESETS["vggt"])
    scale_activation: str = "relative"  # "relative" to the pixel footprint or "absolute" (world)
    splat_scale: float = 1.0         # "relative": a Gaussian's scale at a zero head output, in
    #                                  pixel footprints (depth / focal); smaller splats blend
    #                                  fewer neighbours, so a depth edge costs less (README:
    #                                  at 0.3 in training, depth was no better)
    sh_degree: int = 0               # spherical-harmonic degree of the colours, 0..4
    pixel_colour: bool = True        # add the input pixel's colour to the predicted SH DC term
    mask_attention: bool = True      # False: targets leak into the context outputs (ablation)
    known_intrinsics: bool = False   # NAS3R-I: given intrinsics enter the decoder as a token
    translation_scale: float = 1.0   # multiplies the camera head's translations, so that the
    #                                  zero-initialised ones reach the depth range's scale sooner
    #                                  (tried at the tiny scale: 5 did not stop depth collapsing
    #                                  onto the near bound; README); 1: the paper
    context_baseline: float = 0.0    # > 0: rescale every camera centre so that the context views'
    #                                  mean distance from view 0 is this (normalise_baseline): the
    #                                  scene's free scale is fixed, so translations cannot shrink
    #                                  with depth onto its bound; 0: off (the paper)
    correlation_radius: int = 0      # > 0: a parameter-free cost volume against view 0 (shifts
    #                                  up to this many pixels) enters the patch tokens and, pooled
    #                                  over 2 x 2 image quarters, the camera head: a measure for
    #                                  the tiny scale (correlation_features); 0: off (the paper)
    correlation_symmetric: bool = False  # with correlation_radius: view 0's cost volume is taken
    #                                  against view 1 (when it is a context view) instead of
    #                                  itself, so view 0's depth tokens see parallax as well
    pose_refine_steps: int = 0       # > 0: in eval mode (model.eval()), refine the predicted
    #                                  cameras by this many steps of photometric bundle
    #                                  adjustment against view 0 (refine_poses); training renders
    #                                  with the head's cameras (README); 0: off (the paper)
    pose_refine_starts: int = 0      # with pose_refine_steps > 0: restart the refinement's first
    #                                  (1/4-resolution) half from this many more translation
    #                                  directions (6, 14 or 26, start_directions) and go on from
    #                                  the best starts; 0: the head's cameras only
    pose_refine_survivors: int = 2   # with pose_refine_starts or _grid: how many of the starts
    #                                  (the best at the switch) each view group takes through the
    #                                  1/2-resolution half; the best result of those is kept
    pose_refine_judge: bool = False  # with pose_refine_steps > 0: choose each group's result
    #                                  among its candidates (the head's cameras, the best iterate,
    #                                  every survivor's last) by judge_terms (full resolution,
    #                                  colour, semi-global aggregation) instead of the descent's
    #                                  own 1/2-resolution score
    pose_refine_grid: int = 0        # with pose_refine_steps > 0: also start from this many of
    #                                  the best planar motions of each view (yaw x heading,
    #                                  planar_grid), scored at 1/4 resolution before the descent;
    #                                  0: none
    depth_sweep: int = 0             # > 0: depth from a plane sweep of this many inverse-depth
    #                                  planes in [near, far] between the context views, warped
    #                                  with the predicted cameras (plane_sweep_cost): depth =
    #                                  sum_k softmax_k(cost_k / T + x_k) d_k, x the depth head's
    #                                  D logits; replaces the sigmoid; 0: off (the paper)
    depth_stereo: bool = False       # in eval mode, with >= 2 context views: replace the head's
    #                                  depth by two-view stereo with the (refined) cameras where
    #                                  the views agree, the head's depth rescaled elsewhere
    #                                  (stereo_depth); the Gaussians are lifted from it
    # compute
    grad_checkpoint: bool = False    # recompute transformer blocks in backward (saves memory)
    bf16: bool = False               # bf16 autocast in encoder and decoder; heads stay fp32

    def __post_init__(self):
        for name in ("image_size", "dpt_hooks", "dpt_layer_dims"):  # JSON gives lists back
            object.__setattr__(self, name, tuple(getattr(self, name)))
        choices = {"arch": ("vggt", "croco"), "depth_activation": ("sigmoid", "exp"),
                   "centres": ("depth", "points"), "scale_activation": ("relative", "absolute")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: expected one of {allowed}, got {getattr(self, name)!r}")
        if not 0 <= self.sh_degree <= 4:
            raise ValueError(f"sh_degree: expected 0..4, got {self.sh_degree}")
        if not 0 < self.near < self.far:
            raise ValueError(f"near, far: expected 0 < near < far, got {self.near}, {self.far}")
        for dim, heads, name in ((self.enc_dim, self.enc_heads, "enc"),
                                 (self.dec_dim, self.dec_heads, "dec")):
            if dim % heads or (dim // heads) % 4:  # 2D RoPE splits each head in 2 x 2 halves
                raise ValueError(f"{name}_dim / {name}_heads: expected a multiple of 4, "
                                 f"got {dim} / {heads}")
        if (2 * self.dec_dim) % self.camera_heads:
            raise ValueError(f"camera_heads: expected a divisor of 2 dec_dim = {2 * self.dec_dim},"
                             f" got {self.camera_heads}")
        top = self.dec_depth if self.arch == "croco" else self.dec_depth - 1
        if len(self.dpt_hooks) != 4 or not all(0 <= h <= top for h in self.dpt_hooks):
            raise ValueError(f"dpt_hooks: expected 4 depths in 0..{top}, got {self.dpt_hooks}")
        if self.camera_iterations < 1:
            raise ValueError(f"camera_iterations: expected >= 1, got {self.camera_iterations}")
        if not self.translation_scale > 0:
            raise ValueError(f"translation_scale: expected > 0, got {self.translation_scale}")
        if self.context_baseline < 0:
            raise ValueError(f"context_baseline: expected >= 0, got {self.context_baseline}")
        if self.correlation_radius < 0:
            raise ValueError(f"correlation_radius: expected >= 0, got {self.correlation_radius}")
        if not self.splat_scale > 0:
            raise ValueError(f"splat_scale: expected > 0, got {self.splat_scale}")
        if self.pose_refine_steps < 0:
            raise ValueError(f"pose_refine_steps: expected >= 0, got {self.pose_refine_steps}")
        if self.pose_refine_starts not in START_COUNTS:
            raise ValueError(f"pose_refine_starts: expected one of {START_COUNTS}, "
                             f"got {self.pose_refine_starts}")
        if self.pose_refine_survivors < 1:
            raise ValueError(f"pose_refine_survivors: expected >= 1, "
                             f"got {self.pose_refine_survivors}")
        if not 0 <= self.pose_refine_grid <= GRID_SIZE:
            raise ValueError(f"pose_refine_grid: expected 0..{GRID_SIZE} (the grid's size), "
                             f"got {self.pose_refine_grid}")
        if not isinstance(self.pose_refine_judge, bool):
            raise ValueError(f"pose_refine_judge: expected true or false, "
                             f"got {self.pose_refine_judge!r}")
        if not isinstance(self.depth_stereo, bool):
            raise ValueError(f"depth_stereo: expected true or false, got {self.depth_stereo!r}")
        if self.depth_stereo and self.centres != "depth":
            raise ValueError(f"depth_stereo: needs centres='depth' (a depth map to replace), "
                             f"got centres={self.centres!r}")
        if self.depth_sweep < 0 or self.depth_sweep == 1:
            raise ValueError(f"depth_sweep: expected 0 (off) or >= 2 planes, "
                             f"got {self.depth_sweep}")
        if self.depth_sweep and self.centres != "depth":
            raise ValueError(f"depth_sweep: needs centres='depth' (it sweeps depths along the "
                             f"rays), got centres={self.centres!r}")
        if len(self.dpt_layer_dims) != 4:
            raise ValueError(f"dpt_layer_dims: expected 4 values, got {self.dpt_layer_dims}")


# The paper's two full-scale variants beside two CPU/GPU-sized ones. "vggt" and "mast3r" reproduce
# the paper's Tab. "Inference efficiency" (1223.2 M / 607.65 GMac and 613.47 M / 404.52 GMac for
# 2 views); count_params and count_gmacs below measure them.
PRESETS = {
    # trains on a 2-core CPU at 64 x 64: 64 tokens per view, 6 transformer blocks of 128 (as the
    # FINDINGS.md prototype), DPT heads of 16 features, 2.5 M parameters. SH degree 0: two or
    # three 64 px views cannot pin down view-dependent colour, it would only be one more escape.
    # Depth in [0.5, 10] (the prototype's): the procedural scenes are a few units across, and
    # starting at their scale spares the camera head growing its translations 10x from zero.
    # Measures beyond the paper: the cost volume of correlation_features (radius 8 px, view 0
    # against view 1): at this scale the camera tokens alone learnt no pose in 500 steps even
    # with the true poses as supervision; and a fixed context baseline, without which depth
    # collapsed onto its near bound (README, "What the tiny scale needs"); and, at evaluation,
    # 40 steps of photometric bundle adjustment of the predicted cameras (refine_poses), which the
    # camera head alone did not learn to replace, started also from the 16 best planar motions
    # of each view, every start surviving, the result judged at the end at full resolution in
    # colour with a semi-global aggregation (the head predicts about the identity rotation
    # whatever the turn, a descent stays in the basin it starts in, and the descent's own score
    # often prefers a wrong candidate: README; the 6 axis restarts, pose_refine_starts=6, were
    # the preset before and did worse beside the grid; 2 survivors without the judge were the
    # grid's first preset and did worse on each of four trained models); and, also at
    # evaluation, the context depth from two-view stereo with those cameras where the views agree
    # (depth_stereo: the head's depth is one average room for every scene).
    # --correlation_radius 0 --context_baseline 0 --pose_refine_steps 0 is the plain model.
    "tiny": NAS3RConfig(near=0.5, far=10.0, correlation_radius=8, correlation_symmetric=True,
                        context_baseline=0.5, pose_refine_steps=40, pose_refine_grid=16,
                        pose_refine_survivors=1 + 16, pose_refine_judge=True, depth_stereo=True),
    # a GPU in hours, or a patient CPU, at 128 x 128
    "small": NAS3RConfig(
        image_size=(128, 128), enc_dim=256, enc_depth=4, enc_heads=8, enc_registers=4,
        enc_layerscale=1.0, dec_dim=256, dec_depth=4, dec_heads=8, n_registers=4,
        camera_depth=2, camera_heads=8, dpt_hooks=(0, 1, 2, 3), dpt_layer_dims=(64, 128, 256, 256),
        dpt_features=64, dpt_hidden=32, sh_degree=2),
    # NAS3R (VGGT): DINOv2 ViT-L/14 + 24 frame + 24 global blocks of 1024, camera trunk of 4 blocks
    # at 2048, DPT heads of 256 features. The official code inherits VGGT's point-map head and never
    # calls it; the paper's 1223.2 M parameters count it (its 607.65 GMac do not), hence point_head.
    "vggt": NAS3RConfig(
        image_size=(224, 224), patch_size=14, enc_dim=1024, enc_depth=24, enc_heads=16,
        enc_registers=4, enc_layerscale=1.0, dec_dim=1024, dec_depth=24, dec_heads=16,
        n_registers=4, camera_depth=4, camera_heads=16, dpt_hooks=(4, 11, 17, 23),
        dpt_layer_dims=(256, 512, 1024, 1024), dpt_features=256, dpt_hidden=32,
        point_head=True, sh_degree=4),
    # NAS3R-M (MASt3R): CroCo ViT-L/16 encoder, two ViT-B decoder stacks of 12 x 768
    "mast3r": NAS3RConfig(
        arch="croco", image_size=(256, 256), patch_size=16, enc_dim=1024, enc_depth=24,
        enc_heads=16, dec_dim=768, dec_depth=12, dec_heads=12, n_registers=0, dec_layerscale=None,
        qk_norm=False, dpt_hooks=(0, 6, 9, 12), dpt_layer_dims=(96, 192, 384, 768),
        dpt_features=256, dpt_hidden=128, gs_merge_full_width=True, sh_degree=4),
}


# ----------------------------------------------------------------------------- 2D RoPE

def token_positions(h, w, n_special, device):
    """RoPE (row, col) of one view's tokens: n_special leading tokens at (0, 0), which RoPE leaves
    unrotated, then patch (i, j) at (i + 1, j + 1), row-major (as VGGT). -> (n_special + h w, 2)."""
    rows, cols = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device),
                                indexing="ij")
    patches = torch.stack([rows, cols], dim=-1).flatten(0, 1) + 1  # (h w, 2)
    return torch.cat([patches.new_zeros(n_special, 2), patches])  # (T, 2)


def rope_tables(pos, head_dim, base, dtype):
    """cos and sin tables of 2D RoPE for positions pos (L, 2) -> two (L, head_dim) tensors.

    The first half of a head's channels rotates with the row, the second half with the column;
    within each half channel i pairs with i + half / 2 at frequency base^(-2 i / half).
    """
    half = head_dim // 2
    inv_freq = base ** (-torch.arange(0, half, 2, device=pos.device, dtype=torch.float32) / half)
    angles = pos.float()[:, :, None] * inv_freq  # (L, 2, half / 2)
    angles = torch.cat([angles, angles], dim=-1).flatten(1)  # (L, head_dim)
    return angles.cos().to(dtype), angles.sin().to(dtype)


def rotate_half(x):
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([-x2, x1], dim=-1)


def apply_rope(x, cos, sin):
    """Rotate queries or keys x (..., L, head_dim) by the tables cos, sin (L, head_dim)."""
    x_row, x_col = x.chunk(2, dim=-1)
    return x * cos + torch.cat([rotate_half(x_row), rotate_half(x_col)], dim=-1) * sin


# ----------------------------------------------------------------------------- transformer parts

class SelfAttention(nn.Module):
    """Multi-head self-attention with optional QK-norm (VGGT) and 2D RoPE.

    With n_context set, the first n_context tokens (those of the context views) attend only to
    each other and the others (target tokens) attend to all: the NAS3R attention mask, computed as
    two unmasked attention calls, so no context output can depend on a target token.
    """

    def __init__(self, dim, heads, qk_norm=False):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(dim // heads) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(dim // heads) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, rope=None, n_context=None):
        """x (N, L, D); rope: (cos, sin), each (L, D / heads), or None; n_context: int or None."""
        N, L, D = x.shape
        qkv = self.qkv(x).view(N, L, 3, self.heads, D // self.heads)  # (N, L, 3, heads, d)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (N, heads, L, d)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        if n_context is None or n_context >= L:
            out = F.scaled_dot_product_attention(q, k, v)
        else:
            c = n_context
            out = torch.cat([F.scaled_dot_product_attention(q[:, :, :c], k[:, :, :c], v[:, :, :c]),
                             F.scaled_dot_product_attention(q[:, :, c:], k, v)], dim=2)
        return self.proj(out.transpose(1, 2).reshape(N, L, D))  # (N, L, D)


class CrossAttention(nn.Module):
    """Queries of some views attend to the tokens of the views `allowed` marks (CroCo decoder)."""

    def __init__(self, dim, heads, qk_norm=False):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.proj = (nn.Linear(dim, dim) for _ in range(4))
        self.q_norm = nn.LayerNorm(dim // heads) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(dim // heads) if qk_norm else nn.Identity()

    def forward(self, x, memory, rope, allowed):
        """x (B, Vq, T, D) queries; memory (B, V, T, D); rope (cos, sin) each (T, d);
        allowed (Vq, V) bool, True where query view i may read view j."""
        B, Vq, T, D = x.shape
        V, h, d = memory.shape[1], self.heads, D // self.heads
        q = self.q_norm(self.q(x).view(B * Vq, T, h, d).transpose(1, 2))  # (B Vq, h, T, d)
        k = self.k_norm(self.k(memory).view(B, V * T, h, d).transpose(1, 2))  # (B, h, V T, d)
        rope_kv = tuple(t.repeat(V, 1) for t in rope)  # (V T, d): same grid in every view
        q, k = apply_rope(q, *rope), apply_rope(k, *rope_kv)
        v = self.v(memory).view(B, V * T, h, d).transpose(1, 2)  # (B, h, V T, d)
        k, v = (t[:, None].expand(B, Vq, h, V * T, d).reshape(B * Vq, h, V * T, d) for t in (k, v))
        mask = allowed.repeat_interleave(T, dim=1)  # (Vq, V T)
        mask = mask.expand(B, Vq, V * T).reshape(B * Vq, 1, 1, V * T)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B Vq, h, T, d)
        return self.proj(out.transpose(1, 2).reshape(B, Vq, T, D))


class Mlp(nn.Module):
    def __init__(self, dim, hidden, out=None):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, out or dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel residual gain (CaiT, Touvron et al. 2021); a small init keeps deep stacks near
    the identity at the start of training."""

    def __init__(self, dim, init):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x):
        return x * self.gamma


def layer_scale(dim, init):
    return nn.Identity() if init is None else LayerScale(dim, init)


class Block(nn.Module):
    """Pre-norm transformer block: x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x)))."""

    def __init__(self, dim, heads, mlp_ratio=4.0, qk_norm=False, layerscale=None):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), SelfAttention(dim, heads, qk_norm)
        self.norm2, self.mlp = nn.LayerNorm(dim), Mlp(dim, int(dim * mlp_ratio))
        self.ls1, self.ls2 = layer_scale(dim, layerscale), layer_scale(dim, layerscale)

    def forward(self, x, rope=None, n_context=None):
        """x (N, L, D) -> (N, L, D); rope and n_context as in SelfAttention."""
        x = x + self.ls1(self.attn(self.norm1(x), rope, n_context))
        return x + self.ls2(self.mlp(self.norm2(x)))


class CrossBlock(nn.Module):
    """CroCo decoder block: self-attention in the view, cross-attention to other views, MLP."""

    def __init__(self, dim, heads, mlp_ratio=4.0, qk_norm=False, layerscale=None):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), SelfAttention(dim, heads, qk_norm)
        self.norm2, self.norm_memory = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.cross = CrossAttention(dim, heads, qk_norm)
        self.norm3, self.mlp = nn.LayerNorm(dim), Mlp(dim, int(dim * mlp_ratio))
        self.ls1, self.ls2, self.ls3 = (layer_scale(dim, layerscale) for _ in range(3))

    def forward(self, x, memory, rope, allowed):
        """x (B, Vq, T, D) the views this stack owns; memory (B, V, T, D) all views' tokens;
        rope (cos, sin) each (T, d); allowed (Vq, V) as in CrossAttention."""
        B, Vq, T, D = x.shape
        x = x + self.ls1(self.attn(self.norm1(x).flatten(0, 1), rope).view(B, Vq, T, D))
        x = x + self.ls2(self.cross(self.norm2(x), self.norm_memory(memory), rope, allowed))
        return x + self.ls3(self.mlp(self.norm3(x)))


def run_block(block, use_checkpoint, *args):
    """Call a block; with use_checkpoint its activations are recomputed in backward instead of
    stored (torch.utils.checkpoint), which is what fits the full-scale presets in GPU memory."""
    if use_checkpoint and torch.is_grad_enabled():
        return checkpoint(block, *args, use_reentrant=False)
    return block(*args)


# ----------------------------------------------------------------------------- encoder, decoders

class Encoder(nn.Module):
    """ViT encoder with weights shared across views: patchify, [registers, patches], blocks, norm.

    VGGT's encoder is DINOv2 ViT-L/14 with 4 registers; CroCo's a ViT-L/16. DINOv2 adds a learned
    absolute position table that must be interpolated to other sizes (1.4 M parameters at 518 px);
    here every block uses 2D RoPE instead, as CroCo does, so any multiple of the patch size works.
    """

    def __init__(self, c):
        super().__init__()
        self.c = c
        self.patch_embed = nn.Conv2d(3, c.enc_dim, c.patch_size, stride=c.patch_size)
        self.registers = nn.Parameter(torch.randn(1, c.enc_registers, c.enc_dim) * 1e-6)
        self.blocks = nn.ModuleList(Block(c.enc_dim, c.enc_heads, c.mlp_ratio,
                                          layerscale=c.enc_layerscale) for _ in range(c.enc_depth))
        self.norm = nn.LayerNorm(c.enc_dim)

    def forward(self, images):
        """images (N, 3, H, W), normalised -> patch tokens (N, h w, enc_dim), row-major."""
        x = self.patch_embed(images)  # (N, D, h, w)
        h, w = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2)  # (N, h w, D)
        R = self.c.enc_registers
        registers = self.registers.expand(len(x), -1, -1).to(x.dtype)  # (N, R, D)
        x = torch.cat([registers, x], dim=1)  # (N, R + h w, D)
        pos = token_positions(h, w, R, x.device)
        rope = rope_tables(pos, self.c.enc_dim // self.c.enc_heads, self.c.rope_freq, x.dtype)
        for block in self.blocks:
            x = run_block(block, self.c.grad_checkpoint, x, rope)
        return self.norm(x)[:, R:]


class AlternatingDecoder(nn.Module):
    """VGGT's aggregator: per depth a frame block (tokens of one view) then a global block (tokens
    of all views, masked so context tokens attend only to context tokens).

    Tokens per view: [camera, registers, (intrinsics), patches]. The camera and register tokens
    come from two learned slots, one for view 0 and one shared by the others. The output at depth
    i is the concatenation of that depth's frame and global outputs (2 dec_dim wide), as in VGGT.
    """

    def __init__(self, c):
        super().__init__()
        self.c, D = c, c.dec_dim
        self.embed = nn.Linear(c.enc_dim, D) if c.enc_dim != D else nn.Identity()
        self.camera_token = nn.Parameter(torch.randn(2, 1, D) * 1e-6)  # slot 0: view 0
        self.register_token = nn.Parameter(torch.randn(2, c.n_registers, D) * 1e-6)
        self.intrinsics_embed = nn.Linear(9, D) if c.known_intrinsics else None
        make = lambda: Block(D, c.dec_heads, c.mlp_ratio, c.qk_norm, c.dec_layerscale)
        self.frame_blocks = nn.ModuleList(make() for _ in range(c.dec_depth))
        self.global_blocks = nn.ModuleList(make() for _ in range(c.dec_depth))

    def special_tokens(self, B, V, K_token):
        """[camera, registers, (intrinsics)] of every view -> (B, V, S, D)."""
        slot = torch.ones(V, dtype=torch.long, device=self.camera_token.device)
        slot[0] = 0
        tokens = torch.cat([self.camera_token[slot], self.register_token[slot]], dim=1)  # (V, S, D)
        tokens = tokens.expand(B, -1, -1, -1)  # (B, V, S, D)
        if self.intrinsics_embed is not None:
            tokens = torch.cat([tokens, self.intrinsics_embed(K_token)[:, :, None]], dim=2)
        return tokens

    def forward(self, patches, grid, n_context, K_token=None):
        """patches (B, V, P, enc_dim); grid (h, w) with P = h w; K_token (B, V, 9) or None.
        Returns hooks {depth: (B, V, P, 2 dec_dim)} and camera tokens (B, V, 2 dec_dim)."""
        B, V, P, _ = patches.shape
        x = self.embed(patches)
        x = torch.cat([self.special_tokens(B, V, K_token).to(x.dtype), x], dim=2)  # (B, V, T, D)
        T, D, S = x.shape[2], x.shape[3], x.shape[2] - P
        rope = rope_tables(token_positions(*grid, S, x.device), D // self.c.dec_heads,
                           self.c.rope_freq, x.dtype)
        rope_all = tuple(t.repeat(V, 1) for t in rope)  # (V T, d)
        n_ctx = n_context * T if self.c.mask_attention else None
        keep, hooks, ckpt = set(self.c.dpt_hooks), {}, self.c.grad_checkpoint
        for i, (frame, glob) in enumerate(zip(self.frame_blocks, self.global_blocks)):
            x = run_block(frame, ckpt, x.flatten(0, 1), rope).view(B, V, T, D)
            frame_out = x
            x = run_block(glob, ckpt, x.flatten(1, 2), rope_all, n_ctx).view(B, V, T, D)
            if i in keep or i == self.c.dec_depth - 1:
                hooks[i] = torch.cat([frame_out, x], dim=-1)  # (B, V, T, 2 D)
        camera = hooks[self.c.dec_depth - 1][:, :, 0]  # (B, V, 2 D): the camera token
        return {i: hooks[i][:, :, S:] for i in keep}, camera


def cross_view_mask(V, n_context, masked, device):
    """allowed (V, V): may view i's queries read view j in cross-attention? Every other view,
    except that (masked) a context view reads only context views. A single context view has no
    other view it may read; it then reads itself, so attention stays defined and target-free."""
    i = torch.arange(V, device=device)[:, None]
    j = torch.arange(V, device=device)[None]
    allowed = i != j
    if masked:
        allowed = allowed & ((i >= n_context) | (j < n_context))
    alone = ~allowed.any(dim=1, keepdim=True)  # (V, 1)
    return allowed | (alone & (i == j))


class CrossDecoder(nn.Module):
    """CroCo / DUSt3R decoder extended to V views (NAS3R-M): one stack of CrossBlocks updates view 0
    (the reference view), a second stack the others; each block reads the previous layer's tokens
    of the views cross_view_mask allows. Hook 0 is the encoder output, hook i block i's output."""

    def __init__(self, c):
        super().__init__()
        self.c, D = c, c.dec_dim
        self.embed = nn.Linear(c.enc_dim, D)
        self.intrinsics_embed = nn.Linear(9, D) if c.known_intrinsics else None
        make = lambda: CrossBlock(D, c.dec_heads, c.mlp_ratio, c.qk_norm, c.dec_layerscale)
        self.first = nn.ModuleList(make() for _ in range(c.dec_depth))  # view 0
        self.rest = nn.ModuleList(make() for _ in range(c.dec_depth))  # views 1..
        self.norm = nn.LayerNorm(D)

    def forward(self, patches, grid, n_context, K_token=None):
        """patches (B, V, P, enc_dim); grid (h, w); K_token (B, V, 9) or None.
        Returns hooks {depth: (B, V, P, C)} and pooled camera features (B, V, dec_dim)."""
        B, V, P, _ = patches.shape
        x = self.embed(patches)  # (B, V, P, D)
        if self.intrinsics_embed is not None:
            x = torch.cat([self.intrinsics_embed(K_token)[:, :, None].to(x.dtype), x], dim=2)
        D, S = x.shape[3], x.shape[2] - P  # S special tokens in front of the P patches
        rope = rope_tables(token_positions(*grid, S, x.device), D // self.c.dec_heads,
                           self.c.rope_freq, x.dtype)
        allowed = cross_view_mask(V, n_context, self.c.mask_attention, x.device)  # (V, V)
        keep, hooks, ckpt = set(self.c.dpt_hooks), {0: patches}, self.c.grad_checkpoint
        for i, (first, rest) in enumerate(zip(self.first, self.rest), start=1):
            x_first = run_block(first, ckpt, x[:, :1], x, rope, allowed[:1])
            x_rest = run_block(rest, ckpt, x[:, 1:], x, rope, allowed[1:]) if V > 1 else x[:, 1:]
            x = torch.cat([x_first, x_rest], dim=1)  # (B, V, T, D)
            x = self.norm(x) if i == self.c.dec_depth else x
            if i in keep:
                hooks[i] = x[:, :, S:]  # (B, V, P, D)
        return {i: hooks[i] for i in keep}, x[:, :, S:].mean(dim=2)


# ----------------------------------------------------------------------------- DPT heads

class ResidualConvUnit(nn.Module):
    def __init__(self, features):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """DPT fusion: add the (refined) skip map, refine, upsample 2x (or to `size`), 1x1 conv."""

    def __init__(self, features, has_skip=True):
        super().__init__()
        self.skip_unit = ResidualConvUnit(features) if has_skip else None
        self.unit = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x, skip=None, size=None):
        if skip is not None:
            x = x + self.skip_unit(skip)
        x = self.unit(x)
        x = F.interpolate(x, size=size, scale_factor=None if size else 2, mode="bilinear",
                          align_corners=True)
        return self.out_conv(x)


class DPTHead(nn.Module):
    """Dense prediction transformer head (Ranftl et al. 2021), as VGGT and DUSt3R use it.

    Tokens of 4 depths -> 1x1 conv to layer_dims -> resample to 4x, 2x, 1x, 1/2x the patch grid
    -> 3x3 conv to `features` -> fuse coarse to fine (2x upsampling per stage; 8x the grid at the
    end) -> 3x3 conv to features / 2 -> bilinear to H x W -> 3x3 conv, ReLU, 1x1 conv to the output.
    The Gaussian head adds a branch on the raw image (7x7 conv + ReLU) at full resolution, to keep
    detail that 14 or 16 pixel patches lose (NAS3R; the official code's "input merger"). VGGT's DPT
    also adds a fixed sinusoidal UV embedding to its maps; it has no weights and is left out.
    """

    def __init__(self, in_dims, c, out_channels, image_branch=False, token_norm=False):
        super().__init__()
        d, width = c.dpt_layer_dims, c.dpt_features
        self.norms = nn.ModuleList(nn.LayerNorm(i) if token_norm else nn.Identity()
                                   for i in in_dims)
        self.project = nn.ModuleList(nn.Conv2d(i, o, 1) for i, o in zip(in_dims, d))
        self.resample = nn.ModuleList([nn.ConvTranspose2d(d[0], d[0], 4, stride=4),
                                       nn.ConvTranspose2d(d[1], d[1], 2, stride=2), nn.Identity(),
                                       nn.Conv2d(d[3], d[3], 3, stride=2, padding=1)])
        self.layer_rn = nn.ModuleList(nn.Conv2d(o, width, 3, padding=1, bias=False) for o in d)
        self.fuse = nn.ModuleList(FusionBlock(width, has_skip=k > 0) for k in range(4))
        self.full_width = image_branch and c.gs_merge_full_width
        branch = width if self.full_width else width // 2
        self.image_branch = (nn.Sequential(nn.Conv2d(3, branch, 7, padding=3), nn.ReLU())
                             if image_branch else None)
        self.conv1 = nn.Conv2d(width, width // 2, 3, padding=1)
        self.out = nn.Sequential(nn.Conv2d(width // 2, c.dpt_hidden, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(c.dpt_hidden, out_channels, 1))

    def reassemble(self, hooks, grid):
        """hooks: 4 tensors (B, V, P, C_k) -> 4 maps (B V, features, s h, s w), s = 4, 2, 1, 1/2."""
        maps = []
        for x, norm, project, resample, rn in zip(hooks, self.norms, self.project, self.resample,
                                                  self.layer_rn):
            x = norm(x).flatten(0, 1).transpose(1, 2).unflatten(2, grid)  # (B V, C, h, w)
            maps.append(rn(resample(project(x))))
        return maps

    def forward(self, hooks, grid, images):
        """hooks: 4 tensors (B, V, P, C_k); grid (h, w); images (B, V, 3, H, W) normalised.
        Returns (B, V, out_channels, H, W)."""
        B, V, _, H, W = images.shape
        m1, m2, m3, m4 = self.reassemble(hooks, grid)
        x = self.fuse[0](m4, size=m3.shape[-2:])
        x = self.fuse[1](x, m3, size=m2.shape[-2:])
        x = self.fuse[2](x, m2, size=m1.shape[-2:])
        x = self.fuse[3](x, m1)  # (B V, features, 8 h, 8 w)
        up = lambda t: F.interpolate(t, size=(H, W), mode="bilinear", align_corners=True)
        branch = 0 if self.image_branch is None else self.image_branch(images.flatten(0, 1))
        if self.full_width:  # CroCo's Gaussian head: upsample, add the image features, then conv
            x = self.conv1(up(x) + branch)  # (B V, features / 2, H, W)
        else:
            x = up(self.conv1(x)) + branch  # (B V, features / 2, H, W)
        return self.out(x).unflatten(0, (B, V))  # (B, V, out_channels, H, W)


class TwoStack(nn.Module):
    """CroCo / DUSt3R keep separate weights for the reference view 0 and for the other views:
    `first` runs on view 0 and `rest` on views 1.., then their outputs are joined along V.
    Arguments are tensors (B, V, ...) or lists of them (sliced along V) or passed unchanged."""

    def __init__(self, make):
        super().__init__()
        self.first, self.rest = make(), make()

    def forward(self, *args):
        def views(a, sl):
            if torch.is_tensor(a):
                return a[:, sl]
            return [t[:, sl] for t in a] if isinstance(a, list) else a
        V = next(a for a in args if torch.is_tensor(a)).shape[1]
        outs = [self.first(*[views(a, slice(0, 1)) for a in args])]
        if V > 1:
            outs.append(self.rest(*[views(a, slice(1, None)) for a in args]))
        return torch.cat(outs, dim=1)


# ----------------------------------------------------------------------------- camera heads

def init_output(linear, bias):
    """Zero weights and a given bias: the head outputs `bias` for any input at initialisation,
    which is how NAS3R starts every camera at the identity pose with focal = image size."""
    nn.init.zeros_(linear.weight)
    with torch.no_grad():
        linear.bias.copy_(torch.tensor(bias, dtype=linear.bias.dtype))


class CameraTrunkHead(nn.Module):
    """VGGT camera head: LayerNorm on each view's camera token; adaLN modulation (DiT, Peebles and
    Xie 2023) by an embedding of the previous estimate (a learned empty pose first); a trunk of
    blocks attending across the views' tokens (masked: context views see only context views);
    then an MLP to the pose encoding [t (3), quaternion wxyz (4), fov (1)] of a world-to-camera
    pose. Each iteration adds a correction. VGGT predicts (fov_h, fov_w); this predicts one fov
    since fx = fy (NAS3R). The last layer starts at the identity / iterations, so the sum of the
    iterations is the identity pose with fov = 2 atan(1/2)."""

    n_out = 8

    def __init__(self, c):
        super().__init__()
        dim, self.iterations = 2 * c.dec_dim, c.camera_iterations
        self.token_norm = nn.LayerNorm(dim)
        self.empty_pose = nn.Parameter(torch.zeros(1, 1, self.n_out))
        self.embed_pose = nn.Linear(self.n_out, dim)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.adaln_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        # LayerScale as the decoder's (VGGT: 0.01 in both), so --dec_layerscale none removes it
        # everywhere in the vggt path
        self.trunk = nn.ModuleList(Block(dim, c.camera_heads, c.mlp_ratio,
                                         layerscale=c.dec_layerscale)
                                   for _ in range(c.camera_depth))
        self.trunk_norm = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, c.dec_dim, self.n_out)
        identity = [0, 0, 0, 1, 0, 0, 0, IDENTITY_FOV]  # t = 0, q = (1, 0, 0, 0), fov
        init_output(self.mlp.fc2, [b / self.iterations for b in identity])

    def forward(self, tokens, n_context=None, extra=None):
        """tokens (B, V, 2 dec_dim) camera tokens; n_context: int (masked) or None; extra
        (B, V, 2 dec_dim) or None, added after the token's LayerNorm -> (B, V, 8)."""
        B, V, _ = tokens.shape
        tokens, pose = self.token_norm(tokens), None
        if extra is not None:
            tokens = tokens + extra
        for _ in range(self.iterations):
            previous = self.embed_pose(self.empty_pose if pose is None else pose.detach())
            shift, scale, gate = self.modulation(previous).chunk(3, dim=-1)  # (B or 1, V or 1, dim)
            x = tokens + gate * (self.adaln_norm(tokens) * (1 + scale) + shift)
            for block in self.trunk:
                x = block(x, None, n_context)  # the V camera tokens are the sequence
            delta = self.mlp(self.trunk_norm(x))
            pose = delta if pose is None else pose + delta
        return pose

    @staticmethod
    def decode(encoding):
        """(B, V, 8) -> w2c rotation (B, V, 3, 3), translation (B, V, 3), fov (B, V)."""
        return quat_to_rotmat(encoding[..., 3:7]), encoding[..., :3], encoding[..., 7]


def rotation_from_6d(x):
    """Zhou et al. 2019: Gram-Schmidt on two 3-vectors; R's columns are b1, b2, b1 x b2.
    (..., 6) -> (..., 3, 3)."""
    b1 = F.normalize(x[..., :3], dim=-1)
    a2 = x[..., 3:]
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], dim=-1)


class CameraMLPHead(nn.Module):
    """NAS3R-M camera head (after marepo's pose head): a view's pooled decoder tokens -> MLP
    D -> D/2 -> D/4 -> [6D rotation (6), t (3), fov (1)] of a world-to-camera pose, starting at the
    identity (6D [1, 0, 0, 0, 1, 0]) with fov = 2 atan(1/2). The official code has three output
    layers (rotation, translation, fov); one 10-wide layer has the same weights."""

    n_out = 10

    def __init__(self, c):
        super().__init__()
        D = c.dec_dim
        self.mlp = nn.Sequential(nn.Linear(D, D // 2), nn.ReLU(),
                                 nn.Linear(D // 2, D // 4), nn.ReLU())
        self.out = nn.Linear(D // 4, self.n_out)
        init_output(self.out, [1, 0, 0, 0, 1, 0, 0, 0, 0, IDENTITY_FOV])

    def forward(self, tokens, n_context=None, extra=None):
        """tokens (B, V, D) pooled per view; no cross-view mixing, so n_context is not needed;
        extra (B, V, D) or None is added to them."""
        return self.out(self.mlp(tokens if extra is None else tokens + extra))  # (B, V, 10)

    @staticmethod
    def decode(encoding):
        """(B, V, 10) -> w2c rotation (B, V, 3, 3), translation (B, V, 3), fov (B, V)."""
        return rotation_from_6d(encoding[..., :6]), encoding[..., 6:9], encoding[..., 9]


# ----------------------------------------------------------------------------- geometry

def rigid(R, t):
    """[R | t; 0 0 0 1] from R (..., 3, 3) and t (..., 3) -> (..., 4, 4)."""
    top = torch.cat([R, t[..., None]], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 3] = 1
    return torch.cat([top, bottom], dim=-2)


def relative_c2w(R, t):
    """World-to-camera (R, t) of every view -> c2w relative to view 0, c2w_v <- w2c_0 c2w_v, with
    view 0's set to exactly I. R (B, V, 3, 3), t (B, V, 3) -> (B, V, 4, 4)."""
    w2c = rigid(R, t)  # (B, V, 4, 4)
    relative = w2c[:, :1] @ invert_rigid(w2c[:, 1:])  # (B, V - 1, 4, 4)
    eye = torch.eye(4, dtype=t.dtype, device=t.device).expand(len(t), 1, 4, 4)
    return torch.cat([eye, relative], dim=1)


def normalise_baseline(c2w, n_context, baseline, eps=0.01):
    """Rescale the camera centres of c2w (B, V, 4, 4), relative to view 0, by
    baseline / sqrt(m^2 + eps^2), m the mean distance of context views 1 .. n_context - 1 from view
    0: the photometric loss cannot tell a scene from its scaled copy (depths and translations
    together), and this fixes that scale from the context views alone, so the masked attention's
    invariance to targets still holds. eps keeps the zero-translation start finite: there the
    centres stay at 0 and grow with gain baseline / eps until m passes eps."""
    if n_context < 2:
        raise ValueError(f"context_baseline needs n_context >= 2, got {n_context}")
    centres = c2w[..., :3, 3]  # (B, V, 3); view 0's is 0
    m = centres[:, 1:n_context].norm(dim=-1).mean(1)  # (B,)
    gain = baseline / (m.square() + eps ** 2).sqrt()  # (B,)
    return rigid(c2w[..., :3, :3], centres * gain[:, None, None])


def intrinsics_from_fov(fov, image_size, V):
    """One focal per scene from view 0's fov, measured across the image's larger side:
    fx = fy = max(H, W) / (2 tan(fov / 2)); principal point at the image centre (W / 2, H / 2).
    fov (B,) -> K (B, V, 3, 3). At fov = 2 atan(1/2) the focal equals max(H, W)."""
    H, W = image_size
    f = focal_from_fov(fov.clamp(0.01, math.pi - 0.01), max(H, W))  # keeps tan finite
    K = render.intrinsics(f, f, torch.full_like(f, W / 2), torch.full_like(f, H / 2))  # (B, 3, 3)
    return K[:, None].expand(-1, V, -1, -1)


def normalised_intrinsics(K, image_size):
    """Pixel K (B, V, 3, 3) -> flattened K with the first row / W and the second / H (B, V, 9):
    the input of the NAS3R-I intrinsics token, independent of the image resolution."""
    H, W = image_size
    scale = K.new_tensor([1 / W, 1 / H, 1.0])[:, None]  # (3, 1)
    return (K * scale).flatten(-2)


def lift_depth(depth, K, c2w):
    """Pixel-aligned 3D points: X_cam = depth K^-1 [u + 0.5, v + 0.5, 1]^T, X = c2w X_cam.

    depth (B, V, H, W) z-depth; K (B, V, 3, 3) zero-skew pinhole in pixels; c2w (B, V, 4, 4).
    Returns (B, V, H, W, 3). K^-1 is written out for a zero-skew pinhole, x = (u + 0.5 - cx) / fx,
    so no general matrix inverse is taken (exact in any precision, bf16 included).
    """
    B, V, H, W = depth.shape
    u = torch.arange(W, device=depth.device, dtype=depth.dtype) + 0.5
    v = torch.arange(H, device=depth.device, dtype=depth.dtype) + 0.5
    x = (u - K[..., 0, 2, None]) / K[..., 0, 0, None]  # (B, V, W)
    y = (v - K[..., 1, 2, None]) / K[..., 1, 1, None]  # (B, V, H)
    rays = torch.stack([x[:, :, None, :].expand(B, V, H, W), y[:, :, :, None].expand(B, V, H, W),
                        torch.ones_like(depth)], dim=-1)  # (B, V, H, W, 3)
    points = depth[..., None] * rays
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    return torch.einsum("bvij,bvhwj->bvhwi", R, points) + t[:, :, None, None]  # (B, V, H, W, 3)


def camera_depth(points, c2w):
    """z-depth of world points (B, V, H, W, 3) in each view's camera c2w (B, V, 4, 4): the third
    row of w2c = [R^T | -R^T t] applied to X, i.e. R[:, 2] . (X - t). Returns (B, V, H, W)."""
    axis, t = c2w[..., :3, 2], c2w[..., :3, 3]  # (B, V, 3): optical axis and centre in the world
    return ((points - t[:, :, None, None]) * axis[:, :, None, None]).sum(-1)


# ----------------------------------------------------------------------------- Gaussians

def sh_damping(degree, like):
    """Per-coefficient output gain: 1 for the DC term, 0.1 * 0.25^l for degree l >= 1 (the official
    code), so view-dependent colour starts small. Returns (M, 1), M = (degree + 1)^2."""
    l = torch.arange((degree + 1) ** 2, device=like.device).float().sqrt().floor()
    return torch.where(l == 0, 1.0, 0.1 * 0.25 ** l).to(like.dtype)[:, None]


def gaussian_parameters(raw, depth, K, images, c):
    """Activate the Gaussian head's per-pixel output (NAS3R; 3DGS parameters).

    raw (B, Vc, 8 + 3 M, H, W): [opacity (1), scale (3), rotation (4), SH (3 M)] logits;
    depth (B, Vc, H, W); K (B, Vc, 3, 3); images (B, Vc, 3, H, W) in [0, 1].
    Returns opacities (B, Vc, H, W), scales (..., 3), quats (..., 4), sh (..., M, 3).
    """
    raw = raw.movedim(2, -1)  # (B, Vc, H, W, C)
    opacity, scale, rotation, sh = raw.split([1, 3, 4, raw.shape[-1] - 8], dim=-1)
    if c.scale_activation == "relative":
        # pixelSplat-style: a scale of x pixel footprints, footprint = depth / focal. The scene
        # scale is arbitrary in self-supervision (depth and translations can grow together), and
        # a relative scale follows it, so the same render costs the same at any scene scale; an
        # absolute scale in world units does not. softplus(x + ln(e - 1)) = 1 at x = 0, so the
        # head starts at splat_scale footprints.
        focal = (K[..., 0, 0] + K[..., 1, 1])[:, :, None, None] / 2  # (B, Vc, 1, 1)
        footprint = depth.abs().clamp(min=1e-6) / focal  # (B, Vc, H, W)
        scales = c.splat_scale * footprint[..., None] * F.softplus(scale + math.log(math.e - 1))
    else:  # the official code: 0.001 softplus(x) world units, capped at 0.3
        scales = (0.001 * F.softplus(scale)).clamp(max=0.3)
    sh = sh.unflatten(-1, (-1, 3)) * sh_damping(c.sh_degree, sh)  # (B, Vc, H, W, M, 3)
    if c.pixel_colour:  # start from the pixel's own colour: RGB -> DC, inverse of SH_C0 dc + 0.5
        dc = (images.movedim(2, -1) - 0.5) / SH_C0  # (B, Vc, H, W, 3)
        sh = torch.cat([sh[..., :1, :] + dc[..., None, :], sh[..., 1:, :]], dim=-2)
    return opacity[..., 0].sigmoid(), scales, F.normalize(rotation, dim=-1), sh


# ----------------------------------------------------------------------------- correlation

def correlation_shifts(radius):
    """The (dy, dx) pixel shifts in [-radius, radius] with step max(1, radius // 4), row-major:
    a 9 x 9 grid when radius is a multiple of 4 (radius 8: every second pixel)."""
    step = max(1, radius // 4)
    offsets = range(-(radius // step) * step, radius + 1, step)
    return [(dy, dx) for dy in offsets for dx in offsets]


def box_filter(x, window):
    """Mean over a window x window box around each pixel, boxes cropped at the border (as
    avg_pool2d with count_include_pad=False): x (..., H, W). Separable running sums (cumsum), about
    twice as fast as avg_pool2d on CPU."""
    r = window // 2

    def box_sum(t, dim):  # sum over [i - r, i + r] along dim (-1 or -2), zeros beyond the border
        pad = (r + 1, r) if dim == -1 else (0, 0, r + 1, r)
        c = F.pad(t, pad).cumsum(dim)
        n = t.shape[dim]
        return c.narrow(dim, window, n) - c.narrow(dim, 0, n)

    ones = x.new_ones(x.shape[-2:])
    return box_sum(box_sum(x, -1), -2) / box_sum(box_sum(ones, -1), -2)


def local_normalise(images, window=5):
    """Grey level minus its local mean, over its local standard deviation (window x window box):
    what both cost volumes correlate, blind to brightness and contrast. 0.02 keeps flat regions
    near 0. images (B, V, 3, H, W) -> (B, V, H, W)."""
    grey = images.mean(2)  # (B, V, H, W)
    mu = box_filter(grey, window)
    sigma = (box_filter(grey * grey, window) - mu * mu).clamp_min(0).sqrt()
    return (grey - mu) / (sigma + 0.02)


def correlation_features(images, radius, patch_size, window=5, view0_partner=0):
    """A cost volume against view 0, as classical flow and pose networks feed their regressors.

    Each view's grey image g_v is normalised locally (mean and standard deviation over a
    window x window box), and for every shift d of correlation_shifts(radius) the product
    g_v(x) g_0(x + d) is averaged over each patch: largest at the shift d by which the patch
    reappears in view 0 (measured peaks of the quarter means: 0.23 on a procedural room pair,
    0.36 on smoothed noise). Parameter-free and computed without gradient (the images carry
    none). view0_partner is the view that view 0 itself is compared with: 0 (itself) tells view
    0 nothing; 1 (another context view, correlation_symmetric) gives view 0's tokens its parallax
    too. Views other than 0 read only their own image and view 0's, and view 0 reads a context
    view, so no target reaches a context view. images (B, V, 3, H, W), raw or ImageNet-
    normalised (the model passes the latter) -> (B, V, P, S), P = (H / p)(W / p), S shifts.
    """
    B, V, _, H, W = images.shape
    g = local_normalise(images, window)  # (B, V, H, W)
    r = radius
    partners = [view0_partner] + [0] * (V - 1)  # the view each view is compared with
    ref = F.pad(g[:, partners], (r, r, r, r), mode="replicate")  # (B, V, H + 2r, W + 2r)
    out = [F.avg_pool2d(g * ref[..., r + dy:r + dy + H, r + dx:r + dx + W], patch_size)
           for dy, dx in correlation_shifts(radius)]  # each (B, V, H / p, W / p)
    return torch.stack(out, -1).flatten(2, 3)  # (B, V, P, S)


def correlation_summary(cost, grid, radius, temperature=0.02):
    """What the camera head reads of the cost volume: for each image quarter its mean cost per
    shift, and its soft-argmax shift (dy, dx) / radius under softmax(cost / temperature), so a
    rotation, nearly a uniform shift, is a linear readout. cost (B, V, P, S), P = h w of grid
    -> (B, V, 4 S + 8)."""
    B, V, P, S = cost.shape
    maps = cost.movedim(-1, 2).unflatten(-1, grid).flatten(0, 1)  # (B V, S, h, w)
    quarters = F.adaptive_avg_pool2d(maps, 2).flatten(2).transpose(1, 2)  # (B V, 4, S)
    shifts = cost.new_tensor(correlation_shifts(radius)) / radius  # (S, 2)
    expected = (quarters / temperature).softmax(-1) @ shifts  # (B V, 4, 2)
    return torch.cat([quarters.flatten(1), expected.flatten(1)], -1).unflatten(0, (B, V))


def sweep_planes(near, far, n, like):
    """n depths from near to far, uniform in inverse depth (as MVS cost volumes): (n,)."""
    return 1 / torch.linspace(1 / near, 1 / far, n, dtype=like.dtype, device=like.device)


def plane_sweep_cost(images, K, c2w, planes, window=5):
    """A plane-sweep cost volume between views, with the predicted cameras.

    For view v and its partner u (view 1 for view 0, view 0 for the others), every pixel
    p of v is placed at each depth d_k along its ray, X = d_k K_v^-1 [p + 0.5, 1], moved into u's
    camera by c2w_u^-1 c2w_v, and projected with K_u; u's locally normalised grey image
    (local_normalise) is sampled there (bilinear; 0 outside the image or behind u) and multiplied
    with v's own, and the product is averaged over a window x window box. The cost is largest
    at the depth where the two views agree: classical MVS (Collins 1996; MVSNet, Yao et al.
    2018; MVSplat, Chen et al. 2024) with predicted instead of given cameras. It is
    differentiable in c2w and K through the sampling positions, so with depth_sweep the depth's
    matching also pulls the context cameras towards poses under which the views agree. Given
    the context views only (as depth_sweep does), no target reaches a context output. A single
    view has no partner: cost 0. images (B, Vc, 3, H, W); K (B, Vc, 3, 3) pixels; c2w
    (B, Vc, 4, 4); planes (D,) depths -> (B, Vc, D, H, W).
    """
    B, Vc, _, H, W = images.shape
    if Vc < 2:
        return images.new_zeros(B, Vc, len(planes), H, W)
    return sweep_normalised(local_normalise(images, window), K, c2w, planes, window)


def partner_pixels(Xu, Ku, H, W):
    """Points Xu (..., 3) in a partner camera with intrinsics Ku (..., 3, 3, broadcastable, pixels)
    -> their depth z there (..., 1 where behind), grid_sample coordinates (..., 2) in [-1, 1]
    (pixel centres at + 0.5, corners at +-1) and whether they lie in front of it (..., bool).
    Shared by the plane sweep (sweep_normalised) and the left-right check (sweep_partner_depth)."""
    z = Xu[..., 2]
    in_front = z > 1e-3
    z = torch.where(in_front, z, torch.ones_like(z))
    u = Ku[..., 0, 0] * Xu[..., 0] / z + Ku[..., 0, 2]  # pixel coordinates, centres at + 0.5
    v = Ku[..., 1, 1] * Xu[..., 1] / z + Ku[..., 1, 2]
    return z, torch.stack([2 * u / W - 1, 2 * v / H - 1], -1), in_front


def sweep_normalised(g, K, c2w, planes, window=5):
    """plane_sweep_cost on images already normalised by local_normalise: g (B, Vc, H, W), Vc >= 2
    -> (B, Vc, D, H, W). Split out so that refine_poses normalises each image once. g may also
    be (B, Vc, C, H, W), C normalised channels sampled at the same positions: the cost is then
    the mean over channels of their products (judge_terms' colour)."""
    channels = g if g.dim() == 5 else g[:, :, None]  # (B, Vc, C, H, W)
    B, Vc, C, H, W = channels.shape
    D = len(planes)
    partners = [1] + [0] * (Vc - 1)
    to_partner = invert_rigid(c2w[:, partners]) @ c2w  # (B, Vc, 4, 4): camera v -> camera u
    eye = torch.eye(4, dtype=g.dtype, device=g.device).expand(B, Vc, 4, 4)
    rays = lift_depth(channels.new_ones(B, Vc, H, W), K, eye)  # (B, Vc, H, W, 3): K^-1 [p + 0.5, 1]
    R, t = to_partner[..., :3, :3], to_partner[..., :3, 3]
    turned = torch.einsum("bvij,bvhwj->bvhwi", R, rays)  # (B, Vc, H, W, 3): R K^-1 [p + 0.5, 1]
    # X_u = d_k R K^-1 [p + 0.5, 1] + t: each pixel at each depth, in camera u (B, Vc, D, H, W, 3)
    Xu = planes.view(D, 1, 1, 1) * turned[:, :, None] + t[:, :, None, None, None]
    Ku = K[:, partners][:, :, None, None, None]  # (B, Vc, 1, 1, 1, 3, 3)
    _, grid, in_front = partner_pixels(Xu, Ku, H, W)  # (B, Vc, D, H, W, 2), (B, Vc, D, H, W)
    warped = F.grid_sample(channels[:, partners].flatten(0, 1),  # (B Vc, C, H, W)
                           grid.flatten(0, 1).flatten(1, 2),  # (B Vc, D H, W, 2)
                           mode="bilinear", padding_mode="zeros", align_corners=False)
    warped = warped.view(B, Vc, C, D, H, W) * in_front[:, :, None]
    product = (channels[:, :, :, None] * warped).mean(2)  # (B, Vc, D, H, W)
    return box_filter(product, window)  # (B, Vc, D, H, W)


def sweep_depth(cost, logits, planes, temperature=SWEEP_TEMPERATURE):
    """Soft-argmax depth over the planes: sum_k softmax_k(cost_k / T + logits_k) d_k, so matching
    alone decides where the head adds nothing, and depth stays inside [near, far]. cost and
    logits (B, Vc, D, H, W); planes (D,) -> (B, Vc, H, W)."""
    weights = (cost / temperature + logits).softmax(2)
    return (weights * planes.view(-1, 1, 1)).sum(2)


def match_cost(cost, temperature=SWEEP_TEMPERATURE):
    """Per-view photometric inconsistency of a plane sweep: 1 - T logsumexp_k(cost_k / T), the
    soft maximum over planes, averaged over pixels. It is small when every pixel finds a depth
    at which its neighbourhood reappears in the partner view. cost (B, V, D, H, W) -> (B, V)."""
    return 1 - (temperature * torch.logsumexp(cost / temperature, dim=2)).mean((-2, -1))


def sgm_scanline(cost, p1, p2):
    """One scanline of semi-global matching (Hirschmuller 2008), left to right along the last
    axis: L(x, d) = C(x, d) + min(L(x - 1, d), L(x - 1, d +- 1) + p1, min_k L(x - 1, k) + p2)
    - min_k L(x - 1, k). Up to a constant per pixel, L(x, d) is the least energy of any plane
    labelling of the scanline up to x that ends at plane d: the sum of the costs plus p1 for each
    step of one plane and p2 for each larger jump (0 <= p1 <= p2). cost (N, D, H, W), planes
    along dim 1 -> L (N, D, H, W)."""
    far = torch.full_like(cost[:, :1, :, 0], float("inf"))  # (N, 1, H): no plane beyond the ends
    out = torch.empty_like(cost)
    out[..., 0] = previous = cost[..., 0]
    for x in range(1, cost.shape[-1]):
        least = previous.min(1, keepdim=True).values  # (N, 1, H)
        neighbour = torch.minimum(torch.cat([previous[:, 1:], far], 1),
                                  torch.cat([far, previous[:, :-1]], 1))  # (N, D, H): d +- 1
        step = torch.minimum(torch.minimum(previous, least + p2), neighbour + p1)
        out[..., x] = previous = cost[..., x] + step - least
    return out


def sgm_aggregate(cost, p1, p2):
    """Semi-global aggregation of a matching cost (N, D, H, W), lower is better: the mean of
    sgm_scanline along the 4 image axes (left/right, right/left, down, up). A pixel's aggregated
    cost is then low at a plane only where its scanlines reach that plane cheaply, so scattered
    per-pixel matches, as a wrong pose gives, cost more than a piecewise smooth depth."""
    rows = lambda c: sgm_scanline(c, p1, p2)
    columns = lambda c: rows(c.transpose(-1, -2)).transpose(-1, -2)
    return (rows(cost) + rows(cost.flip(-1)).flip(-1)
            + columns(cost) + columns(cost.flip(-2)).flip(-2)) / 4


def colour_sgm_cost(images, K, c2w, planes, window, p1, p2):
    """The colour plane sweep of judge_terms and stereo_depth, aggregated: each colour channel
    locally normalised on its own (local_normalise of one channel) and swept with the others at
    the same positions (sweep_normalised), the matching cost 1 - cost aggregated by sgm_aggregate.
    images (B, V, 3, H, W) normalised; K (B, V, 3, 3); c2w (B, V, 4, 4); planes (D,) -> (B, V, D,
    H, W), lower is better."""
    g = torch.stack([local_normalise(images[:, :, i : i + 1], window)
                     for i in range(images.shape[2])], 2)  # (B, V, 3, H, W), one per channel
    cost = sweep_normalised(g, K, c2w, planes, window)  # (B, V, D, H, W)
    return sgm_aggregate(1 - cost.flatten(0, 1), p1, p2).unflatten(0, cost.shape[:2])


def judge_terms(images, K, c2w, near, far, n_planes=JUDGE_PLANES, window=JUDGE_WINDOW,
                p1=JUDGE_P1, p2=JUDGE_P2):
    """refine_poses' final judge (pose_refine_judge): a plane sweep at full resolution in colour
    (each channel locally normalised on its own, so a red edge on a green wall counts though its
    grey level is flat, and the products averaged over the channels: the normalised
    cross-correlation of colour patches by which multi-view stereo scores a depth, PMVS, Furukawa
    and Ponce 2010), window x window box, n_planes planes in [near, far]; its matching cost 1 -
    cost aggregated semi-globally (sgm_aggregate with penalties p1, p2), and each pixel's least
    aggregated cost averaged over the image. Unlike match_cost, where each pixel takes its best
    plane alone, a wrong pose now pays for the ragged depth it needs to match. images (B, V, 3,
    H, W) normalised; K (B, V, 3, 3) pixels; c2w (B, V, 4, 4) -> terms (B, V)."""
    planes = sweep_planes(near, far, n_planes, images)
    aggregated = colour_sgm_cost(images, K, c2w, planes, window, p1, p2)  # (B, V, D, H, W)
    return aggregated.min(2).values.mean((-2, -1))  # (B, V)


def sweep_partner_depth(depth, K, c2w):
    """Each context view's depth seen from its partner (view 1 for view 0, view 0 for the others,
    as plane_sweep_cost): every pixel of v lifted at its depth, moved into u's camera; returns
    its inverse depth there 1 / z_u (B, Vc, H, W), u's own depth at the nearest pixel it lands on
    (B, Vc, H, W), and whether it lands inside u's image in front of u (B, Vc, H, W) bool."""
    B, Vc, H, W = depth.shape
    partners = [1] + [0] * (Vc - 1)
    to_partner = invert_rigid(c2w[:, partners]) @ c2w  # (B, Vc, 4, 4): camera v -> camera u
    eye = torch.eye(4, dtype=depth.dtype, device=depth.device).expand(B, Vc, 4, 4)
    X = lift_depth(depth, K, eye)  # (B, Vc, H, W, 3) in camera v
    Xu = torch.einsum("bvij,bvhwj->bvhwi", to_partner[..., :3, :3], X) + to_partner[
        :, :, None, None, :3, 3]  # (B, Vc, H, W, 3) in camera u
    Ku = K[:, partners][:, :, None, None]  # (B, Vc, 1, 1, 3, 3)
    z, grid, in_front = partner_pixels(Xu, Ku, H, W)  # (B, Vc, H, W), (.., 2), (B, Vc, H, W)
    seen = F.grid_sample(depth[:, partners].flatten(0, 1)[:, None], grid.flatten(0, 1),
                         mode="nearest", padding_mode="border", align_corners=False)
    inside = in_front & (grid.abs() < 1).all(-1)
    return 1 / z, seen.view(B, Vc, H, W), inside


def stereo_depth(images, K, c2w, depth, near, far, n_planes=STEREO_PLANES, window=STEREO_WINDOW,
                 p1=STEREO_P1, p2=STEREO_P2, tolerance=STEREO_TOLERANCE,
                 min_agreement=STEREO_MIN_AGREEMENT):
    """Two-view stereo depth for the context views (depth_stereo), fused into the head's depth.

    1. Stereo: the plane sweep of judge_terms (colour_sgm_cost: full resolution, each colour
       channel normalised on its own, window x window, n_planes inverse-depth planes in [near,
       far]) with the given cameras, its matching cost aggregated semi-globally (p1, p2), and
       each pixel's depth the plane of least aggregated cost (semi-global matching, Hirschmuller
       2008).
    2. Left-right check (as SGM's): a pixel keeps its stereo depth where, moved into its
       partner view at that depth, it lands inside the partner image and its inverse depth there
       is within `tolerance` plane steps of the partner's own stereo depth at that pixel
       (sweep_partner_depth). With wrong cameras the two views' depths disagree.
    3. Fusion, scene by scene: where more than `min_agreement` of a scene's context pixels pass,
       those take their stereo depth and the rest the head's depth times the ratio of the
       medians over the passing pixels (so the two agree in scale); elsewhere the head's depth
       is kept whole. No target reaches it: context images and cameras only.

    The head's depth is one average room for every scene at this scale (README); stereo with
    right cameras has the scene's own geometry, and the check and the gate keep it only where
    the cameras are probably right. images (B, Vc, 3, H, W) normalised, Vc >= 2; K (B, Vc, 3, 3)
    pixels; c2w (B, Vc, 4, 4); depth (B, Vc, H, W) the head's -> fused depth (B, Vc, H, W).
    """
    planes = sweep_planes(near, far, n_planes, images)  # (D,)
    aggregated = colour_sgm_cost(images, K, c2w, planes, window, p1, p2)  # (B, Vc, D, H, W)
    stereo = planes[aggregated.argmin(2)]  # (B, Vc, H, W): each pixel at its least-cost plane
    inverse, partner, inside = sweep_partner_depth(stereo, K, c2w)
    step = (1 / near - 1 / far) / (n_planes - 1)  # one plane step of inverse depth
    agree = inside & ((inverse - 1 / partner).abs() <= tolerance * step)  # (B, Vc, H, W)
    fused = []
    for b in range(len(depth)):  # scene by scene: the gate and the scale are per scene
        if agree[b].float().mean() <= min_agreement:
            fused.append(depth[b])
            continue
        ratio = stereo[b][agree[b]].median() / depth[b][agree[b]].median()
        fused.append(torch.where(agree[b], stereo[b], depth[b] * ratio))
    return torch.stack(fused)


def downsample_view(images, K, factor):
    """Average-pool images (B, V, 3, H, W) by an integer factor and scale K (B, V, 3, 3) with
    them: with pixel centres at + 0.5, continuous pixel coordinates just divide by factor."""
    if factor == 1:
        return images, K
    small = F.avg_pool2d(images.flatten(0, 1), factor).unflatten(0, images.shape[:2])
    scale = K.new_tensor([1 / factor, 1 / factor, 1.0])[:, None]  # (3, 1): rows of K
    return small, K * scale


def start_directions(n, like):
    """The n unit directions (n, 3) from which refine_poses restarts the translations: the
    non-zero points of the cube grid {-1, 0, 1}^3 with 1 non-zero entry (n = 6: the axes), 1 or 3
    (n = 14: and the diagonals) or any number (n = 26), normalised; n = 0 gives none."""
    if n not in START_COUNTS:
        raise ValueError(f"pose_refine_starts: expected one of {START_COUNTS}, got {n}")
    grid = torch.cartesian_prod(*[torch.tensor([-1.0, 0.0, 1.0])] * 3)  # (27, 3)
    nonzero = (grid != 0).sum(-1)  # (27,)
    counts = torch.tensor(START_NONZERO[n], dtype=nonzero.dtype)
    return F.normalize(grid[torch.isin(nonzero, counts)], dim=-1).to(like)  # (n, 3)


def planar_grid(c2w, dist, yaw_deg=GRID_YAW_DEG, n_yaw=GRID_YAWS, n_heading=GRID_HEADINGS):
    """The planar motions of a walking camera, from which refine_poses(grid=k) picks starts: every
    view's rotation turned about its own y axis by one of n_yaw yaws in [-yaw_deg, yaw_deg], and
    its translation, length kept, turned to one of n_heading headings on view 0's horizontal
    (x-z) circle, t = dist (sin h, 0, cos h). c2w (B, V, 4, 4) relative to view 0, dist
    (B, V - 1, 1) -> (B, G, V - 1, 4, 4), G = n_yaw n_heading (yaw-major) for views 1 .. V - 1."""
    like = dict(dtype=c2w.dtype, device=c2w.device)
    yaw = torch.deg2rad(torch.linspace(-yaw_deg, yaw_deg, n_yaw, **like))  # (n_yaw,)
    heading = torch.arange(n_heading, **like) * (2 * math.pi / n_heading)  # (n_heading,)
    yaw, heading = (x.flatten() for x in torch.meshgrid(yaw, heading, indexing="ij"))  # (G,) each
    cos, sin, zero, one = yaw.cos(), yaw.sin(), torch.zeros_like(yaw), torch.ones_like(yaw)
    turn = torch.stack([cos, zero, sin, zero, one, zero, -sin, zero, cos], -1).unflatten(-1, (3, 3))
    direction = torch.stack([heading.sin(), zero, heading.cos()], -1)  # (G, 3)
    R = c2w[:, None, 1:, :3, :3] @ turn[None, :, None]  # (B, G, V - 1, 3, 3): R_v R_y(yaw)
    return rigid(R, dist[:, None] * direction[None, :, None])


def refine_poses(images, K, c2w, n_context, near, far, steps, baseline=0.0, n_planes=16,
                 rot_step=4.0, move_step=0.3, starts=0, survivors=2, grid=0, judge=False):
    """Photometric bundle adjustment of the predicted cameras, a few steps inside the forward
    pass. Every view but view 0 gets a rotation increment w (R <- R q(w), q the unit quaternion
    [1, w / 2], about exp(w) for small w) and a translation increment, chosen by normalised
    gradient descent on match_cost of the plane sweep against its partner (view 1 for view 0,
    view 0 for all others). Step sizes fall geometrically by 8x, from rot_step degrees and
    move_step times the baseline (or the view's own distance from view 0); the first half of
    the steps runs at 1/4 resolution (a wider basin), the rest at 1/2. The context views are
    adjusted by the context views' terms alone and each target by its own term against view 0,
    so no context camera reads a target image; view 0 stays I, and with baseline > 0 the context
    centres are renormalised after every step (normalise_baseline, context views only). Each
    group (the context views of a scene; each target) keeps its best iterate, so refinement
    never matches worse than its start. No autograd graph is kept: returns the refined c2w
    (B, V, 4, 4), detached, and the terms (B, V) at the start and at the result (judged at 1/2
    resolution). NAS3R calls it in eval mode (pose_refine_steps); the README has its measures.
    A direct (photometric) method in the sense of DSO (Engel et al. 2018) and of BA-Net's
    feature-metric bundle adjustment (Tang and Tan 2019), with the plane sweep's best depth per
    pixel standing in for the depth those methods optimise jointly.

    Restarts (starts = 6, 14 or 26, start_directions): a descent finds the basin it starts in,
    and the head's translation direction is often in the wrong one. So the 1/4-resolution half
    also runs from `starts` more starts, each the head's cameras with every view's translation
    turned to one direction d of the cube grid (length kept: t_v <- |t_v| d), all in one batch
    (B S scenes, S = 1 + starts + grid, each start a candidate too); at the switch to 1/2
    resolution each group goes on from the `survivors` starts whose iterates match best there,
    and keeps the best candidate of all. With survivors = 1 + starts this is exactly the best of
    separate runs from each start.

    Grid (grid = k > 0): the descents still begin near where they start, and the head's rotation
    is about the identity whatever the turn. So before the descent every view scores each of the
    planar_grid motions (yaw about its own y axis x heading of its translation; G = 408) by its
    match_cost at 1/4 resolution (the context views of a scene together: view 1 answers for view
    0's term too), and its k best join the starts as k more copies (copy j holds each view's j-th
    best), before the survivors are chosen: a coarse exhaustive search, then the local one, as a
    direct tracker tries a set of fixed motions when its first guess fails (DSO's small-rotation
    hypotheses, Engel et al. 2018).

    Judge (judge = True): the descent's score at 1/2 resolution ranks wrong poses first on many
    pairs, though a better one is among the candidates (README). So at the end each group's
    candidates, the head's cameras, its best iterate so far and every survivor's last iterate,
    are judged again by judge_terms (full resolution, colour, more planes, the matching cost
    aggregated semi-globally so that a ragged depth costs) and the best by that judge is the
    result; the terms returned are then judge_terms' too.

    images (B, V, 3, H, W) normalised; K (B, V, 3, 3) pixels; c2w (B, V, 4, 4) relative to view 0.
    """
    if not 0 <= grid <= GRID_SIZE:
        raise ValueError(f"pose_refine_grid: expected 0..{GRID_SIZE} (the grid's size), got {grid}")
    B, V = c2w.shape[:2]
    images, K, c2w = images.detach(), K.detach(), c2w.detach()
    dist = c2w[:, 1:, :3, 3].norm(dim=-1, keepdim=True).clamp_min(1e-2)  # (B, V - 1, 1)
    scale = torch.full_like(dist, baseline) if baseline else dist
    planes = sweep_planes(near, far, n_planes, images)
    levels = {f: downsample_view(images, K, f) for f in (4, 2)}  # 1/4 and 1/2 resolution
    pyramid = {f: (local_normalise(x), k) for f, (x, k) in levels.items()}  # normalised once
    decay = [0.125 ** (i / max(1, steps - 1)) for i in range(steps)]
    rot_steps = [math.radians(rot_step) * a for a in decay]
    move_steps = [move_step * a for a in decay]
    renormalise = baseline > 0 and n_context >= 2

    def apply(base, w, t):  # start c2w (b, V, 4, 4), increments (b, V - 1, 3) -> c2w
        q = quat_to_rotmat(torch.cat([torch.ones_like(w[..., :1]), w / 2], -1))
        c = torch.cat([base[:, :1], rigid(base[:, 1:, :3, :3] @ q, base[:, 1:, :3, 3] + t)], 1)
        if renormalise:
            c = torch.cat([normalise_baseline(c[:, :n_context], n_context, baseline),
                           c[:, n_context:]], 1)
        return c

    def scores(terms):  # (b, V) -> (b, V): the group cost each view is judged by
        group = terms[:, :n_context].sum(1, keepdim=True).expand(-1, n_context)
        return torch.cat([group, terms[:, n_context:]], 1)

    def sweep(f, c, copies=1):  # (copies B, V, 4, 4) -> terms (copies B, V)
        g, K_f = pyramid[f]
        if copies > 1:  # every start of a scene reads the same images
            g, K_f = (x.repeat_interleave(copies, 0) for x in (g, K_f))
        return match_cost(sweep_normalised(g, K_f, c, planes))

    unit = lambda g: g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # (..., 3) directions

    def descend(base, w, t, step_ids, level, copies=1, keep=None):  # normalised gradient steps
        step_scale = scale.repeat_interleave(copies, 0)  # (copies B, V - 1, 1)
        with torch.enable_grad():
            for i in step_ids:
                w.requires_grad_(True)
                t.requires_grad_(True)
                c = apply(base, w, t)
                terms = sweep(level, c, copies)  # (copies B, V)
                gw, gt = torch.autograd.grad(terms.sum(), [w, t])
                if keep is not None:  # the iterate this step starts from is a candidate too
                    keep(c.detach(), terms.detach())
                w = (w - rot_steps[i] * unit(gw)).detach()
                t = (t - move_steps[i] * step_scale * unit(gt)).detach()
        return w, t

    def pick(x, index):  # x (B, S', V', ...), index (B, k, V') -> (B, k, V', ...) per view
        index = index.view(*index.shape, *[1] * (x.dim() - 3)).expand(*index.shape, *x.shape[3:])
        return torch.gather(x, 1, index)

    def keep_better(c, terms):  # c (B k, V, 4, 4), terms (B k, V): k copies per scene
        nonlocal best, best_terms, best_score
        k = len(terms) // B
        score = scores(terms).unflatten(0, (B, k))  # (B, k, V)
        j = score.argmin(1, keepdim=True)  # (B, 1, V): each group's best copy
        c, terms = pick(c.unflatten(0, (B, k)), j)[:, 0], pick(terms.unflatten(0, (B, k)), j)[:, 0]
        score = pick(score, j)[:, 0]  # (B, V)
        better = score < best_score  # (B, V)
        best = torch.where(better[..., None, None], c, best)
        best_terms = torch.where(better, terms, best_terms)
        best_score = torch.minimum(score, best_score)

    def grid_starts(k):  # -> (B, k, V, 4, 4): copy j holds each view's j-th best planar motion
        motions = planar_grid(c2w, dist)  # (B, G, V - 1, 4, 4)
        view0 = c2w[:, None, :1]  # (B, 1, 1, 4, 4): I
        chunk = max(1, 256 // B)  # scenes per sweep: bounds the (B n, V, D, h, w, 3) warp
        score = []
        for part in motions.split(chunk, dim=1):  # (B, n, V - 1, 4, 4)
            n = part.shape[1]
            c = torch.cat([view0.expand(-1, n, -1, -1, -1), part], 2).flatten(0, 1)  # (B n, V, ..)
            zero = torch.zeros(B * n, V - 1, 3, dtype=c.dtype, device=c.device)  # no increment
            terms = sweep(4, apply(c, zero, zero), n).unflatten(0, (B, n))  # (B, n, V)
            view_terms = terms[..., 1:].clone()  # (B, n, V - 1)
            if n_context >= 2:  # view 0's term (against view 1) is the context group's too
                view_terms[..., 0] += terms[..., 0]
            score.append(view_terms)
        order = torch.cat(score, 1).argsort(dim=1, stable=True)[:, :k]  # (B, k, V - 1)
        return torch.cat([view0.expand(-1, k, -1, -1, -1), pick(motions, order)], 2)

    coarse, fine = range(steps // 2), range(steps // 2, steps)
    S = 1 + starts + grid
    base = c2w[:, None].repeat(1, 1 + starts, 1, 1, 1)  # (B, 1 + starts, V, 4, 4): the head's
    base[:, 1:, 1:, :3, 3] = dist[:, None] * start_directions(starts, c2w)[None, :, None]
    if grid:
        base = torch.cat([base, grid_starts(grid)], 1)  # (B, S, V, 4, 4)
    base = base.flatten(0, 1)  # (B S, V, 4, 4), the starts of a scene side by side
    w = torch.zeros(B * S, V - 1, 3, dtype=c2w.dtype, device=c2w.device)  # increments, start 0
    t = torch.zeros_like(w)
    c = apply(base, w, t)  # (B S, V, 4, 4): the starts, renormalised
    terms = sweep(2, c, S)  # (B S, V): candidates are judged at 1/2 resolution
    # the head's start is the first best; every other start is a candidate too
    best, first = c[::S], terms[::S]  # (B, V, 4, 4), (B, V)
    head = best  # the head's cameras, renormalised: a candidate of the judge
    best_terms, best_score = first, scores(first)
    keep_better(c, terms)
    w, t = descend(base, w, t, coarse, 4, S)
    k = min(survivors, S)
    if k < S:  # each group goes on from its k starts that match best at 1/2 resolution
        c = apply(base, w, t)
        score = scores(sweep(2, c, S)).unflatten(0, (B, S))  # (B, S, V)
        order = score.argsort(dim=1, stable=True)[:, :k]  # (B, k, V); a scene's context views agree
        take = lambda x, views: pick(x.unflatten(0, (B, S)), views).flatten(0, 1)  # (B k, ...)
        base, w, t = take(base, order), take(w, order[..., 1:]), take(t, order[..., 1:])
    w, t = descend(base, w, t, fine, 2, copies=k, keep=keep_better)
    c = apply(base, w, t)
    keep_better(c, sweep(2, c, k))
    if judge:  # candidates (B, k + 2, V, 4, 4): the head's, the best so far, each survivor's last
        cands = torch.cat([head[:, None], best[:, None], c.unflatten(0, (B, k))], 1)
        terms = torch.stack([judge_terms(images, K, cands[:, j], near, far)
                             for j in range(k + 2)], 1)  # (B, k + 2, V), one candidate at a time
        j = scores(terms.flatten(0, 1)).unflatten(0, (B, k + 2)).argmin(1, keepdim=True)
        best, best_terms = pick(cands, j)[:, 0], pick(terms, j)[:, 0]  # (B, V, 4, 4), (B, V)
        first = terms[:, 0]
    return best, first, best_terms


# ----------------------------------------------------------------------------- the model

@dataclass
class NAS3ROutput:
    """What NAS3R predicts. Render the context Gaussians into the targets with
    w2c = render.invert_rigid(c2w[:, n_context:]) and K[:, n_context:]."""
    c2w: torch.Tensor        # (B, V, 4, 4) camera-to-world relative to view 0 (c2w[:, 0] = I)
    K: torch.Tensor          # (B, V, 3, 3) pixels; the given intrinsics when passed
    depth: torch.Tensor      # (B, Vc, H, W) z-depth of the context views
    means: torch.Tensor      # (B, N, 3) Gaussian centres, N = Vc H W ordered (view, row, col)
    quats: torch.Tensor      # (B, N, 4) unit wxyz rotations
    scales: torch.Tensor     # (B, N, 3) standard deviations along the rotated axes, > 0
    opacities: torch.Tensor  # (B, N) in (0, 1)
    sh: torch.Tensor         # (B, N, M, 3) SH coefficients, M = (sh_degree + 1)^2
    cost: Optional[torch.Tensor] = None  # (B, Vc, D, H, W) the plane sweep (depth_sweep > 0)


class NAS3R(nn.Module):
    """NAS3R(config)(images, n_context, intrinsics=None) -> NAS3ROutput (module docstring)."""

    def __init__(self, config: NAS3RConfig):
        super().__init__()
        c = self.config = config
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)
        self.encoder = Encoder(c)
        croco = c.arch == "croco"
        self.decoder = CrossDecoder(c) if croco else AlternatingDecoder(c)
        per_view = TwoStack if croco else (lambda make: make())  # CroCo: weights per stack
        camera = CameraMLPHead if croco else CameraTrunkHead
        self.decode_pose = camera.decode
        self.camera_head = per_view(lambda: camera(c))
        in_dims = [(c.enc_dim if h == 0 else c.dec_dim) if croco else 2 * c.dec_dim
                   for h in c.dpt_hooks]
        dpt = lambda out, **kw: per_view(lambda: DPTHead(in_dims, c, out, token_norm=not croco,
                                                         **kw))
        self.depth_head = dpt(c.depth_sweep or 1) if c.centres == "depth" else None
        if c.depth_sweep:  # start from matching alone: the head's plane logits are 0
            for head in self.depth_head.modules():
                if isinstance(head, DPTHead):
                    nn.init.zeros_(head.out[-1].weight)
                    nn.init.zeros_(head.out[-1].bias)
        self.point_head = dpt(3) if c.centres == "points" or c.point_head else None
        self.gaussian_head = dpt(8 + 3 * (c.sh_degree + 1) ** 2, image_branch=True)
        self.correlation_embed = self.correlation_camera = None
        if c.correlation_radius:
            n_shifts = len(correlation_shifts(c.correlation_radius))
            self.correlation_embed = nn.Linear(n_shifts, c.enc_dim)
            self.correlation_camera = per_view(lambda: nn.Linear(
                4 * n_shifts + 8, c.dec_dim if croco else 2 * c.dec_dim))

    def forward(self, images, n_context, intrinsics=None):
        """images (B, V, 3, H, W) in [0, 1], ordered [context..., target...]; n_context: the
        number of context views, 1 <= n_context < V; intrinsics (B, V, 3, 3) pixels or None.
        Given intrinsics replace the predicted K (and, with known_intrinsics, enter as tokens)."""
        V = self.check_inputs(images, intrinsics)
        if isinstance(n_context, bool) or not isinstance(n_context, int) or not 1 <= n_context < V:
            raise ValueError(f"n_context: expected an int with 1 <= n_context < V = {V} "
                             f"(at least one target view), got {n_context!r}")
        return self.predict(images, n_context, intrinsics)

    def reconstruct(self, images, intrinsics=None):
        """Every view is a context view (no targets): reconstruction only, the setting of the
        paper's 2-view timing. images (B, V, 3, H, W) -> NAS3ROutput with Vc = V."""
        return self.predict(images, self.check_inputs(images, intrinsics, min_views=1), intrinsics)

    def normalise(self, images):
        """Images in [0, 1] -> the network's input: ImageNet statistics, as VGGT and CroCo
        (any shape ending in (3, H, W)); refine_poses reads the same normalised images."""
        return (images - self.mean) / self.std

    def check_inputs(self, images, intrinsics, min_views=2):
        """Raise ValueError on malformed input; returns V."""
        if images.dim() != 5 or images.shape[2] != 3 or images.shape[1] < min_views:
            raise ValueError(f"images: expected (B, V, 3, H, W) with V >= {min_views}, "
                             f"got shape {tuple(images.shape)}")
        if not images.is_floating_point():
            raise ValueError(f"images: expected floats in [0, 1], got dtype {images.dtype}")
        B, V, _, H, W = images.shape
        p = self.config.patch_size
        if H % p or W % p:
            raise ValueError(f"images: expected H and W divisible by the patch size {p}, "
                             f"got H x W = {H} x {W}")
        if intrinsics is None and self.config.known_intrinsics:
            raise ValueError("intrinsics: expected (B, V, 3, 3) pixels, since the model was built "
                             "with known_intrinsics=True, got None")
        if intrinsics is not None and tuple(intrinsics.shape) != (B, V, 3, 3):
            raise ValueError(f"intrinsics: expected shape {(B, V, 3, 3)}, "
                             f"got {tuple(intrinsics.shape)}")
        return V

    def autocast(self, x):
        """bf16 autocast for the transformer when config.bf16 (GPU training); heads run in fp32."""
        if not self.config.bf16:
            return contextlib.nullcontext()
        return torch.autocast(device_type=x.device.type, dtype=torch.bfloat16)

    def tokens(self, normed, n_context, K_token):
        """Encoder and decoder: normed (B, V, 3, H, W) -> hooks {depth: (B, V, P, C)},
        camera features (B, V, C') in the input's dtype, the patch grid, and with
        correlation_radius the camera head's summary of the cost volume (B, V, 4 S + 8), else
        None (correlation_summary)."""
        B, V, _, H, W = normed.shape
        grid = (H // self.config.patch_size, W // self.config.patch_size)
        with self.autocast(normed):
            patches = self.encoder(normed.flatten(0, 1)).unflatten(0, (B, V))  # (B, V, P, enc_dim)
            quarters = None
            if self.correlation_embed is not None:
                with torch.no_grad():
                    partner = 1 if self.config.correlation_symmetric and n_context >= 2 else 0
                    cost = correlation_features(normed, self.config.correlation_radius,
                                                self.config.patch_size,
                                                view0_partner=partner)  # (B, V, P, S)
                patches = patches + self.correlation_embed(cost.to(patches.dtype))
                quarters = correlation_summary(cost, grid, self.config.correlation_radius)
            hooks, camera = self.decoder(patches, grid, n_context, K_token)
        return ({i: t.to(normed.dtype) for i, t in hooks.items()}, camera.to(normed.dtype), grid,
                quarters)

    def cameras(self, camera_tokens, n_context, image_size, intrinsics, quarters=None,
                images=None):
        """Camera head -> c2w (B, V, 4, 4) relative to view 0 and K (B, V, 3, 3); quarters
        (B, V, 4 S + 8) the cost volume's summary (correlation_summary), or None; images
        (B, V, 3, H, W) normalised, read by pose_refine_steps."""
        c = self.config
        mask = n_context if c.mask_attention else None
        extra = None if quarters is None else self.correlation_camera(quarters.to(camera_tokens))
        R, t, fov = self.decode_pose(self.camera_head(camera_tokens, mask, extra))
        t = t * c.translation_scale
        if intrinsics is None:  # one focal per scene, from view 0's fov (the official code)
            intrinsics = intrinsics_from_fov(fov[:, 0], image_size, t.shape[1])
        c2w = relative_c2w(R, t)  # (B, V, 4, 4)
        if c.context_baseline > 0:
            c2w = normalise_baseline(c2w, n_context, c.context_baseline)
        if c.pose_refine_steps and not self.training and c2w.shape[1] >= 2:
            c2w = refine_poses(images, intrinsics, c2w, n_context, c.near, c.far,
                               c.pose_refine_steps, baseline=c.context_baseline,
                               starts=c.pose_refine_starts,
                               survivors=c.pose_refine_survivors,
                               grid=c.pose_refine_grid, judge=c.pose_refine_judge)[0]
        return c2w, intrinsics

    def centres(self, hooks, grid, images, K, c2w):
        """Context depths (B, Vc, H, W), Gaussian centres (B, Vc, H, W, 3) and, with
        depth_sweep, the plane-sweep cost (B, Vc, D, H, W), else None."""
        c = self.config
        if c.centres == "depth" and c.depth_sweep:
            planes = sweep_planes(c.near, c.far, c.depth_sweep, images)  # (D,)
            cost = plane_sweep_cost(images, K, c2w, planes)  # (B, Vc, D, H, W)
            depth = sweep_depth(cost, self.depth_head(hooks, grid, images), planes)
            return depth, lift_depth(depth, K, c2w), cost
        if c.centres == "depth":
            x = self.depth_head(hooks, grid, images)[:, :, 0]  # (B, Vc, H, W)
            if c.depth_activation == "sigmoid":  # bounded: stable from random init (NAS3R)
                depth = c.near + (c.far - c.near) * torch.sigmoid(x)
            else:  # VGGT's exp; the clamp only keeps it finite
                depth = torch.exp(x.clamp(max=30.0))
            return depth, lift_depth(depth, K, c2w), None
        # Direct regression in view 0's frame (the ablation of local-to-global lifting), with
        # VGGT's inv_log activation sign(x)(e^|x| - 1), offset to start mid-range on the z axis.
        x = self.point_head(hooks, grid, images).movedim(2, -1)  # (B, Vc, H, W, 3)
        points = torch.sign(x) * torch.expm1(x.abs())
        points = points + points.new_tensor([0.0, 0.0, (c.near + c.far) / 2])
        return camera_depth(points, c2w), points, None

    def predict(self, images, n_context, intrinsics):
        """The forward pass proper, after input checks (module docstring, step by step)."""
        B, V, _, H, W = images.shape
        normed = self.normalise(images)
        if intrinsics is not None:
            intrinsics = intrinsics.to(images.dtype)
        K_token = None
        if self.config.known_intrinsics:
            K_token = normalised_intrinsics(intrinsics, (H, W))  # (B, V, 9)
        hooks, camera_tokens, grid, quarters = self.tokens(normed, n_context, K_token)
        c2w, K = self.cameras(camera_tokens, n_context, (H, W), intrinsics, quarters, normed)
        ctx = slice(0, n_context)  # only context views get depth and Gaussians
        hooks = [hooks[i][:, ctx] for i in self.config.dpt_hooks]
        depth, means, cost = self.centres(hooks, grid, normed[:, ctx], K[:, ctx], c2w[:, ctx])
        if self.config.depth_stereo and not self.training and n_context >= 2:
            c = self.config  # two-view stereo with the (refined) cameras where the views agree
            depth = stereo_depth(normed[:, ctx], K[:, ctx], c2w[:, ctx], depth, c.near, c.far)
            means = lift_depth(depth, K[:, ctx], c2w[:, ctx])  # (B, Vc, H, W, 3)
        raw = self.gaussian_head(hooks, grid, normed[:, ctx])  # (B, Vc, C, H, W)
        opacities, scales, quats, sh = gaussian_parameters(raw, depth, K[:, ctx], images[:, ctx],
                                                           self.config)
        flat = lambda x: x.flatten(1, 3)  # (B, Vc, H, W, ...) -> (B, N, ...)
        return NAS3ROutput(c2w=c2w, K=K, depth=depth, means=flat(means), quats=flat(quats),
                           scales=flat(scales), opacities=flat(opacities), sh=flat(sh),
                           cost=cost)


# ----------------------------------------------------------------------------- size and cost

def count_params(config):
    """Parameters of NAS3R(config), built on the meta device (no weights allocated)."""
    with torch.device("meta"):
        model = NAS3R(config)
    return sum(p.numel() for p in model.parameters())


def count_gmacs(config, n_views=2):
    """GMac (10^9 multiply-accumulates) of reconstructing n_views views at config.image_size, all
    of them context views as in the paper's 2-view timing. Counted on the meta device with
    torch.utils.flop_counter, which counts matrix products (attention via its bmm decomposition
    there), convolutions and transposed convolutions; GMac = FLOPs / 2. Normalisation,
    activations and interpolation are not counted (the usual convention). The compute flags
    (bf16, checkpointing) do not change the count and are switched off: autocast has no meta
    device."""
    config = dataclasses.replace(config, bf16=False, grad_checkpoint=False)
    H, W = config.image_size
    with torch.device("meta"):
        model = NAS3R(config)
        images = torch.zeros(1, n_views, 3, H, W)
        K = None
        if config.known_intrinsics:
            K = intrinsics_from_fov(torch.full((1,), IDENTITY_FOV), (H, W), n_views)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.reconstruct(images, K)
    return counter.get_total_flops() / 2e9
