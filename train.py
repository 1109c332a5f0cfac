"""train.py: NAS3R's self-supervised training, from a CPU demo to the paper's full scale.

    python train.py                                  # tiny demo: procedural rooms, 64^2, CPU
    python train.py --preset tiny_long               # assets/tiny.pt: 1 h 22 min on 2 cores
    python train.py --max-steps 2000 --lr 3e-4       # any field below is a flag
    torchrun --nproc_per_node 8 train.py --preset re10k --data data/re10k

One step, the paper's method (Sec. 3, Fig. 2):
  1. a batch of scenes, each with n_context context views and n_target target views, the frame
     gap between the outer context views drawn from a curriculum that widens with the step;
  2. the model sees all views and predicts every view's camera and the context views' depth and
     Gaussians (nas3r.py; the targets never reach the context outputs: masked attention);
  3. the context Gaussians are rendered into the targets with the targets' *predicted* cameras
     (render_targets, Eq. 3);
  4. loss = MSE + gamma LPIPS against the real target images (photometric_loss, Eq. 4-5): the
     only signal. No pose, depth or intrinsics ground truth is used; validation reads them;
  5. AdamW with the step guards of the authors' code: skip a step whose gradients are non-finite
     or have an element above grad_skip, else clip the gradient norm to grad_clip.
With --supervised true the step also adds the paper's supervised fine-tuning terms on data with
ground truth (supervised_loss: scale-normalised point maps, 0.1 geodesic rotation, 0.01
translation), from scratch or from a self-supervised checkpoint (--init RUN/ckpt.pt). With
--pretrained FILE the full presets start from the public VGGT-1B or MASt3R weights, as the
paper's runs with priors (load_pretrained: its key maps print what loads), that part at 0.1x lr.

Every field of TrainConfig, NAS3RConfig and beyond_paper.TinyScaleConfig is a flag (--max-steps
or --max_steps), with its comment as help (python train.py --help). The tiny runs switch on
beyond_paper.py's measures for the tiny scale (the demo and tiny_long its flow cameras) and say so
at start; the paper's presets do not.
Checkpoints are written atomically to out_dir/ckpt.pt, and --resume true continues exactly.
Validation runs eval.py on the latest checkpoint in a process of its own (train.py does not import
the evaluation module), on procedural "val" scenes, never on the test scenes eval.py reports.
LPIPS (Zhang et al. 2018) lives here, since the loss needs it; eval.py imports it from here.
Shapes and camera conventions are those of render.py's docstring.
"""
import argparse
import dataclasses
import gc
import importlib.util
import inspect
import json
import math
import os
import random
import re
import subprocess
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path

import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F

import beyond_paper
import data
import nas3r
import render


# ----------------------------------------------------------------------------- configuration

@dataclass
class TrainConfig:
    """One training run. The defaults are the paper's training on procedural rooms on a 2-core
    CPU (--preset tiny_camera_head); PRESETS change some of them."""
    model: str = "tiny"              # NAS3R preset (nas3r.PRESETS); its fields are flags too
    # data
    data: str = "procedural"         # "procedural", or a pixelSplat chunk root (train/, test/)
    scene_kind: str = "room"         # procedural scenes: "room", "turntable" or "mixed"
    train_scenes: str = "walks"      # procedural training scenes (data.SCENE_CONFIGS): "walks" as
    #                                  the test rooms, or "well_posed" (wide views, near objects,
    #                                  pure turns and steps); validation and test stay walks
    n_context: int = 2               # context views per sample (paper: 2; up to 10)
    n_target: int = 1                # target views per sample
    curriculum: str = "procedural"   # frame-gap curriculum (data.CURRICULA) or "none": final gaps
    ramp_steps: int = 0              # curriculum ramp length in steps; 0: the curriculum's own
    flip_prob: float = 0.5           # chance of a horizontal mirror per scene
    # optimisation (AdamW and schedule of the authors' code)
    batch_size: int = 4              # scenes per step, per process
    max_steps: int = 1000            # optimiser steps; also the end of the cosine schedule
    stop_step: int = 0               # stop early at this step (checkpointed; schedule unchanged)
    max_minutes: float = 30.0        # stop (checkpointed) after this wall time; 0: no limit
    lr: float = 3e-4                 # peak learning rate (paper: 1e-4, MASt3R variant 5e-5)
    warmup_steps: int = 300          # linear warm-up from lr * warmup_start (paper: 2000)
    warmup_start: float = 1 / 2000   # warm-up starts at this fraction of lr
    min_lr_ratio: float = 0.01       # cosine ends at this fraction of lr
    weight_decay: float = 0.05       # AdamW decoupled weight decay
    beta1: float = 0.9               # AdamW beta1
    beta2: float = 0.95              # AdamW beta2
    grad_clip: float = 0.5           # clip the global gradient norm to this
    grad_skip: float = 20.0          # skip the step if any gradient element exceeds this
    # loss
    lpips_weight: float = 0.05       # gamma of MSE + gamma LPIPS (paper 0.05); 0 without weights
    lpips_vgg: str = ""              # torchvision VGG16 weights, or a folder with both LPIPS files
    lpips_lin: str = ""              # LPIPS v0.1 lin layers (the lpips package's vgg.pth)
    supervised: bool = False         # fine-tuning with ground truth (the paper's BlendedMVS
    #                                  table): add the point-map and pose terms of supervised_loss
    pretrained: str = ""             # public VGGT-1B / MASt3R weights to start from (the paper's
    #                                  runs with priors; load_pretrained), for --model vggt / mast3r
    pretrained_lr: float = 0.1       # learning-rate factor of the --pretrained part (authors' 0.1)
    init: str = ""                   # start from this checkpoint's weights (e.g. a self-supervised
    #                                  run); optimiser and schedule start afresh
    flow_warmup: int = 0             # --flow-cameras: the first this many steps train the flow
    #                                  network alone (its cameras are noise until it has learnt)
    flow_depth: float = 0.0          # --flow-cameras: weight of the depth's induced-flow term
    #                                  (beyond_paper.flow_depth_loss); 0: off, as in the paper
    flow_depth_log: bool = False     # --flow-depth: the term's error in units of log depth, not
    #                                  pixels (far points weigh as much as near ones)
    warp_depth: float = 0.0          # weight of the depth's inverse-warp photometric term
    #                                  (beyond_paper.warp_depth_loss); 0: off, as in the paper
    oracle: str = ""                 # a diagnostic beyond the paper: "cameras" or "depth" from the
    #                                  ground truth in training (beyond_paper.with_truth); "": none
    # bookkeeping
    seed: int = 0                    # model init and data stream
    out_dir: str = "runs/tiny"       # checkpoint, history, curves, strip
    resume: bool = False             # continue from out_dir/ckpt.pt
    log_every: int = 100             # steps between log lines
    val_every: int = 500             # steps between validations on held-out scenes; 0: never
    val_scenes: int = 24             # procedural "val" scenes per validation (not the test ones)
    ckpt_every: int = 500            # steps between checkpoints
    device: str = "auto"             # "auto" (cuda, mps, cpu) or a torch device string
    threads: int = 0                 # CPU threads per process; 0: cores / processes

    def __post_init__(self):
        positive = ("n_target", "batch_size", "max_steps", "log_every", "ckpt_every",
                    "val_scenes", "lr", "pretrained_lr")
        at_least_zero = ("ramp_steps", "flow_warmup", "flow_depth", "warp_depth", "stop_step",
                         "max_minutes", "warmup_steps", "val_every", "lpips_weight", "weight_decay",
                         "threads")
        checks = [(name, getattr(self, name) > 0, "> 0") for name in positive]
        checks += [(name, getattr(self, name) >= 0, ">= 0") for name in at_least_zero]
        checks += [("n_context", self.n_context >= 1, ">= 1"),
                   ("flip_prob", 0 <= self.flip_prob <= 1, "in [0, 1]"),
                   ("min_lr_ratio", 0 <= self.min_lr_ratio <= 1, "in [0, 1]"),
                   ("warmup_start", 0 < self.warmup_start <= 1, "in (0, 1]"),
                   ("beta1", 0 <= self.beta1 < 1, "in [0, 1)"),
                   ("beta2", 0 <= self.beta2 < 1, "in [0, 1)"),
                   ("grad_clip", self.grad_clip > 0, "> 0"),
                   ("grad_skip", self.grad_skip > 0, "> 0"),
                   ("scene_kind", self.scene_kind in ("room", "turntable", "mixed"),
                    "one of room, turntable, mixed"),
                   ("train_scenes", self.train_scenes in data.SCENE_CONFIGS,
                    f"one of {', '.join(data.SCENE_CONFIGS)}")]
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"--{name.replace('_', '-')}: expected {expected}, "
                                 f"got {getattr(self, name)!r}")


