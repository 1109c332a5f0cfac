"""train.py: NAS3R's self-supervised training, from a CPU demo to the paper's full scale.

    python train.py                                  # tiny preset: procedural rooms, 64^2, CPU
    python train.py --preset tiny --max_steps 2000 --lr 3e-4
    torchrun --nproc_per_node 8 train.py --preset re10k --data /data/re10k

One step (NAS3R Sec. 3, DESIGN.md sec. 5):
  1. a batch of scenes, each with n_context context views and n_target target views, the frame
     gap between the outer context views drawn from a curriculum that widens with the step;
  2. the model sees all views, predicts every view's camera and the context views' depth and
     Gaussians (targets never influence the context outputs: masked attention);
  3. the context Gaussians are rendered into the targets with the targets' *predicted* cameras;
  4. loss = MSE + gamma LPIPS against the real target images: the only signal. No pose, depth
     or intrinsics ground truth is used; they are read only by validation (procedural runs:
     the "val" scenes, never the test scenes of eval.py). Optional terms, off by default (the
     README has their measures): an SSIM stand-in for LPIPS; the MSE at coarser scales too
     (multiscale_mse); each context view rendered alone into the targets (per_context_loss) or
     into the other context views (cross_context_loss); the plane sweep's matching score of
     the context cameras (match_loss); edge-aware depth smoothness (smoothness_loss); and
     self-distillation of the camera head towards its own cameras refined by photometric
     bundle adjustment (distill_loss, distill_render);
  5. AdamW step with the step guards of the authors' code: skip a step whose gradients are
     non-finite or have an element above grad_skip, else clip the gradient norm to grad_clip.

Configuration is the TrainConfig dataclass below; every field (and every NAS3RConfig field of
the model) is a command-line flag. Presets sit side by side in PRESETS. Checkpoints are written
atomically to out_dir/ckpt.pt and --resume continues exactly where the run stopped.
Shapes and camera conventions are those of render.py's docstring.
"""
import argparse
import dataclasses
import gc
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path

import torch
import torch.distributed as dist
import torch.nn.functional as F

import data
import eval as evaluation
import nas3r
import render


# ----------------------------------------------------------------------------- configuration

@dataclass
class TrainConfig:
    """One training run. The defaults are the tiny preset (procedural rooms on a 2-core CPU)."""
    model: str = "tiny"              # NAS3R preset (nas3r.PRESETS); its fields are flags too
    # data
    data: str = "procedural"         # "procedural", or a pixelSplat chunk root (train/, test/)
    scene_kind: str = "room"         # procedural scenes: "room", "turntable" or "mixed"
    n_context: int = 2               # context views per sample (paper: 2; up to 10)
    n_target: int = 1                # target views per sample
    curriculum: str = "procedural"   # frame-gap curriculum (data.CURRICULA) or "none": final gaps
    ramp_steps: int = 0              # curriculum ramp length in steps; 0: the curriculum's own
    flip_prob: float = 0.5           # chance of a horizontal mirror per scene
    # optimisation (AdamW and schedule of the authors' code)
    batch_size: int = 4              # scenes per step, per process
    max_steps: int = 1000            # optimiser steps; also the end of the cosine schedule (tiny:
    #                                  pose and depth were best early in 4,000; README)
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
    lpips_weight: float = 0.05       # gamma of MSE + gamma LPIPS (paper 0.05); 0 when no weights
    lpips_dir: str = ""              # folder with VGG16 + LPIPS weights ("" : torch hub cache)
    ssim_weight: float = 0.0         # weight of (1 - SSIM), a stand-in where LPIPS is absent
    loss_scales: int = 1             # > 1: add the MSE of render and target average-pooled by
    #                                  2, 4, ... (this many scales in all; multiscale_mse); 1:
    #                                  full resolution only (the paper)
    per_context_weight: float = 0.0  # weight of each context view rendered alone into the
    #                                  targets (per_context_loss); 0: the paper's joint render only
    match_weight: float = 0.0        # weight of the context views' plane-sweep matching term
    #                                  (match_loss; needs depth_sweep); 0: off (the paper)
    cross_context_weight: float = 0.0  # weight of the context views rendered into each other
    #                                  (cross_context_loss); 0: off (the paper)
    smooth_weight: float = 0.0       # weight of the edge-aware smoothness of the context views'
    #                                  inverse depth (smoothness_loss, Monodepth2: 1e-3); 0: off
    distill_steps: int = 0           # > 0: refine the head's cameras by this many steps of
    #                                  nas3r.refine_poses (no gradient) every step and pull the
    #                                  head towards them (distill_loss); 0: off (the paper)
    distill_weight: float = 1.0      # weight of distill_loss (with distill_steps)
    distill_render: bool = False     # with distill_steps: render the targets and lift the
    #                                  context depth with the refined cameras instead of the
    #                                  head's (its poses then learn from distill_loss alone)
    # bookkeeping
    seed: int = 0                    # model init and data stream
    out_dir: str = "runs/tiny"       # checkpoint, curves, strips
    resume: bool = False             # continue from out_dir/ckpt.pt
    log_every: int = 100             # steps between log lines
    val_every: int = 500             # steps between validations on held-out scenes; 0: never
    val_scenes: int = 24             # procedural "val" scenes per validation (not the test ones)
    ckpt_every: int = 500            # steps between checkpoints
    device: str = "auto"             # "auto" (cuda, mps, cpu) or a torch device string
    threads: int = 0                 # CPU threads per process; 0: cores / processes


