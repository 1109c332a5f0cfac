"""beyond_paper.py: what this project adds to NAS3R. None of it is in the paper; all of it is off
unless asked for, and every number it changes is reported beside the network's own.

1. Measures for the tiny scale (TinyScaleConfig, TinyScaleNAS3R: a subclass of nas3r.NAS3R that
   replaces two of its stages). They are part of the network, in training and at test time alike,
   and train.py's tiny run switches them on (--correlation-radius 8 --correlation-symmetric true
   --context-baseline 0.5; EXPERIMENTS.md has what was measured with and without them):
   - cost-volume tokens (correlation_features): a parameter-free correlation of each view's
     locally normalised image with view 0's, at 81 shifts, added to the patch tokens and, pooled
     per image quarter (correlation_summary), to the camera head's normalised tokens. At 64 px
     the tiny camera tokens alone learnt no pose, even with the true poses as labels; matching
     costs are what classical flow and pose networks feed their regressors;
   - a fixed context baseline (normalise_baseline): the photometric loss cannot tell a scene from
     its scaled copy, and without a fixed scale the tiny model shrank translations and depth
     together onto the depth range's near bound.
   - flow cameras (--flow-cameras true, FlowNet, flow_cameras; off in the tiny run): every
     view's camera solved from a small optical-flow network's matches with view 0 instead of read
     from the camera head, "pose from the network's correspondences" as in FlowMap (Smith et al.
     2024) and FlowCam (Smith et al. 2023). The flow network (a PWC-Net) learns from its own
     photometric warp error (flow_loss, Monodepth2's SSIM + L1) beside the rendering loss; its
     forward-backward consistent matches give each pair's essential matrix (the 8-point
     algorithm), refined by Levenberg-Marquardt on the Sampson distance; the other views are
     registered by PnP to the context pair's triangulated points, as incremental structure from
     motion does (COLMAP, Schoenberger and Frahm 2016). No gradient passes through the solve: the
     rendering loss teaches the depth and the Gaussians, the warp error the flow. At 64 px the
     camera head learnt no pose from the rendering loss, nor from the true poses as labels, while
     correspondence, each pixel finding its own match, is learnt in a few thousand steps. It
     needs the intrinsics (NAS3R-I, --known-intrinsics true) or uses the predicted ones.
     Two companions: --flow-scale-from-depth true sets the cameras' scale from view 0's
     predicted depth (the weighted median of its ratio to the depth triangulated from the pair)
     instead of a fixed context baseline, so the depth head predicts each room's shape, not
     its scale; and train.py --flow-depth W adds flow_depth_loss, FlowMap's induced-flow term:
     the context views' depth, with the flow cameras, must move each pixel to where the flow
     network matches it. The term teaches the depth's shape only; with the scale from the depth
     it also holds that free scale at the middle of the depth range, where the sigmoid is steep.
     With --flow-depth-log true its distance counts in log depth instead of pixels
     (flow_per_log_depth), so that far points weigh as much as near ones (EXPERIMENTS.md 7.23-7.24).
     train.py --warp-depth W (the tiny runs: 5) adds warp_depth_loss, Monodepth2's inverse warp:
     each context pixel, lifted with its depth and the flow cameras, must find its own colour in
     the other views, on every pixel that another view sees, not only the flow's consistent ones
     (EXPERIMENTS.md 7.31).
2. A diagnostic, never a method: with_truth replaces the cameras or the depth by the ground
   truth during training (train.py --oracle cameras|depth), to find which half fails to learn.
3. A test-time tool, never counted as the network: bundle_adjust, a photometric bundle adjustment
   of the predicted cameras by direct alignment of each view with its partner over a plane sweep
   (eval.py --bundle-adjust-steps N; notebook 02 builds it up). It reads no ground truth and no
   property of the procedural generator.

TinyScaleNAS3R is also the worked example of a variant: subclass nas3r.NAS3R, replace a stage
(tokens, cameras or centres), keep the attention mask's rule (no context output may read a
target image), and test that rule (tests/test_beyond_paper.py).
Shapes and camera conventions are those of render.py's docstring.
"""
import math
from dataclasses import dataclass, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

import nas3r
from render import invert_rigid, quat_to_rotmat


# ----------------------------------------------------------------------------- tiny-scale measures

@dataclass(frozen=True)
class TinyScaleConfig:
    """The tiny scale's measures; the defaults (all off) are the paper's NAS3R."""
    correlation_radius: int = 0      # > 0: cost-volume tokens, shifts up to this many pixels
    correlation_symmetric: bool = False  # view 0's cost volume against view 1 instead of itself
    context_baseline: float = 0.0    # > 0: the context views' mean distance from view 0 is this
    flow_cameras: bool = False       # the cameras solved from a flow network's matches
    #                                  (FlowNet, flow_cameras) instead of the camera head's
    flow_scale_from_depth: bool = False  # the flow cameras' scale from view 0's predicted depth
    #                                  instead of from context_baseline

    def __post_init__(self):
        if self.correlation_radius < 0:
            raise ValueError(f"correlation_radius: expected >= 0, got {self.correlation_radius}")
        if self.context_baseline < 0:
            raise ValueError(f"context_baseline: expected >= 0, got {self.context_baseline}")
        if self.correlation_symmetric and not self.correlation_radius:
            raise ValueError("correlation_symmetric: needs correlation_radius > 0")
        if self.flow_scale_from_depth and not self.flow_cameras:
            raise ValueError("flow_scale_from_depth: needs flow_cameras")

    @property
    def active(self):
        return self.correlation_radius > 0 or self.context_baseline > 0 or self.flow_cameras


# the measures that change what the network computes but none of its weights (train.py --init)
WEIGHTLESS_MEASURES = ("correlation_symmetric", "context_baseline", "flow_scale_from_depth")


def build_model(config, tiny=None):
    """nas3r.NAS3R(config), or TinyScaleNAS3R where the tiny-scale measures are on."""
    tiny = tiny or TinyScaleConfig()
    return TinyScaleNAS3R(config, tiny) if tiny.active else nas3r.NAS3R(config)


