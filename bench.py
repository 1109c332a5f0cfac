"""bench.py: how fast is this project on the machine at hand?

    python bench.py                    # every section
    python bench.py --only render      # one section (see SECTIONS)
    python bench.py --quick            # smaller cases, fewer repeats (about a minute on 2 cores)
    python bench.py --device cuda      # any torch device: cpu, cuda, mps
    python bench.py --threads 1        # torch threads (default: all cores)

Sections
  render           forward and backward of render.rasterize for N in {5k, 20k, 100k} Gaussians
                   at 64^2, 128^2 and 224^2, one camera, SH degree 3: random Gaussians filling the
                   view between z = 2 and 6 with scales near 0.027 (the distribution of the gsplat
                   CPU peer benchmark, so the numbers compare).
  model            the tiny run's model (with beyond_paper.py's measures) and the plain NAS3R
                   at that size: training-mode forward + backward and evaluation-mode forward
                   at B = 4, V = 3, 64^2 (the two forwards cost the same); the test-time
                   bundle adjustment; the full-scale presets' parameters and 2-view GMac
                   beside the paper's numbers.
  training_render  the renderer as train.py uses it: B = 4 scenes, 1 target view each,
                   N = 2 * 64 * 64 Gaussians per scene (one per context pixel, small, dense and
                   overlapping, lifted from two context views' depth maps), 64^2, SH degree 0 and 1.

Times are medians over repeats of wall-clock time (the backward is timed on a loss of the
colour, depth and alpha). Peak memory is measured per case in a fresh subprocess: on a CPU the
growth of the process's peak resident set (ru_maxrss) over its value just before the first
render, on CUDA torch.cuda.max_memory_allocated. On a machine shared with other jobs,
multi-threaded times are unreliable: OpenMP threads spin while they wait for a peer that the
OS has descheduled, which can cost milliseconds per op (5k Gaussians at 64^2 measured 1.6 s
instead of 30 ms on a loaded 2-core machine). The header prints the load average next to the
core count; OMP_WAIT_POLICY=PASSIVE python bench.py, or --threads 1, give stable numbers.
"""
import argparse
import dataclasses
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

import nas3r
import render


# ----------------------------------------------------------------------------- model size

def count_params(config):
    """Parameters of nas3r.NAS3R(config), built on the meta device (no weights allocated)."""
    with torch.device("meta"):
        model = nas3r.NAS3R(config)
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
        model = nas3r.NAS3R(config)
        images = torch.zeros(1, n_views, 3, H, W)
        K = None
        if config.known_intrinsics:
            K = nas3r.intrinsics_from_fov(torch.full((1,), nas3r.IDENTITY_FOV), (H, W), n_views)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.reconstruct(images, K)
    return counter.get_total_flops() / 2e9


# ----------------------------------------------------------------------------- scenes

def random_scene(n, size, sh_degree, seed=0):
    """n random Gaussians in front of one camera at the origin, focal 0.9 * size (about 58 deg)."""
    g = torch.Generator().manual_seed(seed)
    focal = 0.9 * size
    z = 2 + 4 * torch.rand(n, generator=g)
    xy = (torch.rand(n, 2, generator=g) - 0.5) * 1.1 * (size / focal) * z[:, None]
    sh = 0.1 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g)
    sh[:, 0] = (torch.rand(n, 3, generator=g) - 0.5) / render.SH_C0  # base colours in [0, 1]
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([0.05, -0.02, 0.1])
    K = render.intrinsics(*torch.tensor([focal, focal, size / 2, size / 2]))
    return dict(means=torch.cat([xy, z[:, None]], -1)[None],  # (1, N, 3)
                quats=torch.randn(1, n, 4, generator=g),
                scales=torch.exp(torch.randn(1, n, 3, generator=g) * 0.3 - 3.6),  # about 0.027
                opacities=torch.sigmoid(torch.randn(1, n, generator=g)),
                sh=sh[None], w2c=render.invert_rigid(c2w)[None, None], K=K[None, None],
                image_size=(size, size))