# The paper's full-scale runs beside the CPU demo: (TrainConfig, NAS3RConfig overrides).
def _paper_run(name, **fields):
    """A full-scale run with the authors' schedule: paper curriculum, 2000 warm-up steps."""
    base = dict(model="vggt", data="data/re10k", curriculum="paper", batch_size=10,
                max_steps=400_000, max_minutes=0.0, lr=1e-4, warmup_steps=2000, log_every=100,
                val_every=10_000, ckpt_every=5000, out_dir=f"runs/{name}")
    return TrainConfig(**{**base, **fields})


GPU = {"grad_checkpoint": True, "bf16": True}
PRESETS = {
    "tiny": (TrainConfig(), {}),
    "re10k": (_paper_run("re10k"), GPU),
    "re10k_mast3r": (_paper_run("re10k_mast3r", model="mast3r", ramp_steps=150_000,
                                batch_size=16, max_steps=300_000, lr=5e-5), GPU),
    "dl3dv": (_paper_run("dl3dv", data="data/dl3dv"), GPU),
    "re10k_10view": (_paper_run("re10k_10view", n_context=10, batch_size=2), GPU),
    "re10k_intrinsics": (_paper_run("re10k_intrinsics"), {**GPU, "known_intrinsics": True}),
}


# ----------------------------------------------------------------------------- command line

def _parse_bool(text):
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parser_for(default, optional=False):
    """A string -> value parser with the type of a dataclass field's default; optional (an
    Optional[float] field of NAS3RConfig) also takes "none"."""
    if optional or default is None:
        return lambda text: None if text.lower() == "none" else float(text)
    if isinstance(default, bool):
        return _parse_bool
    if isinstance(default, tuple):
        kind = type(default[0]) if default else int
        return lambda text: tuple(kind(x) for x in text.split(","))
    return type(default)


def _add_fields(group, config):
    for f in fields(config):
        default = getattr(config, f.name)
        optional = "Optional" in str(f.type)
        group.add_argument(f"--{f.name}", type=_parser_for(default, optional),
                           default=argparse.SUPPRESS,  # absent unless given: "none" can be given
                           metavar=type(default).__name__.upper(),
                           help=f"(default {default!r})")


def parse_args(argv=None):
    """-> (TrainConfig, NAS3RConfig). Flags: --preset, then any field of either dataclass."""
    names = {f.name for f in fields(TrainConfig)} & {f.name for f in fields(nas3r.NAS3RConfig)}
    assert not names, f"TrainConfig and NAS3RConfig share field names {names}"
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    _add_fields(parser.add_argument_group("training (TrainConfig)"), TrainConfig())
    _add_fields(parser.add_argument_group("model (NAS3RConfig)"), nas3r.NAS3RConfig())
    args = vars(parser.parse_args(argv))
    train_cfg, model_overrides = PRESETS[args.pop("preset")]
    given = args  # only the flags on the command line
    train_cfg = dataclasses.replace(train_cfg, **{k: v for k, v in given.items()
                                                  if hasattr(train_cfg, k)})
    if train_cfg.model not in nas3r.PRESETS:
        parser.error(f"--model: expected one of {sorted(nas3r.PRESETS)}, got {train_cfg.model!r}")
    overrides = {**model_overrides, **{k: v for k, v in given.items()
                                       if not hasattr(train_cfg, k)}}
    try:
        model_cfg = dataclasses.replace(nas3r.PRESETS[train_cfg.model], **overrides)
    except ValueError as err:
        parser.error(str(err))
    try:
        check_config(train_cfg, model_cfg)
    except ValueError as err:
        parser.error(str(err))
    return train_cfg, model_cfg