def correlation_shifts(radius):
    """The (dy, dx) pixel shifts in [-radius, radius] with step max(1, radius // 4), row-major:
    a 9 x 9 grid when radius is a multiple of 4 (radius 8: every second pixel)."""
    step = max(1, radius // 4)
    offsets = range(-(radius // step) * step, radius + 1, step)
    return [(dy, dx) for dy in offsets for dx in offsets]


def box_filter(x, window):
    """Mean over a window x window box around each pixel, boxes cropped at the border (as
    avg_pool2d with count_include_pad=False): x (..., H, W). Separable running sums (cumsum)."""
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
    what the cost volume and the plane sweep correlate, blind to brightness and contrast. 0.02
    keeps flat regions near 0. images (B, V, 3, H, W) -> (B, V, H, W)."""
    grey = images.mean(2)  # (B, V, H, W)
    mu = box_filter(grey, window)
    sigma = (box_filter(grey * grey, window) - mu * mu).clamp_min(0).sqrt()
    return (grey - mu) / (sigma + 0.02)


def correlation_features(images, radius, patch_size, window=5, view0_partner=0):
    """A cost volume against view 0, as classical flow and pose networks feed their regressors.

    Each view's grey image g_v is normalised locally (local_normalise), and for every shift d of
    correlation_shifts(radius) the product g_v(x) g_0(x + d) is averaged over each patch: largest
    at the shift by which the patch reappears in view 0. Parameter-free, without gradient.
    view0_partner is the view that view 0 is compared with: 0 (itself) tells view 0 nothing; 1
    (a context view, correlation_symmetric) gives view 0's tokens its parallax too. Views other
    than 0 read only their own image and view 0's, so no target reaches a context view.
    images (B, V, 3, H, W) -> (B, V, P, S), P = (H / p)(W / p) patches, S shifts.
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
    """What the camera tokens get of the cost volume: for each image quarter its mean cost per
    shift, and its soft-argmax shift (dy, dx) / radius under softmax(cost / temperature), so a
    rotation, nearly a uniform shift, is a linear readout. cost (B, V, P, S), P = h w of grid
    -> (B, V, 4 S + 8)."""
    B, V, P, S = cost.shape
    maps = cost.movedim(-1, 2).unflatten(-1, grid).flatten(0, 1)  # (B V, S, h, w)
    quarters = F.adaptive_avg_pool2d(maps, 2).flatten(2).transpose(1, 2)  # (B V, 4, S)
    shifts = cost.new_tensor(correlation_shifts(radius)) / radius  # (S, 2)
    expected = (quarters / temperature).softmax(-1) @ shifts  # (B V, 4, 2)
    return torch.cat([quarters.flatten(1), expected.flatten(1)], -1).unflatten(0, (B, V))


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
    return nas3r.rigid(c2w[..., :3, :3], centres * gain[:, None, None])


class TinyScaleNAS3R(nas3r.NAS3R):
    """NAS3R with the tiny scale's measures (module docstring): the cost volume enters the patch
    tokens (tokens) and the camera head (cameras), and the context baseline is fixed (cameras)."""

    def __init__(self, config, tiny):
        super().__init__(config)
        self.tiny = tiny
        if tiny.correlation_radius:
            n_shifts = len(correlation_shifts(tiny.correlation_radius))
            width = config.dec_dim if config.arch == "croco" else 2 * config.dec_dim
            per_view = nas3r.TwoStack if config.arch == "croco" else (lambda make: make())
            self.correlation_embed = nn.Linear(n_shifts, config.enc_dim)
            self.correlation_camera = per_view(lambda: nn.Linear(4 * n_shifts + 8, width))
        self.flow = FlowNet() if tiny.flow_cameras else None

    def tokens(self, x, grid, n_context, K_token):
        """nas3r.NAS3R.tokens with the cost volume added to the encoder's patch tokens; the camera
        tokens come back with the cost volume's summary appended (B, V, C + 4 S + 8), for
        cameras to split off."""
        radius = self.tiny.correlation_radius
        if not radius:
            return super().tokens(x, grid, n_context, K_token)
        B, V = x.shape[:2]
        partner = 1 if self.tiny.correlation_symmetric and n_context >= 2 else 0
        with torch.no_grad():
            cost = correlation_features(x, radius, self.config.patch_size, view0_partner=partner)
        with self.autocast(x):
            patches = self.encoder(x.flatten(0, 1)).unflatten(0, (B, V))  # (B, V, P, enc_dim)
            patches = patches + self.correlation_embed(cost.to(patches.dtype))
            hooks, camera = self.decoder(patches, grid, n_context, K_token)
        summary = correlation_summary(cost, grid, radius).to(x.dtype)  # (B, V, 4 S + 8)
        return {i: t.to(x.dtype) for i, t in hooks.items()}, torch.cat([camera.to(x.dtype),
                                                                         summary], -1)

    def cameras(self, camera_tokens, n_context, image_size, intrinsics, extra=None):
        """nas3r.NAS3R.cameras with the cost volume's summary, projected, added to the camera
        head's normalised tokens, and the context baseline fixed afterwards."""
        if self.tiny.correlation_radius:
            n_summary = 4 * len(correlation_shifts(self.tiny.correlation_radius)) + 8
            camera_tokens, summary = camera_tokens.split(
                [camera_tokens.shape[-1] - n_summary, n_summary], -1)
            extra = self.correlation_camera(summary)  # (B, V, C)
        c2w, K = super().cameras(camera_tokens, n_context, image_size, intrinsics, extra)
        if self.tiny.context_baseline > 0:
            c2w = normalise_baseline(c2w, n_context, self.tiny.context_baseline)
        return c2w, K

    def predict(self, images, n_context, intrinsics):
        """nas3r.NAS3R.predict; with flow_cameras, every view's camera is then solved from the flow
        network's matches (flow_cameras; the camera head's is kept only where that solve is not
        finite) and the Gaussian centres are lifted with them, as with_truth does."""
        out = super().predict(images, n_context, intrinsics)
        if self.flow is None or images.shape[1] < 2:
            return out
        depth0 = out.depth[:, 0].detach() if self.tiny.flow_scale_from_depth else None
        c2w = flow_cameras(self.flow, images, out.K, depth0)  # (B, V, 4, 4)
        if self.tiny.context_baseline > 0 and depth0 is None:
            c2w = normalise_baseline(c2w, n_context, self.tiny.context_baseline)
        finite = torch.isfinite(c2w).flatten(1).all(1)[:, None, None, None]  # (B, 1, 1, 1)
        c2w = torch.where(finite, c2w, out.c2w.detach())
        means = nas3r.lift_depth(out.depth, out.K[:, :n_context], c2w[:, :n_context])
        return replace(out, c2w=c2w, means=means.flatten(1, 3))  # means (B, Vc H W, 3)


# ----------------------------------------------------------------------------- flow cameras

class FlowNet(nn.Module):
    """A small PWC-Net (Sun et al. 2018, "PWC-Net: CNNs for optical flow using pyramid, warping,
    and cost volume"), 0.35 M parameters: one convolutional pyramid for both images (16 / 32 / 64
    channels at 1/2, 1/4, 1/8 resolution) and, from the coarsest level up, image b's features
    warped by the flow so far, their local correlation with image a's (radius 3: 49 shifts), and
    a decoder of four 3 x 3 convolutions that adds to the flow. It is taught by flow_loss alone.
    a, b (N, 3, H, W) in [0, 1], H and W divisible by 8 -> the flows from a to b in pixels of
    their own level, coarse to fine: [(N, 2, H/8, W/8), (N, 2, H/4, W/4), (N, 2, H/2, W/2),
    (N, 2, H, W)], the last the H/2 one upsampled."""

    def __init__(self, widths=(16, 32, 64), radius=3):
        super().__init__()
        act = lambda: nn.LeakyReLU(0.1)  # noqa: E731
        conv = lambda i, o, s=1: nn.Sequential(nn.Conv2d(i, o, 3, s, 1), act())  # noqa: E731
        ins = (3,) + widths[:-1]
        self.pyramid = nn.ModuleList(nn.Sequential(conv(i, o, 2), conv(o, o))
                                     for i, o in zip(ins, widths))
        n_cost = (2 * radius + 1) ** 2
        self.decoders = nn.ModuleList(nn.Sequential(conv(w + n_cost + 2, 64), conv(64, 48),
                                                    conv(48, 32), nn.Conv2d(32, 2, 3, 1, 1))
                                      for w in widths)
        self.radius = radius

    def features(self, images):  # (N, 3, H, W) -> one (N, C_l, H / 2^l, W / 2^l) per level
        x, levels = images - 0.5, []
        for stage in self.pyramid:
            x = stage(x)
            levels.append(x)
        return levels

    def forward(self, a, b):
        fa, fb = self.features(a), self.features(b)
        flow, flows = None, []
        for level in reversed(range(len(fa))):  # coarse to fine
            f = fa[level]
            flow = f.new_zeros(len(f), 2, *f.shape[-2:]) if flow is None else upsample_flow(flow)
            cost = local_correlation(f, warp(fb[level], flow), self.radius)  # (N, 49, h, w)
            flow = flow + self.decoders[level](torch.cat([f, cost, flow], 1))
            flows.append(flow)
        return flows + [upsample_flow(flow)]


def upsample_flow(flow):
    """(N, 2, h, w) pixels -> (N, 2, 2h, 2w) pixels of the finer level (bilinear, values x 2)."""
    return 2 * F.interpolate(flow, scale_factor=2, mode="bilinear", align_corners=False)


def local_correlation(fa, fb, radius):
    """Mean over channels of fa(x) fb(x + d) for every shift d in [-radius, radius]^2, zeros
    beyond the border: fa, fb (N, C, h, w) -> (N, (2 radius + 1)^2, h, w), row-major shifts."""
    h, w, r = fa.shape[-2], fa.shape[-1], radius
    padded = F.pad(fb, (r, r, r, r))
    return torch.stack([(fa * padded[..., dy:dy + h, dx:dx + w]).mean(1)
                        for dy in range(2 * r + 1) for dx in range(2 * r + 1)], 1)


def matches(flow):
    """Each pixel's match, its centre (render.py's convention: pixel (u, v) at (u + 0.5, v + 0.5))
    moved by the flow: flow (N, 2, h, w) pixels (x, y) -> x, y (N, h, w) pixel coordinates."""
    h, w = flow.shape[-2:]
    u = torch.arange(w, device=flow.device, dtype=flow.dtype) + 0.5
    v = torch.arange(h, device=flow.device, dtype=flow.dtype)[:, None] + 0.5
    return u + flow[:, 0], v + flow[:, 1]


def warp(image, flow):
    """image sampled at each pixel's match: out(x) = image(x + flow(x)), bilinear, the border
    repeated. image (N, C, h, w), flow (N, 2, h, w) pixels (x, y) -> (N, C, h, w)."""
    h, w = flow.shape[-2:]
    x, y = matches(flow)  # (N, h, w) each
    grid = torch.stack([2 * x / w - 1, 2 * y / h - 1], -1)  # (N, h, w, 2) in [-1, 1]
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)


def inside(flow):
    """(N, 2, h, w) -> (N, h, w) bool: the match x + flow(x) lies in the image."""
    h, w = flow.shape[-2:]
    x, y = matches(flow)
    return (x >= 0) & (x <= w) & (y >= 0) & (y <= h)


def ssim_l1(a, b):
    """Monodepth2's photometric error (Godard et al. 2019): 0.85 (1 - SSIM) / 2 + 0.15 |a - b|,
    SSIM over 3 x 3 windows. a, b (N, 3, h, w) -> (N, h, w)."""
    pool = lambda x: F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), 3, 1)  # noqa: E731
    mu_a, mu_b = pool(a), pool(b)
    var_a, var_b = pool(a * a) - mu_a ** 2, pool(b * b) - mu_b ** 2
    cov = pool(a * b) - mu_a * mu_b
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1)
                                                       * (var_a + var_b + c2))
    return (0.85 * ((1 - ssim) / 2).clamp(0, 1) + 0.15 * (a - b).abs()).mean(1)