# The runs: (TrainConfig, NAS3RConfig overrides, beyond_paper.TinyScaleConfig), the tiny ones on
# a CPU and the paper's at full scale. Only the tiny runs use measures beyond the paper: "tiny"
# (the demo) and "tiny_long" (assets/tiny.pt) the flow cameras and the depth's inverse warp
# (EXPERIMENTS.md 7.18-7.25, 7.31), and "tiny_camera_head" the paper's camera head with the cost
# volume (--correlation-radius 0 --context-baseline 0 is then the paper's model).
def tiny_run(**changes):
    """A tiny run with flow cameras: the flow network alone for flow_warmup steps, then all of
    it with the induced-flow term in log depth and the depth's inverse warp; no curriculum (the
    flow learns from every gap), lr 1e-3."""
    return TrainConfig(**{**dict(curriculum="none", lr=1e-3, flow_depth=0.1, flow_depth_log=True,
                                 warp_depth=5.0), **changes})


def paper_run(name, **changes):
    """A full-scale run with the authors' schedule: paper curriculum, 2000 warm-up steps."""
    base = dict(model="vggt", data="data/re10k", curriculum="paper", batch_size=10,
                max_steps=400_000, max_minutes=0.0, lr=1e-4, warmup_steps=2000, log_every=100,
                val_every=10_000, ckpt_every=5000, out_dir=f"runs/{name}")
    return TrainConfig(**{**base, **changes})


GPU = {"grad_checkpoint": True, "bf16": True}
PAPER = beyond_paper.TinyScaleConfig()  # none of the tiny scale's measures
TINY_MEASURES = beyond_paper.TinyScaleConfig(correlation_radius=8, correlation_symmetric=True,
                                             context_baseline=0.5)
FLOW_MEASURES = dataclasses.replace(TINY_MEASURES, flow_cameras=True, flow_scale_from_depth=True)
KNOWN_K = {"known_intrinsics": True}  # NAS3R-I; the flow cameras are solved with these too
PRESETS = {
    "tiny": (tiny_run(flow_warmup=1200, max_steps=1450, min_lr_ratio=0.3, val_every=290), KNOWN_K,
             FLOW_MEASURES),  # the demo, at most 15 minutes
    "tiny_long": (tiny_run(flow_warmup=5000, max_steps=9000, max_minutes=0.0, ckpt_every=250,
                           out_dir="runs/tiny_long"), KNOWN_K, FLOW_MEASURES),  # assets/tiny.pt
    "tiny_camera_head": (TrainConfig(out_dir="runs/tiny_camera_head"), {}, TINY_MEASURES),
    "re10k": (paper_run("re10k"), GPU, PAPER),
    "re10k_mast3r": (paper_run("re10k_mast3r", model="mast3r", ramp_steps=150_000,
                               batch_size=16, max_steps=300_000, lr=5e-5), GPU, PAPER),
    "dl3dv": (paper_run("dl3dv", data="data/dl3dv"), GPU, PAPER),
    "re10k_10view": (paper_run("re10k_10view", n_context=10, batch_size=2), GPU, PAPER),
    "re10k_intrinsics": (paper_run("re10k_intrinsics"), {**GPU, **KNOWN_K}, PAPER),
}


# ----------------------------------------------------------------------------- command line

class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line on stderr (no usage block), exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def field_help(cls):
    """{field: its comment in the dataclass source, continuation lines joined}: the flags' help."""
    help_, name = {}, None
    for line in inspect.getsource(cls).splitlines():
        field = re.match(r"\s+(\w+): [^=]+=[^#]*#\s?(.*)", line)
        more = re.match(r"\s+#\s+(.*)", line)
        if field:
            name, help_[field[1]] = field[1], field[2].strip()
        elif more and name:
            help_[name] += " " + more[1].strip()
        else:
            name = None
    return help_


def parse_bool(text):
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def value_parser(default, optional=False):
    """A string -> value parser with the type of a field's default; an Optional field also takes
    "none"."""
    if optional or default is None:
        return lambda text: None if text.lower() == "none" else float(text)
    if isinstance(default, bool):
        return parse_bool
    if isinstance(default, tuple):
        kind = type(default[0]) if default else int
        return lambda text: tuple(kind(x) for x in text.split(","))
    return type(default)


def add_fields(parser, config, title):
    """One flag per field of the dataclass instance `config`, spelt --max-steps (--max_steps also
    accepted), with the field's comment and default as help, in an argument group `title`."""
    group, help_ = parser.add_argument_group(title), field_help(type(config))
    for f in fields(config):
        default = getattr(config, f.name)
        spellings = [f"--{f.name.replace('_', '-')}"] + (
            [f"--{f.name}"] if "_" in f.name else [])
        group.add_argument(*spellings, dest=f.name, default=argparse.SUPPRESS,
                           type=value_parser(default, "Optional" in str(f.type)),
                           metavar=type(default).__name__.upper(),
                           help=f"{help_.get(f.name, '')} (default {default!r})")


def parse_args(argv=None):
    """-> (TrainConfig, NAS3RConfig, TinyScaleConfig). Flags: --preset, then any field."""
    parser = OneLineParser(description=__doc__.split("\n")[0],
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS),
                        help="a run of PRESETS, whose fields the other flags change")
    add_fields(parser, TrainConfig(), "training (TrainConfig)")
    add_fields(parser, nas3r.NAS3RConfig(), "model (nas3r.NAS3RConfig)")
    add_fields(parser, beyond_paper.TinyScaleConfig(),
               "beyond the paper (beyond_paper.TinyScaleConfig; the tiny run's measures)")
    given = vars(parser.parse_args(argv))  # only the flags on the command line, and --preset
    train_cfg, model_overrides, tiny = PRESETS[given.pop("preset")]
    pick = lambda cls: {k: given.pop(k) for k in list(given) if k in  # noqa: E731
                        {f.name for f in fields(cls)}}
    try:
        train_cfg = dataclasses.replace(train_cfg, **pick(TrainConfig))
        tiny_given = pick(beyond_paper.TinyScaleConfig)
        if tiny_given.get("correlation_radius") == 0:  # no cost volume: nothing to symmetrise
            tiny_given.setdefault("correlation_symmetric", False)
        tiny = dataclasses.replace(tiny, **tiny_given)
        if train_cfg.model not in nas3r.PRESETS:
            raise ValueError(f"--model: expected one of {sorted(nas3r.PRESETS)}, "
                             f"got {train_cfg.model!r}")
        model_cfg = dataclasses.replace(nas3r.PRESETS[train_cfg.model],
                                        **{**model_overrides, **given})
        check_config(train_cfg, model_cfg, tiny)
    except ValueError as err:
        parser.error(str(err))
    return train_cfg, model_cfg, tiny


def check_config(cfg, model_cfg, tiny):
    """Raise ValueError on a combination of fields that cannot work."""
    if tiny.context_baseline and cfg.n_context < 2:
        raise ValueError(f"--context-baseline: fixes the scale from >= 2 context views, "
                         f"got --n-context {cfg.n_context}")
    size = model_cfg.image_size
    if len(size) != 2 or any(s % model_cfg.patch_size for s in size):
        raise ValueError(f"--image-size: expected H,W multiples of the patch size "
                         f"{model_cfg.patch_size}, got {model_cfg.image_size}")
    if cfg.supervised and cfg.data != "procedural" and not (Path(cfg.data) / "train").is_dir():
        raise ValueError(f"--supervised: needs data with ground-truth cameras, got --data "
                         f"{cfg.data}")
    if cfg.flow_warmup and not tiny.flow_cameras:
        raise ValueError(f"--flow-warmup: trains the flow network of --flow-cameras true, which "
                         f"is off, got --flow-warmup {cfg.flow_warmup}")
    if cfg.flow_depth_log and not cfg.flow_depth:
        raise ValueError("--flow-depth-log: changes the units of the induced-flow term of "
                         "--flow-depth W, which is 0 (off)")
    if cfg.flow_depth and not tiny.flow_cameras:
        raise ValueError(f"--flow-depth: compares the depth with the flow network of "
                         f"--flow-cameras true, which is off, got --flow-depth {cfg.flow_depth}")
    if cfg.oracle and cfg.oracle not in beyond_paper.ORACLE_PARTS:
        raise ValueError(f"--oracle: expected one of {beyond_paper.ORACLE_PARTS} or nothing, "
                         f"got {cfg.oracle!r}")
    if cfg.init and cfg.pretrained:
        raise ValueError("--pretrained: starts from public weights; --init from a checkpoint of "
                         "this project: pass one of them")
    if cfg.init and cfg.resume:
        raise ValueError("--init: starts a new run from a checkpoint's weights; --resume true "
                         "continues this run's own checkpoint: pass one of them")
    if cfg.lpips_weight and min(model_cfg.image_size) < 16:
        raise ValueError(f"--lpips-weight: LPIPS needs images of at least 16 px, got "
                         f"--image-size {model_cfg.image_size} (or pass --lpips-weight 0)")