def check_config(cfg, model_cfg):
    """Raise ValueError on a combination of training and model fields that cannot work."""
    if cfg.match_weight and not model_cfg.depth_sweep:
        raise ValueError(f"--match_weight {cfg.match_weight}: needs the plane sweep it scores, "
                         f"--depth_sweep > 0 (got {model_cfg.depth_sweep})")
    if cfg.loss_scales < 1:
        raise ValueError(f"--loss_scales: expected >= 1 (1: full resolution only), "
                         f"got {cfg.loss_scales}")
    if cfg.smooth_weight and model_cfg.centres != "depth":
        raise ValueError(f"--smooth_weight: smooths the inverse depth along each pixel's ray; "
                         f"needs centres='depth' (got centres={model_cfg.centres!r}, whose "
                         f"points may lie behind the camera)")
    if cfg.distill_steps < 0:
        raise ValueError(f"--distill_steps: expected >= 0, got {cfg.distill_steps}")
    if cfg.distill_render and not cfg.distill_steps:
        raise ValueError("--distill_render: renders with the refined cameras, so it needs "
                         "--distill_steps > 0 (got 0)")
    if cfg.distill_render and (model_cfg.depth_sweep or model_cfg.centres != "depth"):
        raise ValueError(f"--distill_render: re-lifts the depth head's depth along the refined "
                         f"cameras' rays; needs centres='depth' without depth_sweep (got "
                         f"centres={model_cfg.centres!r}, depth_sweep={model_cfg.depth_sweep})")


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


def lr_at(step, cfg):
    """Linear warm-up from lr * warmup_start, then cosine to lr * min_lr_ratio at max_steps."""
    if step < cfg.warmup_steps:
        a = step / cfg.warmup_steps
        return cfg.lr * (cfg.warmup_start + a * (1 - cfg.warmup_start))
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.max_steps - cfg.warmup_steps))
    cosine = 0.5 * (1 + math.cos(math.pi * progress))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * cosine)


def make_sampler(cfg):
    """The view sampler: a curriculum of data.CURRICULA, or "none" (its final gaps throughout)."""
    name = "procedural" if cfg.curriculum == "none" else cfg.curriculum
    if name not in data.CURRICULA:
        raise ValueError(f"curriculum: expected 'none' or one of {sorted(data.CURRICULA)}, "
                         f"got {cfg.curriculum!r}")
    base = data.CURRICULA[name]
    sampler = dataclasses.replace(base, n_context=cfg.n_context, n_target=cfg.n_target)
    if cfg.curriculum == "none":
        return dataclasses.replace(sampler, gap_min_start=base.gap_min_end,
                                   gap_max_start=base.gap_max_end, ramp_steps=0)
    return dataclasses.replace(sampler, ramp_steps=cfg.ramp_steps or base.ramp_steps)


def make_datasets(cfg, image_size):
    """(training source, validation dataset, evaluation index) for procedural or chunk data.
    Procedural runs validate on the "val" split, never on the test scenes that eval.py reports;
    a chunk folder has no validation split of its own (pixelSplat's layout), so there it is the
    folder's test split when present."""
    if cfg.data == "procedural":
        train = data.ProceduralDataset("train", kind=cfg.scene_kind, image_size=image_size)
        val = data.ProceduralDataset("val", kind=cfg.scene_kind, image_size=image_size)
        return train, val, data.make_eval_index(val)
    root = Path(cfg.data)
    if not root.is_dir():
        raise FileNotFoundError(f"--data: {root} is not a folder of pixelSplat chunks "
                                f"(expected {root}/train/*.torch)")
    train = data.ChunkDataset(root, "train", image_size=image_size)
    test = data.ChunkDataset(root, "test", image_size=image_size) \
        if (root / "test").is_dir() else None
    index = data.make_eval_index(test) if test is not None else None
    return train, test, index