def smoothness(flow, image, edge=10.0):
    """Edge-aware second-order smoothness: |second differences of the flow| (pixels), weighted by
    exp(-edge |image gradient|), so the flow may bend at the image's edges. flow (N, 2, h, w),
    image (N, 3, h, w) -> 0-dim."""
    terms = []
    for dim in (-1, -2):
        n = flow.shape[dim]
        middle = flow.narrow(dim, 1, n - 2)
        d2 = flow.narrow(dim, 2, n - 2) - 2 * middle + flow.narrow(dim, 0, n - 2)
        grad = (image.narrow(dim, 2, n - 2) - image.narrow(dim, 0, n - 2)).abs().mean(1, True) / 2
        terms.append((d2.abs() * torch.exp(-edge * grad)).mean())
    return sum(terms)


FLOW_LEVEL_WEIGHTS = (0.25, 0.5, 1.0)  # the photometric term at 1/4, 1/2 and full resolution
FLOW_SMOOTHNESS = 0.05


def flow_loss(flow_net, images):
    """The flow network's self-supervised loss: each view v >= 1 against view 0, both ways, the
    second image warped back by the flow (warp) and compared with the first (ssim_l1) at three
    resolutions, pixels whose match leaves the image masked, plus the smoothness term. No label
    anywhere. images (B, V, 3, H, W) -> (0-dim loss, the finest flows without their gradient,
    forward from view 0 to v and backward, each (B, V - 1, 2, H, W), for flow_depth_loss)."""
    B, V = images.shape[:2]
    a = images[:, :1].expand(-1, V - 1, -1, -1, -1).flatten(0, 1)  # (B (V - 1), 3, H, W)
    b = images[:, 1:].flatten(0, 1)
    src, dst = torch.cat([a, b]), torch.cat([b, a])  # (2 B (V - 1), 3, H, W): both directions
    flows = flow_net(src, dst)[-len(FLOW_LEVEL_WEIGHTS):]
    loss = 0.0
    for weight, flow in zip(FLOW_LEVEL_WEIGHTS, flows):
        factor = src.shape[-1] // flow.shape[-1]  # flow (N, 2, h, w), h = H / factor
        s, d = (F.avg_pool2d(x, factor) if factor > 1 else x for x in (src, dst))  # (N, 3, h, w)
        keep = inside(flow).to(flow.dtype)  # (N, h, w)
        error = ssim_l1(s, warp(d, flow))
        loss = loss + weight * (error * keep).sum() / keep.sum().clamp_min(1)
    forward, backward = flows[-1].detach().unflatten(0, (2, B, V - 1))  # (B, V - 1, 2, H, W)
    return loss + FLOW_SMOOTHNESS * smoothness(flows[-1], src), (forward, backward)