# ----------------------------------------------------------------------------- pretrained weights

# The paper's runs with priors start from public weights, each with its rule of what loads: VGGT-1B
# (facebook/VGGT-1B: model.pt or model.safetensors) for "vggt", every component but the Gaussian
# head; MASt3R ViT-L (naver/mast3r: MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth) for
# "mast3r", the encoder, both decoder stacks, and the depth head from the z channel of its
# point-map head. What loads trains at pretrained_lr times the learning rate (the authors' 0.1).
SKIP = "skip: "  # the mapping of a key NAS3R has no place for, followed by the reason


def rename(rules, key):
    """Apply the first rule (pattern, ours) whose pattern matches all of key: ours expanded, or a
    SKIP reason as it stands; None where no rule matches."""
    for pattern, ours in rules:
        m = re.fullmatch(pattern, key)
        if m:
            return ours if ours.startswith(SKIP) else m.expand(ours)
    return None


def under(prefix, ours):
    """A head's key with its module prefix; a SKIP reason or None passes through."""
    return ours if ours is None or ours.startswith(SKIP) else prefix + ours


DPT_RULES = [  # a DPT head's keys after its prefix, VGGT's and CroCo's names -> nas3r.DPTHead's
    (r"norm\.(.+)", r"norm.\1"), (r"projects\.(.+)", r"project.\1"),
    (r"resize_layers\.(.+)", r"resample.\1"), (r"act_postprocess\.(\d)\.0\.(.+)", r"project.\1.\2"),
    (r"act_postprocess\.(\d)\.1\.(.+)", r"resample.\1.\2"),
    (r"scratch\.layer_rn\.\d\..+", SKIP + "an alias of scratch.layer{k}_rn"),
    *[(rf"scratch\.layer{k + 1}_rn\.(.+)", rf"layer_rn.{k}.\1") for k in range(4)],
    (r"scratch\.refinenet4\.resConfUnit1\..+",  # CroCo builds it; the coarsest map has no skip
     SKIP + "built but never called (the coarsest fusion has no skip)"),
    *[(rf"scratch\.refinenet{4 - k}\.(.+)", rf"fuse.{k}.\1") for k in range(4)],  # coarse first
    (r"scratch\.output_conv1\.(.+)", r"conv1.\1"), (r"head\.0\.(.+)", r"conv1.\1"),
    (r"scratch\.output_conv2\.([02])\.(.+)", r"out.\1.\2"), (r"head\.2\.(.+)", r"out.0.\1"),
    (r"head\.4\.(.+)", r"out.2.\1")]
FUSION_NAMES = [(".resConfUnit1.", ".skip_unit."), (".resConfUnit2.", ".unit.")]

VGGT_RULES = [
    (r"aggregator\.patch_embed\.patch_embed\.proj\.(.+)", r"encoder.patch_embed.\1"),
    (r"aggregator\.patch_embed\.cls_token", "encoder.cls_token"),
    (r"aggregator\.patch_embed\.pos_embed", "encoder.pos_table"),
    (r"aggregator\.patch_embed\.register_tokens", "encoder.registers"),
    (r"aggregator\.patch_embed\.mask_token", SKIP + "DINOv2's masked-modelling token"),
    (r"aggregator\.patch_embed\.((blocks\.\d+|norm)\..+)", r"encoder.\1"),
    (r"aggregator\.(camera_token|register_token|(frame|global)_blocks\..+)", r"decoder.\1"),
    (r"camera_head\.empty_pose_tokens", "camera_head.empty_pose"),
    (r"camera_head\.poseLN_modulation\.(.+)", r"camera_head.modulation.\1"),
    (r"camera_head\.pose_branch\.(.+)", r"camera_head.mlp.\1"),
    (r"camera_head\.((token_norm|trunk_norm|embed_pose|trunk\.\d+)\..+)", r"camera_head.\1"),
    (r"track_head\..+", SKIP + "VGGT's point-tracking head, not part of NAS3R")]

MAST3R_RULES = [
    (r"patch_embed\.proj\.(.+)", r"encoder.patch_embed.\1"),
    (r"enc_blocks\.(.+)", r"encoder.blocks.\1"), (r"enc_norm\.(.+)", r"encoder.norm.\1"),
    (r"decoder_embed\.(.+)", r"decoder.embed.\1"),
    (r"dec_blocks\.(.+)", r"decoder.first.\1"), (r"dec_blocks2\.(.+)", r"decoder.rest.\1"),
    (r"dec_norm\.(.+)", r"decoder.norm.\1"),  # dec_blocks: view 0's stack; dec_blocks2: the rest
    (r"downstream_head[12]\.head_local_features\..+",
     SKIP + "MASt3R's local-feature (matching) MLP, not part of NAS3R"),
    (r"mask_token", SKIP + "CroCo's masked-modelling token")]
CROSS_NAMES = [(".cross_attn.projq.", ".cross.q."), (".cross_attn.projk.", ".cross.k."),
               (".cross_attn.projv.", ".cross.v."), (".cross_attn.proj.", ".cross.proj."),
               (".norm_y.", ".norm_memory.")]


def pretrained_key(key, layout):
    """A key of the public VGGT-1B ("vggt") or MASt3R ("mast3r") weights -> this model's key, SKIP
    + the reason it has no place, or None where the layout has no such key."""
    heads = (r"(depth_head|point_head)\.(.+)" if layout == "vggt" else
             r"downstream_head([12])\.dpt\.(.+)")
    m = re.fullmatch(heads, key)
    if m:  # MASt3R's downstream_head1 / 2 (views 0 / the rest) become the depth head's stacks
        prefix = f"{m[1]}." if layout == "vggt" else f"depth_head.{['first', 'rest'][m[1] == '2']}."
        ours = under(prefix, rename(DPT_RULES, m[2]))
        names = FUSION_NAMES
    else:
        ours = rename(VGGT_RULES if layout == "vggt" else MAST3R_RULES, key)
        names = CROSS_NAMES if layout == "mast3r" else []
    if ours is None or ours.startswith(SKIP):
        return ours
    for theirs, mine in names:
        ours = ours.replace(theirs, mine)
    return ours


def pretrained_part(name, arch):
    """Is parameter `name` one the public weights give (the paper's rule per backbone)? NAS3R-I's
    intrinsics token, the Gaussian head and anything beyond the paper are new in both."""
    if name.startswith("decoder.intrinsics_embed."):
        return False
    if arch == "croco":
        return name.startswith(("encoder.", "decoder.", "depth_head."))
    return name.startswith(("encoder.", "decoder.", "camera_head.", "depth_head.", "point_head."))