def load_lpips(cfg, rank):
    """LPIPS for the loss, or None (then gamma = 0) with one plain message saying why."""
    if cfg.lpips_weight == 0:
        return None
    folder = cfg.lpips_dir or None
    lpips = evaluation.LPIPS.load(folder)
    if lpips is None and rank == 0:
        stand_in = f" + {cfg.ssim_weight} (1 - SSIM) as a stand-in" if cfg.ssim_weight else " only"
        scales = f" at {cfg.loss_scales} scales" if cfg.loss_scales > 1 else ""
        print(f"{evaluation.find_lpips_weights(folder)[2]}. Training with lpips_weight = 0: "
              f"MSE{scales}{stand_in}.")
    return lpips


# ----------------------------------------------------------------------------- one step

def photometric_loss(color, target, lpips, cfg):
    """MSE + gamma LPIPS (+ the SSIM stand-in). color (B, Vt, H, W, 3), target (B, Vt, 3, H, W).
    Returns (loss, mse) as 0-dim tensors."""
    pred = color.permute(0, 1, 4, 2, 3)  # (B, Vt, 3, H, W)
    mse = F.mse_loss(pred, target)
    loss = mse
    if cfg.loss_scales > 1:
        loss = loss + multiscale_mse(pred, target, cfg.loss_scales)
    if lpips is not None:
        loss = loss + cfg.lpips_weight * lpips(pred, target).mean()
    if cfg.ssim_weight:
        loss = loss + cfg.ssim_weight * (1 - evaluation.ssim(pred, target).mean())
    return loss, mse


def multiscale_mse(pred, target, scales):
    """Sum over s = 1 .. scales - 1 of the MSE of pred and target (B, Vt, 3, H, W) average-pooled
    by 2^s: the coarse-to-fine pyramid of direct image alignment (Lucas and Kanade 1981; DSO)
    as a loss. A coarse pixel still overlaps a Gaussian a few fine pixels off, so a depth or pose
    error of several pixels keeps a gradient towards the target."""
    pred, target = pred.flatten(0, 1), target.flatten(0, 1)  # (B Vt, 3, H, W)
    return sum(F.mse_loss(F.avg_pool2d(pred, 2 ** s), F.avg_pool2d(target, 2 ** s))
               for s in range(1, scales))  # each (B Vt, 3, H / 2^s, W / 2^s); 0 for scales = 1


def context_renders(out, n_context, image_size, into_context=False):
    """Each context view's Gaussians alone, rendered with their predicted cameras into the
    targets, or with into_context into the context views themselves -> RenderOutput with a
    context axis: color (B, Vc, V', H, W, 3), depth and alpha (B, Vc, V', H, W), V' = Vt (or
    Vc). The Gaussians are ordered (view, row, col), so view c's are the c-th block of N / Vc;
    the Vc renders run as one batch of Vc B scenes."""
    B, Vc = out.c2w.shape[0], n_context
    cams = slice(0, Vc) if into_context else slice(Vc, None)
    w2c = render.invert_rigid(out.c2w[:, cams])  # (B, V', 4, 4)
    K = out.K[:, cams].repeat(Vc, 1, 1, 1)  # (Vc B, V', 3, 3), context-major like the Gaussians
    split = lambda x: x.unflatten(1, (Vc, -1)).transpose(0, 1).flatten(0, 1)  # (Vc B, N / Vc, ...)
    r = render.rasterize(*(split(x) for x in (out.means, out.quats, out.scales, out.opacities,
                                                   out.sh)), w2c.repeat(Vc, 1, 1, 1), K,
                         image_size)
    unfold = lambda x: x.unflatten(0, (Vc, B)).transpose(0, 1)  # (B, Vc, ...)
    return render.RenderOutput(*(unfold(x) for x in r))