def training_scene(batch=4, size=64, sh_degree=1, seed=0):
    """What the model hands the renderer in training: two context views' pixels lifted to 3D.

    Each context pixel becomes a Gaussian on its ray at a smooth random depth in [2, 6], with a
    footprint of about a pixel (scale = depth / focal), rendered into a target camera that moved
    a little between them.
    """
    g = torch.Generator().manual_seed(seed)
    focal = 0.9 * size
    K = render.intrinsics(*torch.tensor([focal, focal, size / 2, size / 2]))
    v, u = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    rays = torch.stack([(u - size / 2) / focal, (v - size / 2) / focal, torch.ones_like(u)], -1)
    means, c2ws = [], []
    for _ in range(batch):
        poses = [_camera(torch.zeros(3), 0.0), _camera(0.3 * torch.randn(3, generator=g), 0.1)]
        for c2w in poses:  # context views
            coarse = torch.rand(1, 1, 4, 4, generator=g)
            depth = 2 + 4 * torch.nn.functional.interpolate(coarse, size=(size, size),
                                                            mode="bilinear")[0, 0]  # (H, W)
            points = (rays * depth[..., None]).reshape(-1, 3)  # (H*W, 3) camera frame
            means.append(points @ c2w[:3, :3].T + c2w[:3, 3])
        c2ws.append(_camera(0.15 * torch.randn(3, generator=g), 0.05))  # target view
    n = 2 * size * size
    means = torch.stack(means).view(batch, n, 3)
    depth = means[..., 2:].clamp_min(0.5)
    return dict(means=means, quats=torch.randn(batch, n, 4, generator=g),
                scales=depth / focal * torch.exp(0.3 * torch.randn(batch, n, 3, generator=g)),
                opacities=torch.sigmoid(1 + torch.randn(batch, n, generator=g)),
                sh=0.3 * torch.randn(batch, n, (sh_degree + 1) ** 2, 3, generator=g),
                w2c=render.invert_rigid(torch.stack(c2ws))[:, None],  # (B, 1, 4, 4)
                K=K.expand(batch, 1, 3, 3), image_size=(size, size))