def consistent(flow_ab, flow_ba, threshold=0.5):
    """Forward-backward consistency, the flow network's own confidence: x's match lies in the
    image and the backward flow there brings it back within threshold pixels.
    flow_ab, flow_ba (N, 2, H, W) -> (N, H, W) bool."""
    back = warp(flow_ba, flow_ab)  # the backward flow at each forward match
    return inside(flow_ab) & ((flow_ab + back).norm(dim=1) < threshold)


def pixel_rays(K, flow):
    """Rays K^-1 [u + 0.5 + flow_x, v + 0.5 + flow_y, 1] of every pixel's match (a zero flow: of
    the pixels themselves), zero-skew K (N, 3, 3), flow (N, 2, H, W) -> (N, H W, 3), row-major."""
    u, v = matches(flow.to(K.dtype))  # (N, H, W) each
    x = (u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    y = (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    return torch.stack([x, y, torch.ones_like(x)], -1).flatten(1, 2)  # (N, H W, 3)


def skew(t):
    """[t]_x with [t]_x y = t x y: (..., 3) -> (..., 3, 3)."""
    z = torch.zeros_like(t[..., 0])
    x, y, w = t.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], -1).unflatten(-1, (3, 3))


def depths_in_both(R, t, x0, x1):
    """Triangulated depths (z0, z1) of each match, z1 x1 = z0 R x0 + t in least squares (x1 the
    ray in the second camera, X1 = R X0 + t). R (N, 3, 3), t (N, 3), x0, x1 (N, M, 3) -> z0, z1,
    each (N, M)."""
    a = x0 @ R.transpose(1, 2)  # (N, M, 3): R x0
    aa, ab, bb = (a * a).sum(-1), (a * x1).sum(-1), (x1 * x1).sum(-1)
    at, bt = (a * t[:, None]).sum(-1), (x1 * t[:, None]).sum(-1)
    det = (aa * bb - ab * ab).clamp_min(1e-12)
    return (ab * bt - bb * at) / det, (aa * bt - ab * at) / det


def eight_point(x0, x1, w):
    """Longuet-Higgins' 8-point algorithm, weighted: the essential matrix E with x1^T E x0 = 0 in
    least squares (Hartley and Zisserman, "Multiple View Geometry", 11.1), decomposed by
    decompose_essential. Rays x0, x1 (N, M, 3), weights w (N, M) -> R (N, 3, 3), unit t (N, 3)."""
    A = (x1[..., :, None] * x0[..., None, :]).flatten(-2)  # (N, M, 9): row-major E
    e = torch.linalg.eigh((A * w[..., None]).transpose(1, 2) @ A).eigenvectors[..., 0]  # (N, 9)
    return decompose_essential(e.unflatten(-1, (3, 3)), x0, x1, w)


def decompose_essential(E, x0, x1, w):
    """Of the four poses with E = [t]_x R up to sign, the one that puts most weight in front of
    both cameras (the cheirality test, Hartley and Zisserman 9.6). E (N, 3, 3), rays x0, x1
    (N, M, 3), weights w (N, M) -> R (N, 3, 3), unit t (N, 3)."""
    U, _, Vh = torch.linalg.svd(E)
    U = U * torch.linalg.det(U).sign()[:, None, None]  # proper rotations (E is up to sign)
    Vh = Vh * torch.linalg.det(Vh).sign()[:, None, None]
    turn = U.new_tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    best, score = None, None
    for Wz in (turn, turn.T):
        for sign in (1.0, -1.0):
            R, t = U @ Wz @ Vh, sign * U[..., 2]
            z0, z1 = depths_in_both(R, t, x0, x1)
            s = (w * ((z0 > 0) & (z1 > 0))).sum(-1)  # (N,)
            if best is None:
                best, score = (R, t), s
            else:
                better = s > score
                best = (torch.where(better[:, None, None], R, best[0]),
                        torch.where(better[:, None], t, best[1]))
                score = torch.maximum(score, s)
    return best


def axis_angle_rotation(w):
    """Rodrigues' rotation of the axis-angle vectors w (..., 3) -> (..., 3, 3)."""
    theta = w.norm(dim=-1, keepdim=True)
    half = torch.where(theta > 1e-8, torch.sin(theta / 2) / theta.clamp_min(1e-8), 0.5)
    return quat_to_rotmat(torch.cat([torch.cos(theta / 2), half * w], -1))


def sampson(R, t, x0, x1):
    """Sampson's first-order distance of each match to the epipolar constraint of E = [t]_x R,
    in the rays' (normalised) units. The rays come as columns, x0, x1 (N, 3, M): the solvers'
    inner loop runs here, and with the 3 as rows its products and sums run over contiguous
    memory, about 4-5 times faster on a CPU than over (N, M, 3). -> (N, M)."""
    E = skew(t) @ R  # (N, 3, 3)
    Ex0, Etx1 = E @ x0, E.transpose(1, 2) @ x1  # (N, 3, M) each
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    return (x1 * Ex0).sum(1) / (den + 1e-12).sqrt()


def levenberg_marquardt(residual, n, w, scale, iterations=30):
    """Levenberg-Marquardt from p = 0 on the residuals residual(p) (N, n) -> (N, M), each
    reweighted by a Cauchy loss of the given scale (N,) so that wrong matches count little;
    weights w (N, M), a forward-difference Jacobian; a step is taken only where it lowers the
    cost. -> p (N, n)."""
    p = w.new_zeros(len(w), n)
    damping = w.new_full((len(w),), 1e-3)
    eps = 1e-6
    steps = eps * torch.eye(n, dtype=p.dtype, device=p.device)  # one parameter each
    for _ in range(iterations):
        r = residual(p)  # (N, M)
        weights = w / (1 + (r / scale[:, None]) ** 2)
        Jt = torch.stack([(residual(p + steps[k]) - r) / eps for k in range(n)], 1)  # (N, n, M)
        JtW = Jt * weights[:, None]  # (N, n, M)
        H, g = JtW @ Jt.transpose(1, 2), (JtW @ r[..., None])[..., 0]  # (N, n, n), (N, n)
        Hd = H + damping[:, None, None] * (torch.diag_embed(H.diagonal(dim1=1, dim2=2)) +
                                           1e-9 * torch.eye(n, dtype=H.dtype, device=H.device))
        trial = p - torch.linalg.solve(Hd, g)
        better = (weights * residual(trial) ** 2).sum(-1) < (weights * r ** 2).sum(-1)
        p = torch.where(better[:, None], trial, p)
        damping = torch.where(better, damping / 3, damping * 3)
    return p