def per_context_loss(renders, target, pairs=None):
    """SfMLearner-style pairwise term: each context's render alone against the target, where it
    covers it. renders: context_renders' output; target (B, V', 3, H, W). The colour is compared
    with alpha * target (alpha held constant), so uncovered pixels cost nothing and the term is
    divided by the mean coverage. In the joint render a misplaced context view blends into the
    others' pixels; here each context pose (and the target's) meets its own image alone.
    pairs (Vc, V') bool or None (all): the (context, camera) pairs that count."""
    alpha = renders.alpha.detach()[..., None]  # (B, Vc, V', H, W, 1)
    goal = alpha * target.permute(0, 1, 3, 4, 2)[:, None]  # (B, Vc, V', H, W, 3)
    color = renders.color
    if pairs is not None:  # (B, Vc, V', ...) -> (B, P, ...), the P chosen pairs
        color, alpha, goal = color[:, pairs], alpha[:, pairs], goal[:, pairs]
    return ((color - goal) ** 2).mean() / alpha.mean().clamp_min(1e-3)


def cross_context_loss(out, images, n_context):
    """Stereo between the context views: each context view's Gaussians rendered alone into every
    other context camera, against that view's own image where they cover it (per_context_loss
    over the pairs c != c'). The context images are inputs, so nothing leaks; the baseline is
    the widest of the sample, so a depth error moves pixels furthest here. images (B, Vc, 3, H,
    W) -> 0-dim. Monodepth's left-right reconstruction (Godard et al. 2017), with both the
    depth and the relative pose predicted."""
    renders = context_renders(out, n_context, tuple(images.shape[-2:]), into_context=True)
    pairs = ~torch.eye(n_context, dtype=torch.bool, device=images.device)  # (Vc, Vc)
    return per_context_loss(renders, images, pairs)


def match_loss(cost):
    """The context views' photometric consistency under their predicted cameras: nas3r.match_cost
    (1 - the soft maximum over the sweep's planes of each pixel's cost) averaged over views. It
    pins the relative pose up to scale, the context pair's share of photometric bundle
    adjustment, and reaches the cameras through the sweep's sampling positions only (the cost
    has no weights). cost (B, Vc, D, H, W) -> 0-dim."""
    return nas3r.match_cost(cost).mean()


def smoothness_loss(depth, images):
    """Monodepth2's edge-aware smoothness (Godard et al. 2019, eq. 3): the gradients of the
    mean-normalised inverse depth, each weighted by exp(-|image gradient|), so depth may change
    where the image does. depth (B, Vc, H, W), images (B, Vc, 3, H, W) in [0, 1] -> 0-dim."""
    disp = 1 / depth
    disp = disp / disp.mean(dim=(-2, -1), keepdim=True)  # scale-free: the loss cannot shrink it
    dx = lambda x: (x[..., :, 1:] - x[..., :, :-1]).abs()
    dy = lambda x: (x[..., 1:, :] - x[..., :-1, :]).abs()
    edges_x, edges_y = dx(images).mean(2), dy(images).mean(2)  # (B, Vc, H, W - 1), (.., H - 1, W)
    return (dx(disp) * torch.exp(-edges_x)).mean() + (dy(disp) * torch.exp(-edges_y)).mean()


def refined_cameras(model, images, out, n_context, steps):
    """The head's cameras after `steps` steps of nas3r.refine_poses, as in eval mode but run
    here in training (no gradient) and without its restarts, grid starts or judge
    (pose_refine_starts, pose_refine_grid, pose_refine_judge: the distillation screens were
    measured before they existed, and they make the eval-mode forward several times slower,
    README): images (B, V, 3, H, W) in [0, 1] -> c2w (B, V, 4, 4)."""
    net = unwrap(model)
    c = net.config
    return nas3r.refine_poses(net.normalise(images), out.K, out.c2w, n_context, c.near, c.far,
                              steps, baseline=c.context_baseline)[0]


def distill_loss(c2w, refined):
    """Self-distillation of the camera head: the squared difference of the [R | t] rows of its
    c2w (B, V, 4, 4) from the refined cameras (detached), averaged over views 1.. (view 0 is I
    in both). The head learns to predict the photometric bundle adjustment's result, so the
    refinement starts nearer its basin next time: the learnt initial guess of BA-Net (Tang and
    Tan 2019), here taught by the method's own optimiser instead of ground truth."""
    return ((c2w[:, 1:, :3] - refined[:, 1:, :3].detach()) ** 2).mean()