def _camera(position, yaw):
    """c2w of a camera at ``position`` turned by ``yaw`` radians about the y axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    c2w = torch.eye(4)
    c2w[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    c2w[:3, 3] = position
    return c2w


# ----------------------------------------------------------------------------- one case

def time_case(scene, device, reps):
    """Median forward and backward time (s) and peak memory growth (MB) of rasterize."""
    scene = {k: v.to(device) if torch.is_tensor(v) else v for k, v in scene.items()}
    names = ["means", "quats", "scales", "opacities", "sh", "w2c", "K"]
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    forward, backward = [], []
    for _ in range(reps + 1):  # the first run warms up
        inputs = [scene[k].clone().requires_grad_(True) for k in names]
        sync()
        t0 = time.perf_counter()
        out = render.rasterize(*inputs, scene["image_size"])
        sync()
        t1 = time.perf_counter()
        loss = out.color.square().mean() + 0.1 * out.depth.mean() + out.alpha.mean()
        loss.backward()
        sync()
        forward.append(t1 - t0)
        backward.append(time.perf_counter() - t1)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2 ** 20
    else:  # ru_maxrss is in kB on Linux, bytes on macOS
        unit = 1 if sys.platform == "darwin" else 1024
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) * unit / 2 ** 20
    return statistics.median(forward[1:]), statistics.median(backward[1:]), peak


def run_case(case, args):
    """Run one case in a fresh Python process, so that its peak memory is its own."""
    cmd = [sys.executable, os.path.abspath(__file__), "--case", json.dumps(case),
           "--device", args.device, "--reps", str(args.reps), "--threads", str(args.threads)]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"bench case {case} failed:\n{result.stderr}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def _case_main(args):
    torch.set_num_threads(args.threads)
    case = json.loads(args.case)
    if case["kind"] == "random":
        scene = random_scene(case["n"], case["size"], case["sh_degree"])
    else:
        scene = training_scene(case["batch"], case["size"], case["sh_degree"])
    fwd, bwd, peak = time_case(scene, torch.device(args.device), args.reps)
    print(json.dumps({"fwd": fwd, "bwd": bwd, "peak": peak}))


# ----------------------------------------------------------------------------- sections

def _row(label, r):
    total = r["fwd"] + r["bwd"]
    print(f"{label:34s} {r['fwd'] * 1e3:9.1f} {r['bwd'] * 1e3:9.1f} {total * 1e3:9.1f} "
          f"{r['peak']:9.0f}", flush=True)


def _header(title):
    print(f"\n{title}\n{'case':34s} {'fwd ms':>9s} {'bwd ms':>9s} {'total ms':>9s} "
          f"{'peak MB':>9s}")


def bench_render(args):
    """Forward / backward time and peak memory of rasterize over N and image size."""
    _header("render: one camera, SH degree 3, random Gaussians")
    counts = (5_000, 20_000) if args.quick else (5_000, 20_000, 100_000)
    sizes = (64, 128) if args.quick else (64, 128, 224)
    for n in counts:
        for size in sizes:
            r = run_case({"kind": "random", "n": n, "size": size, "sh_degree": 3}, args)
            _row(f"N = {n:>7,}  {size:>3d} x {size:<3d}", r)


def bench_training_render(args):
    """The renderer in the training regime of train.py."""
    _header("training_render: B = 4, 1 target view, N = 8,192 per scene, 64 x 64")
    for degree in (0, 1):
        r = run_case({"kind": "training", "batch": 4, "size": 64, "sh_degree": degree}, args)
        _row(f"training regime, SH degree {degree}", r)


def time_forward(model, images, reps, sync, backward=True, K=None):
    """Median forward (and backward) wall time in ms of model(images, n_context=2, K)."""
    forward, back = [], []
    for _ in range(reps + 1):  # the first run warms up
        sync()
        t0 = time.perf_counter()
        out = model(images, n_context=2, intrinsics=K)
        sync()
        t1 = time.perf_counter()
        if backward:
            outputs = (out.c2w, out.means, out.scales, out.opacities, out.sh)
            sum(x.square().mean() for x in outputs).backward()
            sync()
        forward.append(t1 - t0)
        back.append(time.perf_counter() - t1)
    return 1e3 * statistics.median(forward[1:]), 1e3 * statistics.median(back[1:])


def bench_model(args):
    """The tiny run's model (with beyond_paper.py's measures, flow cameras among them, given
    the intrinsics of a 60-degree view) and the plain NAS3R at the same size: forward + backward
    in training mode and the forward in evaluation mode (which must cost the same: model.eval()
    runs nothing extra), B = 4, V = 3 at 64^2; the test-time bundle adjustment's time beside
    them; and the full-scale presets' parameters and 2-view GMac beside the paper's Tab.
    "Inference efficiency"."""
    import beyond_paper
    import train
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    images = torch.rand(4, 3, 3, 64, 64, device=device)  # (B, V, 3, H, W)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    tiny = nas3r.PRESETS["tiny"]
    B, V, _, H, W = images.shape
    fov = torch.full((B,), math.radians(60.0), device=device)
    print("\nmodel: B = 4, V = 3 (2 context + 1 target), 64 x 64, times in ms")
    for name, (_, overrides, measures) in (("tiny run (beyond_paper measures)",
                                            train.PRESETS["tiny"]),
                                           ("tiny, plain NAS3R", (None, {}, train.PAPER))):
        torch.manual_seed(0)
        config = dataclasses.replace(tiny, **overrides)
        model = beyond_paper.build_model(config, measures).to(device)
        K = nas3r.intrinsics_from_fov(fov, (H, W), V) if config.known_intrinsics else None
        n = sum(p.numel() for p in model.parameters()) / 1e6
        fwd, bwd = time_forward(model.train(), images, args.reps or 5, sync, K=K)
        with torch.no_grad():
            eval_fwd, _ = time_forward(model.eval(), images, args.reps or 5, sync, False, K)
        print(f"{name:34s} {n:.2f} M parameters: train forward {fwd:7.1f}, backward {bwd:7.1f}"
              f" | eval forward {eval_fwd:7.1f}", flush=True)
    with torch.no_grad():
        out = model(images, n_context=2)
        times = []
        for _ in range((args.reps or 5) + 1):
            sync()
            t0 = time.perf_counter()
            beyond_paper.bundle_adjusted(out, images, 2, tiny.near, tiny.far)
            sync()
            times.append(time.perf_counter() - t0)
    print(f"{'test-time bundle adjustment':34s} 40 steps (beyond_paper.bundle_adjust): "
          f"{1e3 * statistics.median(times[1:]):7.1f}")
    print(f"\n{'preset':8s} {'params (M)':>11s} {'paper':>8s} {'GMac 2 views':>13s} {'paper':>8s}")
    paper = {"vggt": (1223.2, 607.65), "mast3r": (613.47, 404.52)}
    for name, (p_params, p_gmac) in paper.items():
        config = nas3r.PRESETS[name]
        params, gmac = count_params(config) / 1e6, count_gmacs(config)
        print(f"{name:8s} {params:11.1f} {p_params:8.1f} {gmac:13.2f} {p_gmac:8.2f}", flush=True)


SECTIONS = {
    "render": bench_render,
    "training_render": bench_training_render,
    "model": bench_model,
}


def main(argv=None):
    import train  # its parser: a bad argument is one line on stderr
    parser = train.OneLineParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=sorted(SECTIONS), action="append",
                        help="run only this section (repeatable); default: all")
    parser.add_argument("--quick", action="store_true", help="smaller cases, 3 repeats")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, mps)")
    parser.add_argument("--reps", type=int, default=None, help="timed repeats per case")
    parser.add_argument("--threads", type=int, default=os.cpu_count(),
                        help="torch threads (default: all cores)")
    parser.add_argument("--case", help=argparse.SUPPRESS)  # internal: one case, in a subprocess
    args = parser.parse_args(argv)
    args.reps = args.reps or (3 if args.quick else 7)
    if args.case:
        return _case_main(args)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    policy = os.environ.get("OMP_WAIT_POLICY", "default")
    print(f"torch {torch.__version__}, device {args.device}, {args.threads} threads "
          f"(OMP_WAIT_POLICY {policy}), load average {load:.1f} on {os.cpu_count()} cores, "
          f"medians of {args.reps} runs")
    for name in args.only or SECTIONS:
        SECTIONS[name](args)


if __name__ == "__main__":
    import train
    train.cli(main, sys.argv[1:])