def heaviest(w, *points, floor=1e-6):
    """The matches whose weight is above floor, the rest dropped, so that the solvers below sum
    over them only: per row the k heaviest, k the most that any row has (at least 1). w (N, M),
    points (N, M, C) each -> w (N, k) and the points (N, k, C)."""
    k = max(int((w > floor).sum(-1).max()), 1)
    w, index = w.topk(k, -1)  # (N, k)
    return w, [x.gather(1, index[..., None].expand(-1, -1, x.shape[-1])) for x in points]


def refine_pose(R, t, x0, x1, w, scale, iterations=30):
    """Levenberg-Marquardt (levenberg_marquardt) on the Sampson distances (sampson) of the
    matches x0 <-> x1 (N, M, 3), weights w (N, M), Cauchy scale (N,), over the matches of
    non-negligible weight (heaviest). Six parameters per pair, R' = rot(omega) R and
    t' = (t + delta) / |t + delta|. -> the refined R (N, 3, 3), unit t (N, 3)."""
    w, (x0, x1) = heaviest(w, x0, x1)
    x0, x1 = (x.transpose(1, 2).contiguous() for x in (x0, x1))  # (N, 3, k): sampson's columns
    apply = lambda p: (axis_angle_rotation(p[:, :3]) @ R, F.normalize(t + p[:, 3:], dim=-1))  # noqa
    p = levenberg_marquardt(lambda q: sampson(*apply(q), x0, x1), 6, w, scale, iterations)
    return apply(p)


def register_view(R, t, X, x, w, scale, iterations=30):
    """Perspective-n-point by Levenberg-Marquardt (levenberg_marquardt): the pose X_v = R X + t
    (a w2c) that best projects the points X (N, M, 3) onto their rays x (N, M, 3) in view v, the
    two reprojection errors of each point weighted by w (N, M), Cauchy scale (N,), over the
    points of non-negligible weight (heaviest); R (N, 3, 3), t (N, 3) the start. -> R (N, 3, 3),
    t (N, 3)."""
    w, (X, x) = heaviest(w, X, x)
    X, x = X.transpose(1, 2).contiguous(), x[..., :2].transpose(1, 2).contiguous()  # (N, 3 | 2, k)
    apply = lambda p: (axis_angle_rotation(p[:, :3]) @ R, t + p[:, 3:])  # noqa: E731

    def residual(p):  # (N, 2 k): the x of every point's projection less its ray's, then the y
        Rp, tp = apply(p)
        Y = Rp @ X + tp[..., None]  # (N, 3, k) in view v's frame, as columns (see sampson)
        return (Y[:, :2] / Y[:, 2:].clamp_min(1e-6) - x).flatten(1)
    p = levenberg_marquardt(residual, 6, w.repeat(1, 2), scale, iterations)
    return apply(p)


def weighted_median(values, weights):
    """Per row: the value at which the sorted weights pass half their sum. (N, M) -> (N,)."""
    v, order = values.sort(-1)
    cum = weights.gather(-1, order).cumsum(-1)
    index = (cum < cum[:, -1:] / 2).sum(-1, keepdim=True).clamp(max=values.shape[-1] - 1)
    return v.gather(-1, index)[:, 0]


def two_view_pose(flow_ab, flow_ba, K, threshold=0.5):
    """The pose of view b in view a's camera frame, X_b = R X_a + t with |t| = 1 (a w2c, where
    eval.relative_pose gives a c2w), from the forward-backward consistent matches of the flows
    a -> b and b -> a (N, 2, H, W): 8-point, Levenberg-Marquardt (Cauchy scale 1/2 px), the
    cheirality test again. K (N, 3, 3) pixels, the same for both views -> R (N, 3, 3), t (N, 3),
    the rays x_a, x_b (N, H W, 3), consistency weights (N, H W)."""
    w = consistent(flow_ab, flow_ba, threshold).flatten(1).to(K.dtype) + 1e-9  # never all 0
    x_a, x_b = pixel_rays(K, torch.zeros_like(flow_ab)), pixel_rays(K, flow_ab)
    R, t = eight_point(x_a, x_b, w)
    R, t = refine_pose(R, t, x_a, x_b, w, 0.5 / K[:, 0, 0])
    # The Sampson distance is blind to E's sign, so the refinement may end at -t or at the
    # twisted pair; the cheirality test picks again among the four poses of its E.
    R, t = decompose_essential(skew(t) @ R, x_a, x_b, w)
    return R, t, x_a, x_b, w


def cameras_from_flows(forward, backward, K, depth0=None):
    """Every view's camera from the flows between view 0 and view v >= 1, incrementally as in
    structure from motion: the pair (0, 1) by two_view_pose, view 1 at distance 1, and view 0's
    pixels triangulated from it; each later view started at its own two_view_pose, scaled by the
    weighted median over those points of the s that best puts each on its ray in view v,
    x_v x (R_v X + s t_v) = 0 in least squares, then registered to them (register_view).
    forward, backward (B, V - 1, 2, H, W) pixels, view 0 -> v and v -> 0; K (B, 3, 3), every
    view's -> c2w (B, V, 4, 4) relative to view 0, float64. With depth0 (B, H W), view 0's
    predicted depth, every translation is scaled instead by the weighted median of depth0 over the
    triangulated depths, so that the cameras' scale is the depth's."""
    B, n = forward.shape[:2]
    K = K.double()
    solved = two_view_pose(forward.flatten(0, 1).double(), backward.flatten(0, 1).double(),
                           K.repeat_interleave(n, 0))
    R, t, x0, xv, w = (q.unflatten(0, (B, n)) for q in solved)  # (B, V - 1, ...)
    z0, z1 = depths_in_both(R[:, 0], t[:, 0], x0[:, 0], xv[:, 0])  # (B, H W): view 0's depths
    X = z0[..., None] * x0[:, 0]  # (B, H W, 3) in view 0's frame at the pair (0, 1)'s scale
    good = w[:, 0] * ((z0 > 0) & (z1 > 0))  # (B, H W)
    if depth0 is not None:  # the pair's scale from the predicted depth
        scale = weighted_median(depth0.double() / z0.clamp_min(1e-9), good + 1e-12)  # (B,)
        X, t = X * scale[:, None, None], t * scale[:, None, None]
    w2c = [nas3r.rigid(R[:, 0], t[:, 0])]
    for v in range(1, n):  # views 2..: s = -(a . b) / (b . b), a = x x R X, b = x x t
        a = torch.cross(xv[:, v], X @ R[:, v].transpose(1, 2), dim=-1)  # (B, H W, 3)
        b = torch.cross(xv[:, v], t[:, v, None].expand_as(a), dim=-1)
        bb = (b * b).sum(-1)
        s = weighted_median(-(a * b).sum(-1) / bb.clamp_min(1e-12), good * w[:, v] * bb + 1e-12)
        pose = register_view(R[:, v], s.clamp_min(0)[:, None] * t[:, v], X, xv[:, v],
                             good * w[:, v], 0.5 / K[:, 0, 0])
        w2c.append(nas3r.rigid(*pose))
    w2c = torch.stack(w2c, 1)  # (B, V - 1, 4, 4)
    eye = torch.eye(4, dtype=w2c.dtype, device=w2c.device).expand(B, 1, 4, 4)
    return torch.cat([eye, invert_rigid(w2c)], 1)