def with_cameras(out, c2w, n_context):
    """out with the cameras replaced by c2w (B, V, 4, 4) (detached) and the context Gaussians'
    centres re-lifted from the same depth along the new cameras' rays (nas3r.lift_depth)."""
    c2w = c2w.detach()
    ctx = slice(0, n_context)
    means = nas3r.lift_depth(out.depth, out.K[:, ctx], c2w[:, ctx])  # (B, Vc, H, W, 3)
    return dataclasses.replace(out, c2w=c2w, means=means.flatten(1, 3))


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
    """One optimiser step on one batch. Returns a dict of float statistics."""
    for group in optimizer.param_groups:
        group["lr"] = lr_at(step, cfg)
    # the targets rendered with their predicted cameras (K only reaches a NAS3R-I model)
    out = evaluation.predict(model, batch.images, batch.n_context, batch.K)
    extra = 0.0
    if cfg.distill_steps:
        refined = refined_cameras(model, batch.images, out, batch.n_context, cfg.distill_steps)
        extra = cfg.distill_weight * distill_loss(out.c2w, refined)
        if cfg.distill_render:
            out = with_cameras(out, refined, batch.n_context)
    rendered = evaluation.render_targets(out, batch.n_context, tuple(batch.images.shape[-2:]))
    targets = batch.images[:, batch.n_context:]  # (B, Vt, 3, H, W)
    loss, mse = photometric_loss(rendered.color, targets, lpips, cfg)
    loss = loss + extra
    context = batch.images[:, :batch.n_context]  # (B, Vc, 3, H, W)
    if cfg.smooth_weight:
        loss = loss + cfg.smooth_weight * smoothness_loss(out.depth, context)
    if cfg.per_context_weight:
        renders = context_renders(out, batch.n_context, tuple(batch.images.shape[-2:]))
        loss = loss + cfg.per_context_weight * per_context_loss(renders, targets)
    if cfg.cross_context_weight:
        loss = loss + cfg.cross_context_weight * cross_context_loss(out, context, batch.n_context)
    if cfg.match_weight:
        loss = loss + cfg.match_weight * match_loss(out.cost)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for p in model.parameters() if p.requires_grad]
    ok, norm = guard_and_clip(params, cfg)
    if ok:
        optimizer.step()
    return {"loss": loss.item(), "psnr": -10 * math.log10(max(mse.item(), 1e-10)),
            "grad_norm": norm, "skipped": not ok}


# ----------------------------------------------------------------------------- checkpoints

def save_checkpoint(path, model, optimizer, stream, step, history, train_cfg, model_cfg):
    """Write atomically: a temporary file beside the target, then os.replace (a crash mid-write
    leaves the previous checkpoint intact). Loadable with torch.load(weights_only=True)."""
    state = {"model": unwrap(model).state_dict(), "optimizer": optimizer.state_dict(),
             "step": step, "stream": stream.state_dict(), "history": history,
             "train_config": dataclasses.asdict(train_cfg),
             "model_config": dataclasses.asdict(model_cfg),
             "rng": {"torch": torch.get_rng_state(), "python": list(random.getstate()[1])}}
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path, model, optimizer, stream, model_cfg):
    """Restore a run in place; returns (step, history)."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if state["model_config"] != dataclasses.asdict(model_cfg):
        raise ValueError(f"--resume: {path} was trained with another model configuration; "
                         f"pass the same flags, or another --out_dir")
    unwrap(model).load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    stream.load_state_dict(state["stream"])
    torch.set_rng_state(state["rng"]["torch"])
    random.setstate((3, tuple(state["rng"]["python"]), None))  # (version, Mersenne state, gauss)
    return state["step"], state["history"]


def unwrap(model):
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


# ----------------------------------------------------------------------------- pictures

def save_curves(history, path):
    """Training loss and PSNR, and validation PSNR / pose AUC@20 beside their baselines (PNG).
    Drawn on a bare matplotlib Figure, so a notebook's plotting backend is left alone."""
    from matplotlib.figure import Figure
    train = [h for h in history if "loss" in h]
    val = [h for h in history if "val" in h]
    fig = Figure(figsize=(13, 3.6))
    axes = fig.subplots(1, 3)
    axes[0].semilogy([h["step"] for h in train], [h["loss"] for h in train])
    axes[0].set(title="training loss", xlabel="step")
    axes[1].plot([h["step"] for h in train], [h["psnr"] for h in train], label="train targets")
    curves = {1: (("psnr", "validation scenes", "o-"),
                  ("psnr_baseline", "copy nearest context", "--")),
              2: (("auc@20", "model AUC@20", "o-"), ("auc@20_baseline", "pose prior AUC@20", "--"),
                  ("rot_err", "median rot. err (deg)", "s-"))}
    for i, rows in curves.items():
        for key, label, style in rows:
            axes[i].plot([h["step"] for h in val], [h["val"][key] for h in val], style, label=label)
        axes[i].legend()
    axes[1].set(title="target PSNR (dB)", xlabel="step")
    axes[2].set(title="validation pose", xlabel="step")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