def pretrained_tensor(ours, tensor, like, image_size, layout):
    """The checkpoint's tensor in the shape of this model's parameter `like`, and how it was made
    so; (None, "") where it cannot be. Singleton axes drop (VGGT's (1, 2, 1, D) camera slots);
    VGGT's 9 camera values [t, quaternion xyzw, fov_h, fov_w] become these [t, quaternion wxyz,
    fov] (fov across the larger side, fed back as both of VGGT's); a DPT output keeps the rows of
    depth (VGGT: channel 0 of [depth, confidence]; MASt3R: z, channel 2 of [x, y, z, confidence])
    or of the points (0-2)."""
    if tensor.shape == like.shape:
        return tensor, "loaded"
    H, W = image_size
    camera = [0, 1, 2, 6, 3, 4, 5, 8 if W >= H else 7]
    out = re.fullmatch(r"(depth_head|point_head)(\.first|\.rest)?\.out\.2\.(weight|bias)", ours)
    if [s for s in tensor.shape if s != 1] == [s for s in like.shape if s != 1]:
        value, note = tensor.reshape(like.shape), "reshaped"
    elif layout == "vggt" and ours in ("camera_head.mlp.fc2.weight", "camera_head.mlp.fc2.bias"):
        value, note = tensor[camera], "9 -> 8 camera outputs"  # rows: (9, C) -> (8, C)
    elif layout == "vggt" and ours == "camera_head.empty_pose":
        value, note = tensor[..., camera], "9 -> 8 camera values"  # (1, 1, 9) -> (1, 1, 8)
    elif layout == "vggt" and ours == "camera_head.embed_pose.weight":
        fov = tensor[:, 7:9].sum(1, keepdim=True)  # one fov enters where VGGT's two did
        value = torch.cat([tensor[:, camera[:7]], fov], 1)  # columns: (2 D, 9) -> (2 D, 8)
        note = "9 -> 8 camera inputs"
    elif out:
        rows = {"depth_head": [0] if layout == "vggt" else [2], "point_head": [0, 1, 2]}[out[1]]
        value, note = tensor[rows], f"channels {rows} of {len(tensor)}"  # (C, ...) -> (rows, ...)
    else:
        return None, ""
    if value.shape != like.shape:
        return None, ""
    return value, f"{note} {tuple(tensor.shape)} -> {tuple(like.shape)}"


SAFETENSORS_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16,
                      "BF16": torch.bfloat16, "I64": torch.int64, "I32": torch.int32,
                      "U8": torch.uint8, "BOOL": torch.bool}


def read_safetensors(path):
    """The safetensors format (huggingface/safetensors): an 8-byte little-endian header length, a
    JSON header {name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": ...},
    then the tensors' bytes. -> {name: tensor}."""
    with open(path, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
        data = bytearray(f.read())
    state = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype, (begin, end) = SAFETENSORS_DTYPES[info["dtype"]], info["data_offsets"]
        flat = (torch.frombuffer(data, dtype=dtype, offset=begin,
                                 count=(end - begin) // dtype.itemsize) if end > begin
                else torch.empty(0, dtype=dtype))
        state[name] = flat.reshape(info["shape"])
    return state


def read_weights(path):
    """A state dict of public weights: a .safetensors file, or a torch file holding the state dict
    bare or under "model" (MASt3R's, beside its pickled argparse.Namespace of arguments)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--pretrained {path}: no such file")
    try:
        if path.suffix == ".safetensors":
            state = read_safetensors(path)
        else:
            with torch.serialization.safe_globals([argparse.Namespace]):
                state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated or foreign file
        raise ValueError(f"--pretrained {path}: not a readable weights file "
                         f"({type(err).__name__}: {str(err).splitlines()[0][:120]})") from None
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"--pretrained {path}: expected a state dict of tensors")
    return state


def load_pretrained(path, model, log=print):
    """Load public VGGT-1B (arch "vggt") or MASt3R (arch "croco") weights into `model` by the
    paper's rules (pretrained_part), printing every key: loaded, reshaped or mapped
    (pretrained_tensor), skipped, and this model's new parameters. A key it cannot map, a shape
    that does not fit, or a parameter of the pretrained part the file lacks is refused
    (ValueError) by name, before any weight changes. Returns the names of the loaded ones."""
    arch, layout = model.config.arch, "mast3r" if model.config.arch == "croco" else "vggt"
    params, state = dict(model.named_parameters()), read_weights(path)
    loaded, lines = {}, []
    for key, tensor in state.items():
        ours = pretrained_key(key, layout)
        if ours is not None and ours.startswith(SKIP):
            lines.append(f"  skipped  {key}: {ours[len(SKIP):]}")
            continue
        if ours not in params or not pretrained_part(ours, arch) or ours in loaded:
            raise ValueError(f"--pretrained {path}: key {key!r} has no place in this {layout} "
                             f"model" + (f" (it would be {ours})" if ours else ""))
        value, note = pretrained_tensor(ours, tensor, params[ours], model.config.image_size,
                                        layout)
        if value is None:
            raise ValueError(f"--pretrained {path}: key {key!r} has shape "
                             f"{tuple(tensor.shape)}, this model's {ours} "
                             f"{tuple(params[ours].shape)}")
        loaded[ours] = value
        lines.append(f"  {note}: {key} -> {ours}")
    expected = [n for n, p in params.items() if pretrained_part(n, arch) and p.numel()]
    missing = [n for n in expected if n not in loaded]
    if missing:
        raise ValueError(f"--pretrained {path}: no weights for {missing[0]} (nor for "
                         f"{len(missing) - 1} more of the {layout} weights' part)")
    with torch.no_grad():
        for name, value in loaded.items():
            params[name].copy_(value)
    new = [n for n, p in params.items() if n not in loaded and p.numel()]
    lines += [f"  new      {n} (trained at the full learning rate)" for n in new]
    for line in lines:
        log(line)
    log(f"--pretrained {path}: {len(loaded)} tensors loaded, {len(state) - len(loaded)} skipped, "
        f"{len(new)} new")
    return set(loaded)


def optimizer_groups(model, cfg):
    """AdamW's parameter groups: all parameters in one, or with --pretrained the public weights'
    (pretrained_part) at lr_scale = pretrained_lr beside the new ones at 1 (the authors' code)."""
    if not cfg.pretrained:
        return [{"params": list(model.parameters())}]
    arch = model.config.arch
    named = list(model.named_parameters())
    return [{"params": [p for n, p in named if not pretrained_part(n, arch)], "lr_scale": 1.0},
            {"params": [p for n, p in named if pretrained_part(n, arch)],
             "lr_scale": cfg.pretrained_lr}]


# ----------------------------------------------------------------------------- LPIPS (Eq. 5)

VGG16_FILE = "vgg16-397923af.pth"  # torchvision's ImageNet VGG16, its name in the torch hub cache
LPIPS_LIN_FILE = "lpips_vgg_v0.1.pth"  # the lpips package's weights/v0.1/vgg.pth, renamed
VGG16_LAYERS = (64, 64, "pool", 128, 128, "pool", 256, 256, 256, "pool",
                512, 512, 512, "pool", 512, 512, 512)  # VGG16 "D" up to conv5_3 (Simonyan 2015)
LPIPS_TAPS = (3, 8, 15, 22, 29)  # `features` indices of relu1_2, 2_2, 3_3, 4_3 and 5_3
LPIPS_CHANNELS = (64, 128, 256, 512, 512)  # VGG16 width at each tap


def vgg16_features():
    """VGG16 conv layers up to relu5_3 with torchvision's indices (features.0 ... features.28)."""
    layers, c_in = [], 3
    for c in VGG16_LAYERS:
        if c == "pool":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c_in, c, 3, padding=1), nn.ReLU()]
            c_in = c
    return nn.Sequential(*layers)


def lpips_package_weights():
    """weights/v0.1/vgg.pth of an installed `lpips` package, located without importing it."""
    spec = importlib.util.find_spec("lpips")
    if spec is None or spec.origin is None:
        return None
    return Path(spec.origin).parent / "weights" / "v0.1" / "vgg.pth"


def find_lpips_weights(vgg_path=None, lin_path=None):
    """Locate the two LPIPS weight files. Returns (vgg_file, lin_file, reason); reason is '' when
    both exist, else one sentence saying what is missing and which flags supply it.

    vgg_path: torchvision's VGG16 file, or a folder holding VGG16_FILE and LPIPS_LIN_FILE (or
    the lpips package's name for it, vgg.pth). lin_path: the LPIPS v0.1 lin-layer file. Without
    paths the torch hub cache is searched (torch.hub.get_dir()/checkpoints, which honours
    TORCH_HOME), and for the lin layers also an installed `lpips` package. A path given but
    absent is an error.
    """
    for flag, p in (("--lpips-vgg", vgg_path), ("--lpips-lin", lin_path)):
        if p and not Path(p).exists():
            raise FileNotFoundError(f"{flag} {p}: no such file or folder")
    hub = Path(torch.hub.get_dir()) / "checkpoints"
    if vgg_path and Path(vgg_path).is_dir():  # one folder holding both files
        folder = Path(vgg_path)
        vgg_candidates = [folder / VGG16_FILE]
        lin_candidates = [folder / LPIPS_LIN_FILE, folder / "vgg.pth"]
    else:
        vgg_candidates = [Path(vgg_path) if vgg_path else hub / VGG16_FILE]
        lin_candidates = [hub / LPIPS_LIN_FILE, lpips_package_weights()]
    if lin_path:
        lin_candidates = [Path(lin_path)]
    lin_candidates = [p for p in lin_candidates if p is not None]
    vgg_file = next((p for p in vgg_candidates if p.is_file()), None)
    lin_file = next((p for p in lin_candidates if p.is_file()), None)
    missing = [what for what, found in (("VGG16", vgg_file), ("LPIPS lin", lin_file)) if not found]
    if not missing:
        return vgg_file, lin_file, ""
    return vgg_file, lin_file, (
        f"LPIPS unavailable: no {' or '.join(missing)} weights in {hub}; pass --lpips-vgg "
        f"{VGG16_FILE} (torchvision's) and --lpips-lin vgg.pth (the lpips package's), or "
        f"--lpips-vgg FOLDER holding both")


class LPIPS(nn.Module):
    """LPIPS v0.1 distance with a VGG16 trunk (Zhang et al. 2018), frozen and differentiable.

    Images in [0, 1] go to [-1, 1], are shifted and scaled by the LPIPS constants and pass through
    VGG16 up to relu5_3. At the five taps the features are unit-normalised over channels, their
    squared difference is weighted per channel by a learned 1x1 conv (the "lin" layers) and
    averaged over space; the five numbers are summed. Needs H, W >= 16 (four poolings).
    """

    def __init__(self):
        super().__init__()
        self.features = vgg16_features()
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, 1, bias=False) for c in LPIPS_CHANNELS)
        # ScalingLayer of LPIPS v0.1: the ImageNet mean/std expressed for inputs in [-1, 1]
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1),
                             persistent=False)
        self.requires_grad_(False)
        self.eval()

    @classmethod
    def load(cls, vgg_path=None, lin_path=None):
        """The LPIPS module with pretrained weights, or None when they are absent (the reason:
        find_lpips_weights(vgg_path, lin_path)[2]). Never a module with made-up weights."""
        vgg_file, lin_file, reason = find_lpips_weights(vgg_path, lin_path)
        if reason:
            return None
        module = cls()
        module.load_weights(vgg_file, lin_file)
        return module

    def load_weights(self, vgg_file, lin_file):
        """Load torchvision-format VGG16 (features.N.weight/bias) and lpips-format lin layers
        (linI.model.1.weight, (1, C, 1, 1)); torch.load with weights_only=True runs no code."""
        vgg = torch.load(vgg_file, map_location="cpu", weights_only=True)
        lin = torch.load(lin_file, map_location="cpu", weights_only=True)
        features = {k[len("features."):]: v for k, v in vgg.items() if k.startswith("features.")}
        lins = {f"{i}.weight": lin.get(f"lin{i}.model.1.weight") for i in range(len(self.lins))}
        try:
            self.features.load_state_dict(features)
        except RuntimeError as e:
            raise ValueError(f"{vgg_file}: expected torchvision VGG16 weights: {e}") from None
        if any(v is None for v in lins.values()):
            raise ValueError(f"{lin_file}: expected lpips keys lin0.model.1.weight ... lin4, "
                             f"got {sorted(lin)[:6]}")
        try:
            self.lins.load_state_dict(lins)
        except RuntimeError as e:
            raise ValueError(f"{lin_file}: lin-layer shapes do not match VGG16: {e}") from None

    def forward(self, pred, target):
        """pred, target: (..., 3, H, W) in [0, 1], H, W >= 16. Returns the distance (...)."""
        if pred.shape != target.shape or pred.dim() < 3 or min(pred.shape[-2:]) < 16:
            raise ValueError(f"pred, target: expected two images (..., 3, H >= 16, W >= 16) of "
                             f"one shape, got {tuple(pred.shape)} and {tuple(target.shape)}")
        lead, (H, W) = pred.shape[:-3], pred.shape[-2:]
        x = torch.cat([pred.reshape(-1, 3, H, W), target.reshape(-1, 3, H, W)])  # (2B, 3, H, W)
        x = ((2 * x - 1) - self.shift) / self.scale
        lin_at = dict(zip(LPIPS_TAPS, self.lins))
        distance = 0
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in lin_at:
                # unit length over channels; vector_norm's gradient is 0, not NaN, at zero
                f = x / (torch.linalg.vector_norm(x, dim=1, keepdim=True) + 1e-10)
                f_pred, f_target = f.chunk(2)  # (B, C, h, w) each
                distance = distance + lin_at[i]((f_pred - f_target).square()).mean(dim=(1, 2, 3))
        return distance.reshape(lead)