@torch.no_grad()
def flow_cameras(flow_net, images, K, depth0=None):
    """The cameras of cameras_from_flows, from the flow network's flows between view 0 and every
    other view. Each view's camera reads its own image and views 0 and 1 only, so no target
    reaches a context output. No gradient. images (B, V, 3, H, W), K (B, V, 3, 3) pixels;
    depth0 (B, H, W) or None (cameras_from_flows) -> c2w (B, V, 4, 4) relative to view 0, view 1
    at distance 1 or at the scale of depth0, images' dtype."""
    B, V = images.shape[:2]
    a = images[:, :1].expand(-1, V - 1, -1, -1, -1).flatten(0, 1)  # (B (V - 1), 3, H, W)
    b = images[:, 1:].flatten(0, 1)
    forward, backward = (f.unflatten(0, (B, V - 1)) for f in
                         (flow_net(a, b)[-1], flow_net(b, a)[-1]))  # (B, V - 1, 2, H, W)
    depth0 = None if depth0 is None else depth0.flatten(1)  # (B, H W)
    return cameras_from_flows(forward, backward, K[:, 0], depth0).to(images.dtype)


def induced_flow(points, K, c2w):
    """The flow from each pixel to where its 3D point lands in another camera, and the point's
    z-depth there. points (N, H, W, 3) world, pixel-aligned in their own view (nas3r.lift_depth);
    K (N, 3, 3) pixels and c2w (N, 4, 4) of the other camera -> flow (N, 2, H, W) pixels (x, y),
    z (N, H, W)."""
    H, W = points.shape[1:3]
    w2c = invert_rigid(c2w)
    X = torch.einsum("nij,nhwj->nhwi", w2c[:, :3, :3], points) + w2c[:, None, None, :3, 3]
    z = X[..., 2]  # (N, H, W)
    uv = torch.einsum("nij,nhwj->nhwi", K[:, :2], X) / z.clamp_min(1e-6)[..., None]  # (N, H, W, 2)
    u = torch.arange(W, device=points.device, dtype=points.dtype) + 0.5
    v = torch.arange(H, device=points.device, dtype=points.dtype)[:, None] + 0.5
    return torch.stack([uv[..., 0] - u, uv[..., 1] - v], 1), z


def flow_per_log_depth(depth, K, c2w, partner, flow):
    """How far each pixel's induced flow (induced_flow) moves when its depth grows by 1 %, per
    unit of log depth, at least 0.5 px: the flow's sensitivity to the depth, large for near
    points and wide baselines, small for far ones. depth (B, Vc, H, W); K, c2w (B, V, ...);
    flow (B Vc, 2, H, W) the induced flow at depth -> (B Vc, H, W) pixels. No gradient."""
    Vc = depth.shape[1]
    with torch.no_grad():
        points = nas3r.lift_depth(1.01 * depth, K[:, :Vc], c2w[:, :Vc])  # (B, Vc, H, W, 3)
        moved, _ = induced_flow(points.flatten(0, 1), K[:, partner].flatten(0, 1),
                                c2w[:, partner].flatten(0, 1))  # (B Vc, 2, H, W)
        return ((moved - flow).norm(dim=1) / math.log(1.01)).clamp_min(0.5)


def shape_only(depth):
    """The depth (B, Vc, H, W) with the same values, but no gradient along each scene's scale as a
    whole (the cameras' scale is the depth's, or fixed): the depth terms below teach its shape.
    Also returns the log of each scene's geometric-mean depth, (B, 1, 1, 1), with its gradient."""
    log_scale = depth.log().mean((1, 2, 3), keepdim=True)  # (B, 1, 1, 1)
    return depth * (log_scale.detach() - log_scale).exp(), log_scale


def flow_depth_loss(flows, depth, K, c2w, middle=None, log_depth=False):
    """The depth's induced-flow term (train.py --flow-depth W, FlowMap's loss, Smith et al. 2024):
    each context view's depth, lifted with the flow cameras, must move its pixels where the flow
    network moves them in its partner context view (view 1 for view 0, view 0 for the others),
    on the forward-backward consistent pixels; a Charbonnier distance in pixels. The flow and
    the cameras are fixed, so only the depth learns from it, and only its shape: the gradient
    that would scale each scene's depth as a whole is taken out (the scale is the cameras').
    With middle, where the cameras' scale is the depth's (flow_scale_from_depth), that free scale
    is held there instead: + (log of each scene's geometric-mean depth / middle)^2.
    With log_depth (train.py --flow-depth-log true), each pixel's distance is divided by its
    flow's sensitivity to the depth (flow_per_log_depth), an error in units of log depth, as the
    abs-rel counts it, so that far points, whose flow barely moves, weigh as much as near ones;
    times the mean sensitivity over the pixels held, so that the term keeps its pixels' scale.
    (The price: a far pixel's flow noise becomes a large error in log depth, and the term then
    scores a range drawn in better than the true depth; EXPERIMENTS.md 7.25.)
    flows: flow_loss's (forward view 0 -> v, backward v -> 0), each (B, V - 1, 2, H, W);
    depth (B, Vc, H, W); K, c2w (B, V, 3 or 4, ...) the prediction's -> 0-dim."""
    B, Vc, H, W = depth.shape
    depth, log_scale = shape_only(depth)
    gauge = 0.0 if middle is None else (log_scale - math.log(middle)).square().mean()
    partner = [1] + [0] * (Vc - 1)
    forward, backward = flows  # view 0 -> 1 is view 0's to its partner, v -> 0 view v's
    # (B Vc, 2, H, W) each: every context view's flow to its partner, and back
    to_partner = torch.cat([forward[:, :1], backward[:, :Vc - 1]], 1).flatten(0, 1)
    from_partner = torch.cat([backward[:, :1], forward[:, :Vc - 1]], 1).flatten(0, 1)
    keep = consistent(to_partner, from_partner)  # (B Vc, H, W)
    points = nas3r.lift_depth(depth, K[:, :Vc], c2w[:, :Vc].detach()).flatten(0, 1)
    flow, z = induced_flow(points, K[:, partner].flatten(0, 1), c2w[:, partner].flatten(0, 1)
                           .detach())  # (B Vc, 2, H, W), (B Vc, H, W)
    keep = (keep & (z.detach() > 0)).to(depth.dtype)
    error = ((flow - to_partner).square().sum(1) + 1e-6).sqrt()  # (B Vc, H, W) pixels
    if log_depth:
        sensitivity = flow_per_log_depth(depth.detach(), K, c2w.detach(), partner, flow.detach())
        mean = (sensitivity * keep).sum() / keep.sum().clamp_min(1)
        error = error / sensitivity * mean
    return (error * keep).sum() / keep.sum().clamp_min(1) + gauge