@torch.no_grad()
def save_strip(path, model, batch):
    """render | target | depth of the first target of up to 4 scenes, one row each (PNG)."""
    import imageio.v3 as iio
    model.eval()
    _, rendered = evaluation.run_model(model, batch.images, batch.n_context, batch.K)
    model.train()
    rows = []
    for b in range(min(4, batch.images.shape[0])):
        depth = rendered.normalized_depth()[b, 0]  # (H, W) depth of the visible surface
        d = (depth - depth.min()) / (depth.max() - depth.min() + 1e-8)
        rows.append(torch.cat([rendered.color[b, 0].clamp(0, 1),
                               batch.images[b, batch.n_context].permute(1, 2, 0),
                               d[..., None].expand(-1, -1, 3)], dim=1))  # (H, 3W, 3)
    image = (torch.cat(rows, dim=0).cpu().numpy() * 255).round().astype("uint8")
    iio.imwrite(path, image)


# ----------------------------------------------------------------------------- validation

def validate(model, test, index, pose_prior, device, cfg):
    """Held-out PSNR, pose AUC and depth beside the baselines (eval.evaluate), as flat floats."""
    m = evaluation.evaluate(unwrap(model), test, index, device=device,
                            max_scenes=cfg.val_scenes, pose_prior=pose_prior)
    model_, base = m["model"], m["baseline"]
    return {"psnr": model_["psnr"], "psnr_baseline": base["psnr"],
            "auc@10": model_["auc@10"], "auc@20": model_["auc@20"],
            "auc@10_baseline": base["auc@10"], "auc@20_baseline": base["auc@20"],
            "rot_err": model_["rot_err_median"], "abs_rel": model_["abs_rel"],
            "abs_rel_baseline": base["abs_rel"]}


def format_val(step, v):
    fmt = lambda x: "  n/a" if x is None else f"{x:5.1f}"
    rel = lambda x: " n/a" if x is None else f"{x:.3f}"
    return (f"val {step:6d} | psnr {fmt(v['psnr'])} (copy {fmt(v['psnr_baseline'])}) | "
            f"auc@10/20 {fmt(v['auc@10'])}/{fmt(v['auc@20'])} "
            f"(prior {fmt(v['auc@10_baseline'])}/{fmt(v['auc@20_baseline'])}) | "
            f"rot {fmt(v['rot_err'])} deg | abs-rel {rel(v['abs_rel'])} "
            f"(const {rel(v['abs_rel_baseline'])})")


# ----------------------------------------------------------------------------- the run

def format_eta(seconds):
    seconds = int(max(0, seconds))
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 \
        else f"{seconds // 60}m{seconds % 60:02d}s"