def load_lpips(cfg, rank):
    """(LPIPS module or None, cfg with the lpips_weight actually used). Without weights the run
    trains on the MSE alone, says so loudly once, and records lpips_weight = 0."""
    if cfg.lpips_weight == 0:
        return None, cfg
    lpips = LPIPS.load(cfg.lpips_vgg or None, cfg.lpips_lin or None)
    if lpips is None:
        if rank == 0:
            reason = find_lpips_weights(cfg.lpips_vgg or None, cfg.lpips_lin or None)[2]
            print(f"WARNING: {reason}. This run trains on the MSE alone (lpips_weight "
                  f"{cfg.lpips_weight} -> 0, as its checkpoint records).", flush=True)
        return None, dataclasses.replace(cfg, lpips_weight=0.0)
    return lpips, cfg


# ----------------------------------------------------------------------------- the method's step

def render_targets(out, n_context, image_size):
    """The paper's Eq. 3: the context Gaussians of a NAS3ROutput rendered into its target views
    (n_context..) with the targets' *predicted* cameras, w2c = inv(c2w) and K. Every gradient of
    the photometric loss reaches the network through this render (render.py).
    -> render.RenderOutput with color (B, Vt, H, W, 3), depth and alpha (B, Vt, H, W)."""
    w2c = render.invert_rigid(out.c2w[:, n_context:])  # (B, Vt, 4, 4)
    return render.rasterize(out.means, out.quats, out.scales, out.opacities, out.sh,
                            w2c, out.K[:, n_context:], image_size)


def photometric_loss(color, target, lpips, cfg):
    """Eq. 4-5: MSE + gamma LPIPS, averaged over the target views. color (B, Vt, H, W, 3) the
    renders, target (B, Vt, 3, H, W) the real images. Returns (loss, mse) as 0-dim tensors."""
    pred = color.permute(0, 1, 4, 2, 3)  # (B, Vt, 3, H, W)
    mse = F.mse_loss(pred, target)
    if lpips is None:
        return mse, mse
    return mse + cfg.lpips_weight * lpips(pred, target).mean(), mse


def scene_scale(points, valid):
    """Mean distance from view 0's camera centre of the valid points (B, ..., 3) of each scene
    -> (B,): the scale that a self-supervised reconstruction leaves free."""
    distance = points.norm(dim=-1) * valid  # (B, ...)
    return distance.flatten(1).sum(1) / valid.flatten(1).sum(1).clamp_min(1)


def supervised_loss(out, batch):
    """The supervised fine-tuning terms of the paper's BlendedMVS table, on data with ground truth,
    in view 0's frame: (point maps, rotation, translation), each a 0-dim tensor.

    point maps: the mean distance between the predicted and the true context points, each divided
    by its own mean distance from view 0's centre (scene_scale: the self-supervised model's scale is
    arbitrary, so only the shape is compared); 0 where the data has no depth. rotation: the mean
    geodesic angle (radians) between every view's predicted and true rotation relative to view 0.
    translation: the mean distance between the predicted and true camera centres, each divided by
    the same scale (the context cameras' mean distance from view 0 where there is no depth)."""
    if batch.c2w is None:
        raise ValueError(f"--supervised: scenes {batch.names} have no ground-truth cameras")
    n = batch.n_context
    gt_c2w = batch.c2w.to(out.c2w)  # (B, V, 4, 4), relative to view 0 like the prediction
    B, Vc, H, W = out.depth.shape
    pred = out.means.view(B, Vc, H, W, 3)
    if batch.depth is not None:
        depth = batch.depth[:, :n].to(pred)
        valid = torch.isfinite(depth) & (depth > 0)  # (B, Vc, H, W)
        gt = nas3r.lift_depth(torch.where(valid, depth, 0.0), batch.K[:, :n].to(pred),
                              gt_c2w[:, :n])  # (B, Vc, H, W, 3)
        s_pred, s_gt = scene_scale(pred, valid), scene_scale(gt, valid)  # (B,) each
        rescale = lambda x, s: x / s.view(-1, *[1] * (x.dim() - 1))  # noqa: E731
        points = (rescale(pred, s_pred) - rescale(gt, s_gt)).norm(dim=-1)[valid].mean()
    else:
        ones = torch.ones(B, n - 1, dtype=torch.bool, device=pred.device)
        s_pred = scene_scale(out.c2w[:, 1:n, :3, 3], ones)
        s_gt = scene_scale(gt_c2w[:, 1:n, :3, 3], ones)
        points = pred.new_zeros(())
    R, R_gt = out.c2w[:, 1:, :3, :3], gt_c2w[:, 1:, :3, :3]  # (B, V - 1, 3, 3)
    # the geodesic angle from |R - R_gt|_F = 2 sqrt(2) sin(angle / 2): exact at 0, smooth there
    chord = torch.linalg.vector_norm(R - R_gt, dim=(-2, -1)) / 8 ** 0.5  # (B, V - 1)
    rotation = 2 * torch.asin(chord.clamp(max=1)).mean()
    t, t_gt = out.c2w[:, 1:, :3, 3], gt_c2w[:, 1:, :3, 3]  # (B, V - 1, 3)
    translation = (t / s_pred.clamp_min(1e-6)[:, None, None]
                   - t_gt / s_gt.clamp_min(1e-6)[:, None, None]).norm(dim=-1).mean()
    return points, rotation, translation