def warp_depth_loss(images, depth, K, c2w):
    """The depth's inverse-warp photometric term (train.py --warp-depth W; SfMLearner, Zhou et al.
    2017; Monodepth2, Godard et al. 2019): each context pixel, lifted with its depth and the
    predicted cameras, lands in every other view (context and target), whose image is sampled
    there (bilinear) and compared with the pixel's own colour (L1, mean over RGB); per pixel the
    best view counts (Monodepth2's minimum, for occlusions), and pixels that land behind a camera
    or outside every other image are left out. Unlike flow_depth_loss it holds every pixel, not
    only the flow's consistent ones, and reads the images, not the flow network's matches. The
    cameras are fixed, and, as in flow_depth_loss, the gradient that would scale each scene's
    depth as a whole is taken out, so only the depth's shape learns from it.
    images (B, V, 3, H, W); depth (B, Vc, H, W); K, c2w (B, V, 3 or 4, ...) -> 0-dim."""
    Vc, H, W = depth.shape[1:]
    V = images.shape[1]
    depth, _ = shape_only(depth)
    points = nas3r.lift_depth(depth, K[:, :Vc], c2w[:, :Vc].detach())  # (B, Vc, H, W, 3)
    u = torch.arange(W, device=depth.device, dtype=depth.dtype) + 0.5  # (W,) pixel centres
    v = torch.arange(H, device=depth.device, dtype=depth.dtype)[:, None] + 0.5  # (H, 1)
    best = []
    for c in range(Vc):
        errors = []
        for o in [o for o in range(V) if o != c]:  # every other view, context or target
            flow, z = induced_flow(points[:, c], K[:, o], c2w[:, o].detach())  # (B, 2, H, W)
            # where each pixel lands in view o, pixel centre + flow, in grid_sample's [-1, 1]
            grid = torch.stack([2 * (u + flow[:, 0]) / W - 1, 2 * (v + flow[:, 1]) / H - 1],
                               -1)  # (B, H, W, 2)
            seen = (z > 1e-3) & (grid.abs() < 1).all(-1)  # (B, H, W)
            warped = F.grid_sample(images[:, o], grid, align_corners=False,
                                   padding_mode="border")  # (B, 3, H, W)
            error = (warped - images[:, c]).abs().mean(1)  # (B, H, W)
            errors.append(torch.where(seen, error, torch.full_like(error, math.inf)))
        best.append(torch.stack(errors).amin(0))  # (B, H, W)
    best = torch.stack(best)  # (Vc, B, H, W); inf where no other view sees the pixel
    held = torch.isfinite(best)
    return best[held].mean() if held.any() else depth.sum() * 0  # 0, still in the graph


# ----------------------------------------------------------------------------- a diagnostic

ORACLE_PARTS = ("cameras", "depth")


def with_truth(out, batch, part):
    """A diagnostic, never a method (train.py --oracle): the network's output with one half
    replaced by the ground truth and the Gaussian centres lifted again (nas3r.lift_depth), so
    that training asks which half fails to learn. "cameras": the true c2w and K of every view,
    the depth the network's; "depth": the true context depth, the cameras the network's (run it
    with --context-baseline 0: the true depth's scale is the scene's, not the fixed baseline's).
    out: NAS3ROutput; batch: data.Batch with ground truth -> NAS3ROutput."""
    if part not in ORACLE_PARTS:
        raise ValueError(f"--oracle: expected one of {ORACLE_PARTS}, got {part!r}")
    if batch.c2w is None or (part == "depth" and batch.depth is None):
        raise ValueError(f"--oracle {part}: scenes {batch.names} have no ground truth for it")
    n = batch.n_context
    c2w, K, depth = out.c2w, out.K, out.depth
    if part == "cameras":
        c2w, K = batch.c2w.to(c2w), batch.K.to(K)
    else:
        depth = batch.depth[:, :n].to(depth)
    means = nas3r.lift_depth(depth, K[:, :n], c2w[:, :n])  # (B, Vc, H, W, 3)
    return replace(out, c2w=c2w, K=K, depth=depth, means=means.flatten(1, 3))


# ----------------------------------------------------------------------------- test-time tool

@dataclass(frozen=True)
class BundleAdjustConfig:
    """Test-time photometric bundle adjustment of the predicted cameras (bundle_adjust)."""
    steps: int = 40                  # normalised gradient steps: 1/4 resolution, then 1/2
    planes: int = 16                 # inverse-depth planes of the sweep, in the model's range
    rot_step: float = 4.0            # first rotation step (degrees); steps fall 8x geometrically
    move_step: float = 0.3           # first step of the translation direction (unit vector)

    def __post_init__(self):
        if self.steps < 1 or self.planes < 2:
            raise ValueError(f"bundle adjustment: expected steps >= 1 and planes >= 2, "
                             f"got {self.steps} and {self.planes}")