def main(argv=None):
    cfg, model_cfg = parse_args(argv)
    rank, world_size, device = setup_device(cfg)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = print if rank == 0 else (lambda *a, **k: None)

    torch.manual_seed(cfg.seed)
    model = nas3r.NAS3R(model_cfg).to(device)
    image_size = model_cfg.image_size
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2),
                                  weight_decay=cfg.weight_decay)
    train, test, index = make_datasets(cfg, image_size)
    stream = data.TrainStream(train, make_sampler(cfg), cfg.batch_size, cfg.seed, rank,
                              world_size, flip_prob=cfg.flip_prob)
    lpips = load_lpips(cfg, rank)
    lpips = lpips.to(device) if lpips is not None else None
    step, history = 0, []
    ckpt_path = out_dir / "ckpt.pt"
    if cfg.resume:
        step, history = load_checkpoint(ckpt_path, model, optimizer, stream, model_cfg)
        log(f"resumed from {ckpt_path} at step {step}")
    if world_size > 1:
        # vggt's unused point-map head (point_head) and a lone CroCo view leave weights unused
        unused = model_cfg.point_head or model_cfg.arch == "croco"
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=unused)
    pose_prior = None
    if rank == 0 and cfg.val_every and index is not None and cfg.data == "procedural":
        pose_prior = evaluation.pose_prior_from_dataset(train, index)
    n_params = sum(p.numel() for p in model.parameters())
    log(f"NAS3R {cfg.model}: {n_params / 1e6:.2f} M parameters on {device} x{world_size}, "
        f"{image_size[0]}x{image_size[1]}, batch {cfg.batch_size} x {cfg.n_context}+"
        f"{cfg.n_target} views, steps {step} -> {cfg.max_steps}")
    run(model, optimizer, stream, lpips, cfg, model_cfg, step, history, device,
        rank, test, index, pose_prior, log)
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


def run(model, optimizer, stream, lpips, cfg, model_cfg, step, history, device,
        rank, test, index, pose_prior, log):
    """The training loop: steps, log lines, validation, checkpoints and pictures."""
    out_dir = Path(cfg.out_dir)
    end = min(cfg.max_steps, cfg.stop_step) if cfg.stop_step else cfg.max_steps
    t_start, window, first = time.time(), [], step
    skipped = sum(1 for h in history if h.get("skipped_step"))
    while step < end:
        t0 = time.time()
        batch = stream.next(step).to(device)
        stats = train_step(model, optimizer, batch, lpips, cfg, step)
        step += 1
        skipped += stats["skipped"]
        if stats["skipped"]:
            history.append({"step": step, "skipped_step": True})
        window.append((stats, time.time() - t0))
        if step % cfg.log_every == 0 or step == end:
            history.append(log_line(step, window, skipped, stream, cfg, t_start, first, end, log))
            window = []
        if rank == 0 and cfg.val_every and test is not None and step % cfg.val_every == 0:
            v = validate(model, test, index, pose_prior, device, cfg)
            history.append({"step": step, "val": v})
            log(format_val(step, v))
        timed_out = cfg.max_minutes and time.time() - t_start > 60 * cfg.max_minutes
        if rank == 0 and (step % cfg.ckpt_every == 0 or step == end or timed_out):
            save_checkpoint(out_dir / "ckpt.pt", model, optimizer, stream, step, history, cfg,
                            model_cfg)
        if timed_out:
            log(f"stopping at step {step}: --max_minutes {cfg.max_minutes} reached")
            break
    if rank == 0:
        save_curves(history, out_dir / "curves.png")
        save_strip(out_dir / "strip.png", unwrap(model), stream.next(end).to(device))
        (out_dir / "history.json").write_text(json.dumps(history, indent=0))
        log(f"done: {out_dir}/ckpt.pt, curves.png, strip.png, history.json")


def log_line(step, window, skipped, stream, cfg, t_start, first, end, log):
    """Print one fixed-format line and return its numbers for the history."""
    kept = [s for s, _ in window if not s["skipped"]] or [window[-1][0]]
    mean = lambda k: sum(s[k] for s in kept) / len(kept)
    ms = 1000 * sum(t for _, t in window) / len(window)
    elapsed = time.time() - t_start
    eta = elapsed / max(1, step - first) * (end - step)
    row = {"step": step, "lr": lr_at(step - 1, cfg), "loss": mean("loss"), "psnr": mean("psnr"),
           "grad_norm": mean("grad_norm"), "skipped": skipped, "ms": ms}
    log(f"step {step:6d}/{end} | lr {row['lr']:.2e} | loss {row['loss']:.5f} | "
        f"psnr {row['psnr']:5.2f} | gnorm {row['grad_norm']:6.3f} | skipped {skipped} "
        f"(scenes {stream.n_skipped}) | {ms:5.0f} ms/step | eta {format_eta(eta)}")
    return row


if __name__ == "__main__":
    main(sys.argv[1:])