SUPERVISED_WEIGHTS = (1.0, 0.1, 0.01)  # point maps, rotation, translation (the paper)


def predict(model, images, n_context, K=None):
    """The model's NAS3ROutput (a DDP-wrapped one too); the given K reaches only a NAS3R-I model,
    the uncalibrated one predicts its own; with n_context = V every view is a context view."""
    net = getattr(model, "module", model)  # inside DDP or not
    K = K if net.config.known_intrinsics else None
    if images.shape[1] == n_context:
        return net.reconstruct(images, K)
    return model(images, n_context=n_context, intrinsics=K)


def guard_and_clip(params, cfg):
    """The authors' step guard: (ok, grad norm). Not ok when a gradient is non-finite or an
    element exceeds cfg.grad_skip; the gradients are then dropped. Else clip to cfg.grad_clip."""
    grads = [p.grad for p in params if p.grad is not None and p.grad.numel()]
    worst = torch.stack([g.abs().max() for g in grads]).max()  # NaN propagates through max
    if not torch.isfinite(worst) or worst > cfg.grad_skip:
        for p in params:
            p.grad = None
        return False, float("nan")
    norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    return True, norm.item()


def train_step(model, optimizer, batch, lpips, cfg, step):
    """One optimiser step of the method on one batch. Returns a dict of float statistics. With
    beyond_paper's flow cameras, the flow network's own loss is added (and is all there is in the
    first cfg.flow_warmup steps); each part's gradients are guarded and clipped on their own, and
    grad_norm is the first part's: the rest of the model's, or the flow's in its warm-up."""
    for group in optimizer.param_groups:  # --pretrained: its part at lr_scale (optimizer_groups)
        group["lr"] = lr_at(step, cfg) * group.get("lr_scale", 1.0)
    flow_net = getattr(unwrap(model), "flow", None)
    loss, stats = 0.0, {"psnr": float("nan")}
    if flow_net is not None:  # beyond the paper: the flow network behind the cameras
        loss, flows = beyond_paper.flow_loss(flow_net, batch.images)
        stats["flow_loss"] = loss.item()
    if flow_net is None or step >= cfg.flow_warmup:
        out = predict(model, batch.images, batch.n_context, batch.K)
        if cfg.oracle:  # a diagnostic: one half from the ground truth
            out = beyond_paper.with_truth(out, batch, cfg.oracle)
        rendered = render_targets(out, batch.n_context, tuple(batch.images.shape[-2:]))
        photometric, mse = photometric_loss(rendered.color, batch.images[:, batch.n_context:],
                                            lpips, cfg)
        loss = loss + photometric
        if cfg.supervised:  # fine-tuning: the ground truth's terms beside the photometric loss
            terms = supervised_loss(out, batch)
            loss = loss + sum(w * term for w, term in zip(SUPERVISED_WEIGHTS, terms))
        stats["psnr"] = -10 * math.log10(max(mse.item(), 1e-10))
        if cfg.flow_depth:  # beyond the paper: the depth against the flow network's matches
            net = unwrap(model)
            middle = ((net.config.near + net.config.far) / 2 if net.tiny.flow_scale_from_depth
                      else None)  # the depth's sigmoid is steepest there
            term = beyond_paper.flow_depth_loss(flows, out.depth, out.K, out.c2w, middle,
                                                cfg.flow_depth_log)
            loss, stats["flow_depth_loss"] = loss + cfg.flow_depth * term, term.item()
        if cfg.warp_depth:  # beyond the paper: the depth's inverse warp into the other views
            term = beyond_paper.warp_depth_loss(batch.images, out.depth, out.K, out.c2w)
            loss, stats["warp_depth_loss"] = loss + cfg.warp_depth * term, term.item()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    flow_params = list(flow_net.parameters()) if flow_net is not None else []
    in_flow = {id(p) for p in flow_params}  # a list keeps the order (a set's is by address)
    parts = [[p for p in model.parameters() if p.requires_grad and id(p) not in in_flow],
             flow_params]
    results = [guard_and_clip(params, cfg) for params in parts if any(p.grad is not None
                                                                      for p in params)]
    if any(ok for ok, _ in results):
        optimizer.step()
    return {**stats, "loss": loss.item(), "grad_norm": results[0][1],
            "skipped": not all(ok for ok, _ in results)}


def lr_at(step, cfg):
    """Linear warm-up from lr * warmup_start, then cosine to lr * min_lr_ratio at max_steps."""
    if step < cfg.warmup_steps:
        a = step / cfg.warmup_steps
        return cfg.lr * (cfg.warmup_start + a * (1 - cfg.warmup_start))
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.max_steps - cfg.warmup_steps))
    cosine = 0.5 * (1 + math.cos(math.pi * progress))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * cosine)


# ----------------------------------------------------------------------------- set-up

def setup_device(cfg):
    """(rank, world_size, device). Under torchrun: one process per GPU with NCCL, gloo on CPU."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if cfg.device != "auto":
        device = torch.device(cfg.device)
    elif torch.cuda.is_available():
        device = torch.device("cuda", local_rank)
    elif torch.backends.mps.is_available():
        device = torch.device("mps")
    else:
        device = torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world_size > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    cores = os.cpu_count() or 1
    torch.set_num_threads(cfg.threads or max(1, cores // world_size))
    return rank, world_size, device


def make_sampler(cfg):
    """The view sampler: a curriculum of data.CURRICULA, or "none" (its final gaps throughout)."""
    name = "procedural" if cfg.curriculum == "none" else cfg.curriculum
    if name not in data.CURRICULA:
        raise ValueError(f"--curriculum: expected 'none' or one of {sorted(data.CURRICULA)}, "
                         f"got {cfg.curriculum!r}")
    base = data.CURRICULA[name]
    sampler = dataclasses.replace(base, n_context=cfg.n_context, n_target=cfg.n_target)
    if cfg.curriculum == "none":
        return dataclasses.replace(sampler, gap_min_start=base.gap_min_end,
                                   gap_max_start=base.gap_max_end, ramp_steps=0)
    return dataclasses.replace(sampler, ramp_steps=cfg.ramp_steps or base.ramp_steps)


def make_datasets(cfg, image_size):
    """The training source: procedural scenes or a folder of pixelSplat chunks."""
    if cfg.data == "procedural":
        return data.ProceduralDataset("train", kind=cfg.scene_kind, image_size=image_size,
                                      config=data.SCENE_CONFIGS[cfg.train_scenes])
    root = Path(cfg.data)
    if not (root / "train").is_dir():
        raise FileNotFoundError(f"--data {root}: expected a folder of pixelSplat chunks "
                                f"({root}/train/*.torch and index.json)")
    return data.ChunkDataset(root, "train", image_size=image_size)


# ----------------------------------------------------------------------------- checkpoints

def save_checkpoint(path, model, optimizer, stream, step, history, cfgs):
    """Write atomically: a temporary file beside the target, then os.replace (a crash mid-write
    leaves the previous checkpoint intact). Loadable with torch.load(weights_only=True).
    cfgs: (TrainConfig, NAS3RConfig, TinyScaleConfig), stored as dicts."""
    train_cfg, model_cfg, tiny = cfgs
    state = {"model": unwrap(model).state_dict(), "optimizer": optimizer.state_dict(),
             "step": step, "stream": stream.state_dict(), "history": history,
             "train_config": dataclasses.asdict(train_cfg),
             "model_config": dataclasses.asdict(model_cfg),
             "tiny_scale_config": dataclasses.asdict(tiny),
             "rng": {"torch": torch.get_rng_state(), "python": list(random.getstate()[1])}}
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def read_checkpoint(path, flag="--ckpt"):
    """torch.load a checkpoint (no code runs: weights_only), or one clear error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{flag} {path}: no checkpoint file there")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated or foreign file: torch's zip and unpickling errors
        raise ValueError(f"{flag} {path}: not a readable checkpoint "
                         f"({type(err).__name__}: {str(err).splitlines()[0][:120]})") from None
    missing = [k for k in ("model", "model_config")
               if not isinstance(state, dict) or k not in state]
    if missing:
        raise ValueError(f"{flag} {path}: not a train.py checkpoint (no {', '.join(missing)})")
    return state