def plane_sweep(g, K, c2w, planes, window=5):
    """Each view against its partner (view 1 for view 0, view 0 for the others): every pixel p of
    view v placed at each depth d_k on its ray, X = d_k K_v^-1 [p + 0.5, 1], moved into the
    partner's camera (c2w_u^-1 c2w_v), projected with K_u; the partner's normalised image is
    sampled there (bilinear, 0 outside) and multiplied with v's own, averaged over a window x
    window box (classical MVS: Collins 1996; MVSNet, Yao et al. 2018). Differentiable in c2w.
    g (B, V, H, W) local_normalise'd; K (B, V, 3, 3); c2w (B, V, 4, 4); planes (D,)
    -> cost (B, V, D, H, W), high where the views agree."""
    B, V, H, W = g.shape
    partners = [1] + [0] * (V - 1)
    to_partner = invert_rigid(c2w[:, partners]) @ c2w  # (B, V, 4, 4): camera v -> camera u
    eye = torch.eye(4, dtype=g.dtype, device=g.device).expand(B, V, 4, 4)
    rays = nas3r.lift_depth(torch.ones_like(g), K, eye)  # (B, V, H, W, 3): K^-1 [p + 0.5, 1]
    turned = torch.einsum("bvij,bvhwj->bvhwi", to_partner[..., :3, :3], rays)
    X = planes.view(-1, 1, 1, 1) * turned[:, :, None] + to_partner[:, :, None, None, None, :3, 3]
    z = X[..., 2].clamp_min(1e-3)  # (B, V, D, H, W); points behind the partner are masked below
    Ku = K[:, partners][:, :, None, None, None]  # (B, V, 1, 1, 1, 3, 3)
    u = Ku[..., 0, 0] * X[..., 0] / z + Ku[..., 0, 2]  # pixel coordinates, centres at + 0.5
    v = Ku[..., 1, 1] * X[..., 1] / z + Ku[..., 1, 2]
    grid = torch.stack([2 * u / W - 1, 2 * v / H - 1], -1)  # (B, V, D, H, W, 2), corners +-1
    warped = F.grid_sample(g[:, partners].flatten(0, 1)[:, None], grid.flatten(0, 1).flatten(1, 2),
                           align_corners=False).view(B, V, len(planes), H, W)
    warped = warped * (X[..., 2] > 1e-3)
    return box_filter(g[:, :, None] * warped, window)  # (B, V, D, H, W)


def match_cost(cost, temperature=0.02):
    """Photometric inconsistency of a plane sweep, per view: 1 - T logsumexp_k(cost_k / T), the
    soft maximum over planes, averaged over pixels; small when every pixel finds a depth at which
    its neighbourhood reappears in the partner view. cost (B, V, D, H, W) -> (B, V)."""
    return 1 - (temperature * torch.logsumexp(cost / temperature, dim=2)).mean((-2, -1))


def downsample_view(images, K, factor):
    """Average-pool images (B, V, 3, H, W) by an integer factor, K (B, V, 3, 3) with them."""
    small = F.avg_pool2d(images.flatten(0, 1), factor).unflatten(0, images.shape[:2])
    return small, K * K.new_tensor([1 / factor, 1 / factor, 1.0])[:, None]


def group_scores(terms, n_context):
    """(B, V) per-view terms -> the score each view's camera is judged by: the context views'
    sum for every context view (they move together), a target's own term for each target."""
    group = terms[:, :n_context].sum(1, keepdim=True).expand(-1, n_context)
    return torch.cat([group, terms[:, n_context:]], 1)


def bundle_adjust(images, K, c2w, n_context, near, far, cfg=BundleAdjustConfig()):
    """Photometric bundle adjustment of the cameras c2w (B, V, 4, 4), view 0 fixed at I.

    Every other view gets a rotation increment w (R <- R q(w), q the quaternion [1, w / 2]) and
    a change of its translation's direction (its length, the scene's free scale, is kept), chosen
    by normalised gradient descent on the match_cost of the plane sweep against its partner:
    direct alignment with the depth marginalised over planes, in the spirit of DSO (Engel et al.
    2018) and BA-Net (Tang and Tan 2019). Coarse to fine: the first half of the steps at 1/4
    resolution (a wider basin), the rest at 1/2; step sizes fall 8x. A context camera moves by
    the context views' terms alone and each target by its own, so no context camera reads a
    target image, and each keeps its best iterate at 1/2 resolution (never worse than the
    start). images (B, V, 3, H, W) in [0, 1]; K (B, V, 3, 3); near, far: the depth range
    -> refined c2w (B, V, 4, 4), detached.
    """
    images, K, c2w = images.detach(), K.detach(), c2w.detach()
    planes = 1 / torch.linspace(1 / near, 1 / far, cfg.planes, dtype=c2w.dtype, device=c2w.device)
    pyramid = {f: (local_normalise(x), k) for f in (4, 2)
               for x, k in [downsample_view(images, K, f)]}
    dist = c2w[:, 1:, :3, 3].norm(dim=-1, keepdim=True)  # (B, V - 1, 1), kept
    start = c2w[:, 1:, :3, 3] / dist.clamp_min(1e-6)  # (B, V - 1, 3) translation directions

    def apply(w, d):  # rotation increments w and directions d (B, V - 1, 3) -> c2w (B, V, 4, 4)
        R = c2w[:, 1:, :3, :3] @ quat_to_rotmat(torch.cat([torch.ones_like(w[..., :1]), w / 2], -1))
        return torch.cat([c2w[:, :1], nas3r.rigid(R, dist * F.normalize(d, dim=-1))], 1)

    def terms(f, c):  # the plane sweep's match cost at 1/f resolution -> (B, V)
        g, K_f = pyramid[f]
        return match_cost(plane_sweep(g, K_f, c, planes))

    best = c2w
    best_score = group_scores(terms(2, c2w), n_context)  # (B, V)
    w, d = torch.zeros_like(start), start.clone()
    unit = lambda x: x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # noqa: E731
    for i in range(cfg.steps + 1):  # the last pass only scores the last iterate
        f = 4 if i < cfg.steps // 2 else 2
        with torch.enable_grad():
            w, d = w.requires_grad_(), d.requires_grad_()
            c = apply(w, d)
            t = terms(f, c)  # (B, V)
            gw, gd = torch.autograd.grad(t.sum(), [w, d])
        if f == 2:  # the iterate this step starts from is a candidate
            score = group_scores(t.detach(), n_context)
            better = score < best_score  # (B, V)
            best = torch.where(better[..., None, None], c.detach(), best)
            best_score = torch.minimum(score, best_score)
        if i == cfg.steps:
            break
        decay = 0.125 ** (i / max(1, cfg.steps - 1))
        w = (w - math.radians(cfg.rot_step) * decay * unit(gw)).detach()
        d = (d - cfg.move_step * decay * unit(gd)).detach()
    return best


def bundle_adjusted(out, images, n_context, near, far, cfg=BundleAdjustConfig()):
    """A NAS3ROutput with its cameras refined by bundle_adjust and its Gaussian centres lifted
    again from the same depth along the refined rays (nas3r.lift_depth); all else unchanged."""
    c2w = bundle_adjust(images, out.K, out.c2w, n_context, near, far, cfg)
    ctx = slice(0, n_context)
    means = nas3r.lift_depth(out.depth, out.K[:, ctx], c2w[:, ctx])  # (B, Vc, H, W, 3)
    return replace(out, c2w=c2w, means=means.flatten(1, 3))