def saved_measures(state):
    """A checkpoint's tiny-scale measures, those added since it was written at their defaults."""
    return {**dataclasses.asdict(beyond_paper.TinyScaleConfig()),
            **state.get("tiny_scale_config", {})}


def load_checkpoint(path, model, optimizer, stream, cfgs):
    """Restore a run in place; returns (step, history)."""
    state = read_checkpoint(path, "--resume")
    _, model_cfg, tiny = cfgs
    if (state["model_config"] != dataclasses.asdict(model_cfg)
            or saved_measures(state) != dataclasses.asdict(tiny)):
        raise ValueError(f"--resume: {path} was trained with another model configuration; "
                         f"pass the same flags, or another --out-dir")
    unwrap(model).load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    stream.load_state_dict(state["stream"])
    torch.set_rng_state(state["rng"]["torch"])
    random.setstate((3, tuple(state["rng"]["python"]), None))  # (version, Mersenne state, gauss)
    return state["step"], state["history"]


def init_weights(path, model, cfgs):
    """Load a checkpoint's weights into a new run's model (--init): its model configuration must
    be this run's, but for the tiny-scale measures that hold no weights (WEIGHTLESS_MEASURES)."""
    state = read_checkpoint(path, "--init")
    _, model_cfg, tiny = cfgs
    weighted = lambda measures: {k: v for k, v in measures.items()  # noqa: E731
                                 if k not in beyond_paper.WEIGHTLESS_MEASURES}
    if (state["model_config"] != dataclasses.asdict(model_cfg)
            or weighted(saved_measures(state)) != weighted(dataclasses.asdict(tiny))):
        raise ValueError(f"--init {path}: trained with another model configuration; pass the "
                         f"flags it was trained with")
    model.load_state_dict(state["model"])


def unwrap(model):
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


# ----------------------------------------------------------------------------- pictures

def save_curves(history, path):
    """Training loss and PSNR; validation PSNR, pose AUC@20 and rotation error, and depth
    correlation and abs-rel of the network alone, beside their baselines (PNG). Drawn on a bare
    matplotlib Figure, so a notebook's plotting backend is left alone."""
    from matplotlib.figure import Figure
    train = [h for h in history if "loss" in h]
    val = [h for h in history if "val" in h]
    fig = Figure(figsize=(19, 4.2))
    axes = fig.subplots(1, 4)
    axes[0].semilogy([h["step"] for h in train], [h["loss"] for h in train])
    axes[0].set(title="training loss", xlabel="step")
    axes[1].plot([h["step"] for h in train], [h["psnr"] for h in train], label="train targets")
    curves = {1: (("psnr", "validation scenes", "o-"),
                  ("psnr_baseline", "copy nearest context", "--")),
              2: (("auc@20", "network AUC@20", "o-"),
                  ("auc@20_baseline", "pose prior AUC@20", "--"),
                  ("rot_err", "median rot. err (deg)", "s-")),
              3: (("depth_corr", "network depth corr.", "o-"),
                  ("abs_rel", "network abs-rel", "s-"),
                  ("abs_rel_baseline", "constant depth abs-rel", "--"))}
    for i, rows in curves.items():
        for key, label, style in rows:
            points = [(h["step"], h["val"][key]) for h in val if h["val"].get(key) is not None]
            if points:
                axes[i].plot(*zip(*points), style, label=label)
        if axes[i].lines:
            axes[i].legend()
    axes[1].set(title="target PSNR (dB)", xlabel="step")
    axes[2].set(title="validation pose, the network alone", xlabel="step")
    axes[3].set(title="validation depth, the network alone", xlabel="step")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def save_image_grid(path, panels, columns, rows=None, title=None):
    """A labelled grid of images (PNG), each panel about 280 px wide: panels[r][c] (H, W, 3)
    arrays in [0, 1] (nearest-neighbour upscaled), columns and rows their titles."""
    from matplotlib.figure import Figure
    n_rows, n_cols = len(panels), len(panels[0])
    h, w = panels[0][0].shape[:2]
    fig = Figure(figsize=(2.8 * n_cols, 2.8 * n_rows * h / w + (0.5 if title else 0.2)),
                 layout="constrained")
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for r, row in enumerate(panels):
        for c, image in enumerate(row):
            axes[r][c].imshow(image.clip(0, 1), interpolation="nearest")
            axes[r][c].set_xticks([])
            axes[r][c].set_yticks([])
            if r == 0:
                axes[r][c].set_title(columns[c], fontsize=11)
        if rows:
            axes[r][0].set_ylabel(rows[r], fontsize=10)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=100)


@torch.no_grad()
def save_strip(path, model, batch):
    """render | target | rendered depth of the first target of up to 4 scenes (PNG)."""
    model.eval()
    out = predict(model, batch.images, batch.n_context, batch.K)
    rendered = render_targets(out, batch.n_context, tuple(batch.images.shape[-2:]))
    model.train()
    panels = []
    for b in range(min(4, batch.images.shape[0])):
        depth = rendered.normalized_depth()[b, 0]  # (H, W) depth of the visible surface
        d = ((depth - depth.min()) / (depth.max() - depth.min() + 1e-8)).cpu().numpy()
        panels.append([rendered.color[b, 0].cpu().numpy(),
                       batch.images[b, batch.n_context].permute(1, 2, 0).cpu().numpy(),
                       d[..., None].repeat(3, -1)])
    save_image_grid(path, panels, ["render, predicted camera", "target", "rendered depth"],
                    [f"scene {n}" for n in batch.names[:len(panels)]],
                    "training scenes: the first target of each")


# ----------------------------------------------------------------------------- validation

VAL_KEYS = {"psnr": ("network", "psnr"), "psnr_baseline": ("baseline", "psnr"),
            "auc@10": ("network", "auc@10"), "auc@20": ("network", "auc@20"),
            "auc@10_baseline": ("baseline", "auc@10"), "auc@20_baseline": ("baseline", "auc@20"),
            "rot_err": ("network", "rot_err_median"), "abs_rel": ("network", "abs_rel"),
            "abs_rel_baseline": ("baseline", "abs_rel"), "depth_corr": ("network", "depth_corr")}


def validate(ckpt_path, cfg, step):
    """eval.py on the checkpoint just written, in a process of its own: the network alone on
    cfg.val_scenes procedural "val" scenes (or a chunk folder's test split) beside the
    baselines. Returns the flat numbers of VAL_KEYS."""
    out_dir = Path(cfg.out_dir) / "val" / f"step_{step:07d}"
    split = "val" if cfg.data == "procedural" else "test"
    cmd = [sys.executable, str(Path(__file__).with_name("eval.py")), "--ckpt", str(ckpt_path),
           "--split", split, "--max-scenes", str(cfg.val_scenes), "--n-figures", "0",
           "--out", str(out_dir), "--overwrite", "true", "--quiet", "true",
           "--threads", str(torch.get_num_threads())]
    if cfg.lpips_vgg or cfg.lpips_lin:
        cmd += ["--lpips-vgg", cfg.lpips_vgg, "--lpips-lin", cfg.lpips_lin]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as job:
        for line in job.stdout:  # eval.py's progress lines, with the time left
            print(f"val {step:6d} | {line.strip()}", flush=True)
        error = job.stderr.read()
    if job.returncode != 0:
        raise RuntimeError(f"validation at step {step} failed: {error.strip()[-500:]}")
    metrics = json.loads((out_dir / "metrics.json").read_text())
    return {key: metrics[side].get(name) for key, (side, name) in VAL_KEYS.items()}


def format_val(step, v):
    fmt = lambda x: "  n/a" if x is None else f"{x:5.1f}"  # noqa: E731
    rel = lambda x: " n/a" if x is None else f"{x:.3f}"  # noqa: E731
    return (f"val {step:6d} | network alone: psnr {fmt(v['psnr'])} (copy "
            f"{fmt(v['psnr_baseline'])}) | auc@10/20 {fmt(v['auc@10'])}/{fmt(v['auc@20'])} "
            f"(prior {fmt(v['auc@10_baseline'])}/{fmt(v['auc@20_baseline'])}) | rot "
            f"{fmt(v['rot_err'])} deg | abs-rel {rel(v['abs_rel'])} (const "
            f"{rel(v['abs_rel_baseline'])}) | depth corr {rel(v['depth_corr'])}")


# ----------------------------------------------------------------------------- the run

def format_eta(seconds):
    seconds = int(max(0, seconds))
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 \
        else f"{seconds // 60}m{seconds % 60:02d}s"


def time_left(step, end, ms_per_step, flow_warmup=0):
    """The time left at the recent steps' pace: to the end of the run, or, during a flow warm-up,
    to the end of the warm-up, whose steps (the flow network alone) are 3-4 times faster than the
    joint steps after it, so that no single pace holds for both (at the warm-up's last step the
    joint steps' pace is not known yet: the time left to the warm-up's end is 0)."""
    if step <= flow_warmup:
        return f"warm-up ends in {format_eta(ms_per_step * (flow_warmup - step) / 1000)}"
    return f"eta {format_eta(ms_per_step * (end - step) / 1000)}"


def main(argv=None):
    cfg, model_cfg, tiny = parse_args(argv)
    rank, world_size, device = setup_device(cfg)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = (lambda *a: print(*a, flush=True)) if rank == 0 else (lambda *a: None)
    torch.manual_seed(cfg.seed)
    model = beyond_paper.build_model(model_cfg, tiny).to(device)
    optimizer = torch.optim.AdamW(optimizer_groups(model, cfg), lr=cfg.lr,
                                  betas=(cfg.beta1, cfg.beta2), weight_decay=cfg.weight_decay)
    stream = data.TrainStream(make_datasets(cfg, model_cfg.image_size), make_sampler(cfg),
                              cfg.batch_size, cfg.seed, rank, world_size, flip_prob=cfg.flip_prob)
    lpips, cfg = load_lpips(cfg, rank)
    lpips = lpips.to(device) if lpips is not None else None
    step, history = 0, []
    if cfg.init:
        init_weights(cfg.init, model, (cfg, model_cfg, tiny))
        log(f"weights from {cfg.init}")
    if cfg.pretrained and not cfg.resume:  # a resumed run has them in its checkpoint
        load_pretrained(cfg.pretrained, model, log)
    if cfg.resume:
        step, history = load_checkpoint(out_dir / "ckpt.pt", model, optimizer, stream,
                                        (cfg, model_cfg, tiny))
        log(f"resumed from {out_dir / 'ckpt.pt'} at step {step}")
    if world_size > 1:
        # vggt's unused point-map head (point_head) and a lone CroCo view leave weights unused
        unused = model_cfg.point_head or model_cfg.arch == "croco"
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=unused)
    n_params = sum(p.numel() for p in model.parameters())
    log(f"NAS3R {cfg.model}: {n_params / 1e6:.2f} M parameters on {device} x{world_size}, "
        f"{model_cfg.image_size[0]}x{model_cfg.image_size[1]}, batch {cfg.batch_size} x "
        f"{cfg.n_context}+{cfg.n_target} views, steps {step} -> {cfg.max_steps}")
    if tiny.active:
        log(f"beyond the paper (beyond_paper.py): {tiny}")
    if cfg.oracle:
        part = "cameras come" if cfg.oracle == "cameras" else "depth comes"
        log(f"DIAGNOSTIC: the {part} from the ground truth in training (--oracle "
            f"{cfg.oracle}); this is not self-supervised NAS3R")
    run(model, optimizer, stream, lpips, (cfg, model_cfg, tiny), step, history, device, rank, log)
    if world_size > 1:
        log(f"ranks in sync: {ranks_in_sync(model)}")
        # DDP's reducer holds the process group and sits in reference cycles: left to the
        # interpreter's exit, gloo's teardown aborted rank 0 in about 1 run in 10 on a busy CPU
        del model, optimizer
        gc.collect()
        dist.destroy_process_group()


def ranks_in_sync(model):
    """True when every rank holds bit-identical weights (DDP keeps them so; this checks it)."""
    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()]).double()
    stats = torch.stack([flat.sum(), (flat * torch.arange(len(flat), dtype=flat.dtype)).sum()])
    lo, hi = stats.clone(), stats.clone()
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    return bool(torch.equal(lo, hi))


def run(model, optimizer, stream, lpips, cfgs, step, history, device, rank, log):
    """The training loop: steps, log lines, checkpoints, validation and pictures."""
    cfg = cfgs[0]
    out_dir, ckpt = Path(cfg.out_dir), Path(cfg.out_dir) / "ckpt.pt"
    end = min(cfg.max_steps, cfg.stop_step) if cfg.stop_step else cfg.max_steps
    t_start, window, first = time.time(), [], step
    skipped = sum(1 for h in history if h.get("skipped_step"))
    save = lambda: save_checkpoint(ckpt, model, optimizer, stream, step, history, cfgs)  # noqa
    while step < end:
        t0 = time.time()
        stats = train_step(model, optimizer, stream.next(step).to(device), lpips, cfg, step)
        step += 1
        skipped += stats["skipped"]
        if stats["skipped"]:
            history.append({"step": step, "skipped_step": True})
        window.append((stats, time.time() - t0))
        if step % cfg.log_every == 0 or step == end:
            history.append(log_line(step, window, skipped, stream, end, cfg, log))
            window = []
        timed_out = cfg.max_minutes and time.time() - t_start > 60 * cfg.max_minutes
        validating = rank == 0 and cfg.val_every and step % cfg.val_every == 0
        if rank == 0 and (step % cfg.ckpt_every == 0 or step == end or timed_out or validating):
            save()
        if validating:
            log(f"val {step:6d} | the network alone on {cfg.val_scenes} held-out scenes (eval.py)")
            history.append({"step": step, "val": validate(ckpt, cfg, step)})
            log(format_val(step, history[-1]["val"]))
            save()  # the checkpoint's history holds the validation too
        if timed_out:
            log(f"stopping at step {step}: --max-minutes {cfg.max_minutes} reached")
            break
    if rank == 0 and step > first:
        save_curves(history, out_dir / "curves.png")
        save_strip(out_dir / "strip.png", unwrap(model), stream.next(end).to(device))
        (out_dir / "history.json").write_text(json.dumps(history, indent=0))
        log(f"done: {ckpt}, curves.png, strip.png, history.json in {out_dir}")


def log_line(step, window, skipped, stream, end, cfg, log):
    """Print one fixed-format line and return its numbers for the history."""
    kept = [s for s, _ in window if not s["skipped"]] or [window[-1][0]]
    mean = lambda k: sum(s[k] for s in kept) / len(kept)  # noqa: E731
    ms = 1000 * sum(t for _, t in window) / len(window)
    row = {"step": step, "lr": lr_at(step - 1, cfg), "loss": mean("loss"), "psnr": mean("psnr"),
           "grad_norm": mean("grad_norm"), "skipped": skipped, "ms": ms}
    flow = ""
    for key, name in (("flow_loss", "flow loss"), ("flow_depth_loss", "flow depth"),
                      ("warp_depth_loss", "warp depth")):
        if key in kept[0]:
            row[key] = mean(key)
            flow += f"{name} {row[key]:.5f} | "
    left = time_left(step, end, ms, cfg.flow_warmup)
    log(f"step {step:6d}/{end} | lr {row['lr']:.2e} | loss {row['loss']:.5f} | "
        f"psnr {row['psnr']:5.2f} | {flow}gnorm {row['grad_norm']:6.3f} | skipped {skipped} "
        f"(scenes {stream.n_skipped}) | {ms:5.0f} ms/step | {left}")
    return row


def cli(main_fn, argv):
    """Run a command's main; a bad file or value ends in one line on stderr and exit code 1, the
    traceback only with --debug."""
    debug = "--debug" in argv
    try:
        main_fn([a for a in argv if a != "--debug"])
    except (ValueError, OSError, RuntimeError, KeyError) as err:
        if debug:
            raise
        name = Path(sys.argv[0]).name
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        sys.exit(f"{name}: error: {message} (--debug for the traceback)")


if __name__ == "__main__":
    cli(main, sys.argv[1:])
