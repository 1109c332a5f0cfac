"""eval.py: from a checkpoint to the numbers of the paper's tables, to pictures and to exports.

The protocol, for every scene of an evaluation index
{scene name: {"context": [i, j, ...], "target": [k, ...]}}:

  1. the model sees the context and target images and predicts every view's camera and the
     context views' depth and 3D Gaussians (nas3r.py);
  2. the targets are rendered with their *predicted* cameras, without test-time alignment to
     the ground truth (train.render_targets);
  3. novel views: PSNR, SSIM (Wang et al. 2004) and LPIPS (Zhang et al. 2018) against the real
     target images, all on images clipped to [0, 1];
  4. pose: the relative pose of the last context view w.r.t. the first, predicted against ground
     truth: rotation error, translation-direction error, their maximum, and its AUC at 5, 10 and
     20 degrees (the protocol of SuperGlue, Sarlin et al. 2020, used on RE10K since); with more
     than two context views (--n-context N) also the AUC over every pair of context views, as
     the paper reports it for 5 and 10 views;
  5. depth, where the data has it: abs-rel and tau < 1.25 after per-image median scaling, since
     predictions are only defined up to scale, and the per-scene correlation with the truth
     (a depth that is one template for every scene correlates about 0).

The network alone is always the first column. A test-time measure (beyond_paper.py: the
photometric bundle adjustment of --bundle-adjust-steps) is applied to the network's output only
when asked for, and reported in its own column, never in the network's. Every number stands
beside a baseline that needs no learning, which is what makes numbers from small scenes honest:
for pose the data's constant prior (identity rotation plus the training split's mean translation
direction; identity with no translation has no direction and would score 0), for novel views the
nearest context image copied as the "rendering", for depth a constant map. Where the index spans
several frame gaps (or carries overlap labels) the table is repeated per bin. LPIPS needs
pretrained VGG16 and LPIPS weights (train.find_lpips_weights); without them it reads n/a.

Pictures: render | target | error strips, depth maps with a colour bar, predicted against
ground-truth camera frustums (the paper's pose-trajectory figure) and a fly-through GIF along a
camera path interpolated between the context cameras. Exports: the predicted Gaussians as a
standard 3DGS .ply (Kerbl et al. 2023) and the predicted cameras as an instant-ngp
transforms.json.

    python eval.py --ckpt runs/tiny/ckpt.pt                       # procedural test scenes
    python eval.py --ckpt runs/tiny/ckpt.pt --bundle-adjust-steps 40   # + a test-time measure
    python eval.py --ckpt runs/tiny/ckpt.pt --split val           # train.py's validation scenes
    python eval.py --ckpt runs/tiny/ckpt.pt --n-context 5         # 5 context views, all pairs
    python eval.py --ckpt RUN/ckpt.pt --data PATH --index FILE    # a real data set + its index
    python eval.py --ckpt RUN/ckpt.pt --images DIR                # your own photos, 2 or more

Each writes metrics.json, its tables and pictures of 4 scenes into a folder of its own,
RUN/eval/<what was evaluated> (or --out), and refuses to overwrite an earlier one unless asked.
Shapes and camera conventions (B, V, Vc, Vt, N, M, H, W; OpenCV c2w; K in pixels; wxyz
quaternions; z-depth) are those written once in render.py's docstring.
"""
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import matplotlib
import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.figure import Figure

import beyond_paper
import data
import nas3r
import render
import train

# ----------------------------------------------------------------------------- image metrics


def _check_image_pair(pred, target, min_size=1):
    if pred.dim() < 3 or pred.shape != target.shape:
        raise ValueError(f"pred, target: expected two images of one shape (..., C, H, W), "
                         f"got {tuple(pred.shape)} and {tuple(target.shape)}")
    if min(pred.shape[-2:]) < min_size:
        raise ValueError(f"pred, target: expected H, W >= {min_size}, got {tuple(pred.shape[-2:])}")


def psnr(pred, target):
    """Peak signal-to-noise ratio in dB for data range 1; identical images give +inf.

    pred, target: (..., C, H, W). Returns (...), one value per image.
    """
    _check_image_pair(pred, target)
    mse = (pred - target).square().mean(dim=(-3, -2, -1))  # (...)
    return -10 * torch.log10(mse)


def gaussian_window(size, sigma, like):
    """Normalised 1D Gaussian of `size` taps centred on the middle one (scipy.ndimage's kernel)."""
    x = torch.arange(size, device=like.device, dtype=like.dtype) - (size - 1) / 2
    g = torch.exp(-x.square() / (2 * sigma**2))
    return g / g.sum()


def ssim(pred, target, window=11, sigma=1.5):
    """Mean structural similarity (Wang et al. 2004, Eq. 13) for data range 1.

    pred, target: (..., C, H, W). Returns (...), one value per image.
    The definition of skimage's structural_similarity(gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1, channel_axis=...): local means, variances and
    covariance under an 11-tap Gaussian window, C1 = 0.01^2, C2 = 0.03^2, and the SSIM map
    averaged over channels and pixels. Borders: skimage filters with reflected borders and then
    crops (window - 1) / 2 pixels from every side before averaging, so only pixels whose whole
    window lies inside the image count; a 'valid' convolution computes exactly those pixels.
    """
    _check_image_pair(pred, target, min_size=window)
    H, W = pred.shape[-2:]
    x = pred.reshape(-1, 1, H, W)  # (B*C, 1, H, W): every channel on its own
    y = target.reshape(-1, 1, H, W)
    g = gaussian_window(window, sigma, pred)
    moments = torch.cat([x, y, x * x, y * y, x * y])  # (5*B*C, 1, H, W)
    moments = F.conv2d(moments, g.view(1, 1, 1, -1))  # separable window: rows ...
    moments = F.conv2d(moments, g.view(1, 1, -1, 1))  # ... then columns, (5*B*C, 1, H-10, W-10)
    mu_x, mu_y, xx, yy, xy = moments.chunk(5)
    var_x, var_y, cov = xx - mu_x**2, yy - mu_y**2, xy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    ssim_map = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)
                / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)))
    return ssim_map.reshape(*pred.shape[:-3], -1).mean(-1)  # (..., C*H'*W') -> (...)


# ----------------------------------------------------------------------------- pose metrics


def relative_pose(c2w, i=0, j=-1):
    """Pose of view j in view i's frame, inv(c2w_i) c2w_j.  (..., V, 4, 4) -> (..., 4, 4)."""
    return render.invert_rigid(c2w[..., i, :, :]) @ c2w[..., j, :, :]


def _cpu64(x):
    return x.detach().cpu().double()


def rotation_error(R_pred, R_gt):
    """Geodesic angle acos((tr(R_pred^T R_gt) - 1) / 2) in degrees.  (..., 3, 3) -> (...).

    Computed in float64 on the CPU: acos near 1 needs the precision (and MPS has no float64).
    """
    R_pred, R_gt = _cpu64(R_pred), _cpu64(R_gt)
    trace = (R_pred.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1)  # (...)
    return torch.rad2deg(torch.acos(((trace - 1) / 2).clamp(-1, 1)))


def translation_error(t_pred, t_gt, eps=1e-12):
    """Angle between translation directions in degrees, folded to min(e, 180 - e).
    (..., 3) -> (...), in float64 on the CPU.

    Folding forgives a flipped sign (the RE10K protocol). A zero translation has no direction;
    it scores 90 degrees, the worst folded angle, so predicting no motion can never score well.
    """
    t_pred, t_gt = _cpu64(t_pred), _cpu64(t_gt)
    n_pred, n_gt = t_pred.norm(dim=-1), t_gt.norm(dim=-1)  # (...)
    cos = (t_pred * t_gt).sum(-1) / (n_pred * n_gt).clamp_min(eps)
    e = torch.rad2deg(torch.acos(cos.clamp(-1, 1)))
    e = torch.minimum(e, 180 - e)
    return torch.where((n_pred < eps) | (n_gt < eps), torch.full_like(e, 90.0), e)


def pose_errors(c2w_pred, c2w_gt):
    """Errors of the last view's pose relative to the first, in degrees (module docstring).

    c2w_pred, c2w_gt: (..., V, 4, 4), V >= 2. Returns a dict of (...) tensors: "rot", "trans" and
    "pose" = max(rot, trans). Invariant to a rigid transform of either trajectory and to scaling
    its translations, as both are removed by the relative pose and the direction.
    """
    shape = c2w_pred.shape
    if shape != c2w_gt.shape or len(shape) < 3 or shape[-3] < 2 or shape[-2:] != (4, 4):
        raise ValueError(f"c2w_pred, c2w_gt: expected (..., V >= 2, 4, 4) each, "
                         f"got {tuple(c2w_pred.shape)} and {tuple(c2w_gt.shape)}")
    rel_pred, rel_gt = relative_pose(c2w_pred), relative_pose(c2w_gt)  # (..., 4, 4)
    rot = rotation_error(rel_pred[..., :3, :3], rel_gt[..., :3, :3])
    trans = translation_error(rel_pred[..., :3, 3], rel_gt[..., :3, 3])
    return {"rot": rot, "trans": trans, "pose": torch.maximum(rot, trans)}


def pair_pose_errors(c2w_pred, c2w_gt):
    """max(rot, trans) of every pair i < j of views, pose_errors of views (i, j), in pair order
    (0, 1), (0, 2), .., (V - 2, V - 1). c2w_pred, c2w_gt: (V, 4, 4) -> (V (V - 1) / 2,)."""
    V = c2w_gt.shape[-3]
    pairs = [[i, j] for i in range(V) for j in range(i + 1, V)]
    return torch.stack([pose_errors(c2w_pred[p], c2w_gt[p])["pose"] for p in pairs])


def pose_auc(errors, thresholds=(5, 10, 20)):
    """Area under the recall-vs-error curve up to each threshold, in percent.

    errors: sequence or tensor of N pose errors in degrees (non-finite counts as a failure).
    The curve: errors sorted, recall (i + 1) / N, with a leading (0, 0); integrated with the
    trapezoid rule up to the threshold (where it is held flat) and divided by the threshold.
    All errors zero give 100; all above the threshold give 0.
    """
    e = np.asarray(torch.as_tensor(errors, dtype=torch.float64).cpu(), dtype=np.float64).ravel()
    if e.size == 0:
        raise ValueError("errors: expected at least one pose error, got none")
    e = np.sort(np.where(np.isfinite(e), e, np.inf))
    recall = np.arange(1, e.size + 1) / e.size
    e, recall = np.concatenate([[0.0], e]), np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        k = np.searchsorted(e, t)  # points with error < t (the leading 0 included)
        x = np.concatenate([e[:k], [t]])
        y = np.concatenate([recall[:k], [recall[k - 1]]])
        aucs.append(float(np.sum((y[1:] + y[:-1]) / 2 * np.diff(x)) / t * 100))
    return aucs


def mean_translation_direction(c2w):
    """The pose prior's translation: the mean unit direction of the relative translation of the
    last view in the first view's frame over S scenes.  c2w: (S, V, 4, 4). Returns (3,)."""
    t = relative_pose(_cpu64(c2w))[:, :3, 3]  # (S, 3)
    t = t[t.norm(dim=-1) > 1e-12]
    if len(t) == 0:
        raise ValueError("c2w: every relative translation is zero, the prior has no direction")
    return F.normalize(F.normalize(t, dim=-1).mean(0), dim=0)


def prior_c2w(direction, like, n_views=2):
    """The pose prior as a trajectory: every view with identity rotation, view k translated by
    k `direction` (3,), so every pair i < j has the prior's relative pose (the identity and that
    direction). Returns (n_views, 4, 4) like `like`."""
    c2w = torch.eye(4, dtype=like.dtype, device=like.device).repeat(n_views, 1, 1)
    c2w[:, :3, 3] = torch.arange(n_views).to(like)[:, None] * direction.to(like)  # (n_views, 3)
    return c2w


# ----------------------------------------------------------------------------- depth metrics


def depth_metrics(pred, gt, valid=None):
    """Absolute relative error and inlier ratio tau after per-image median scaling.

    pred, gt: (..., H, W) z-depth; valid: optional (..., H, W) bool, and only pixels with a finite
    gt > 0 count. Each prediction is first multiplied by median(gt) / median(pred) over its valid
    pixels (torch's median: the lower middle value for an even count), because depth is only
    predicted up to scale. Returns (abs_rel (...), tau (...) in percent), with
    abs_rel = mean |pred - gt| / gt and tau = % of pixels with max(pred / gt, gt / pred) < 1.25.
    """
    if pred.shape != gt.shape or pred.dim() < 2:
        raise ValueError(f"pred, gt: expected depth maps of one shape (..., H, W), "
                         f"got {tuple(pred.shape)} and {tuple(gt.shape)}")
    ok = torch.isfinite(gt) & (gt > 0) & torch.isfinite(pred)
    if valid is not None:
        ok = ok & valid
    nan = torch.full_like(gt, float("nan"))
    p = torch.where(ok, pred, nan).flatten(-2)  # (..., H*W), invalid pixels as NaN
    g = torch.where(ok, gt, nan).flatten(-2)
    p = p * (g.nanmedian(-1).values / p.nanmedian(-1).values).unsqueeze(-1)
    abs_rel = ((p - g).abs() / g).nanmean(-1)
    inlier = (torch.maximum(p / g, g / p) < 1.25).to(p.dtype)
    tau = torch.where(ok.flatten(-2), inlier, nan.flatten(-2)).nanmean(-1) * 100
    return abs_rel, tau


# ----------------------------------------------------------------------------- camera paths


def rotmat_to_quat(R):
    """wxyz unit quaternions from rotation matrices.  (..., 3, 3) -> (..., 4).

    Each of the four rows below equals 4 q_k q for one component k (Shepperd 1978); the row with
    the largest 4 q_k^2 is the best conditioned and is normalised.
    """
    m = R.unbind(-1)  # columns
    m00, m10, m20 = m[0].unbind(-1)
    m01, m11, m21 = m[1].unbind(-1)
    m02, m12, m22 = m[2].unbind(-1)
    rows = torch.stack([
        torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
        torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
        torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
        torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
    ], -2)  # (..., 4, 4)
    best = rows.diagonal(dim1=-2, dim2=-1).argmax(-1)  # (...)
    q = rows.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)  # (..., 4)
    return F.normalize(q, dim=-1)


def slerp(q0, q1, t):
    """Spherical linear interpolation of unit quaternions (Shoemake 1985) along the shorter arc.

    q0, q1: (4,); t: (T,) in [0, 1]. Returns (T, 4)."""
    dot = (q0 * q1).sum()
    q1 = torch.where(dot < 0, -q1, q1)  # q and -q are one rotation: take the shorter way
    theta = torch.acos(dot.abs().clamp(max=1.0))
    if theta < 1e-4:  # nearly equal: linear interpolation is exact to first order
        return F.normalize(q0 + t[:, None] * (q1 - q0), dim=-1)
    w0 = torch.sin((1 - t) * theta) / torch.sin(theta)  # (T,)
    w1 = torch.sin(t * theta) / torch.sin(theta)
    return w0[:, None] * q0 + w1[:, None] * q1


def interpolate_cameras(c2w, n_frames):
    """A closed fly-through path through the cameras c2w (V, 4, 4), in order and back.

    The path parameter s(u) = (V - 1)(1 - cos 2 pi u) / 2 eases from camera 0 to camera V-1 and
    back, so the GIF loops; between neighbouring cameras the rotation is slerped and the position
    lerped. Returns (n_frames, 4, 4).
    """
    if c2w.dim() != 3 or c2w.shape[1:] != (4, 4) or len(c2w) < 2 or n_frames < 2:
        raise ValueError(f"c2w, n_frames: expected (V >= 2, 4, 4) and n_frames >= 2, "
                         f"got {tuple(c2w.shape)} and {n_frames}")
    u = torch.arange(n_frames, dtype=c2w.dtype, device=c2w.device) / n_frames
    s = (len(c2w) - 1) * (1 - torch.cos(2 * math.pi * u)) / 2  # (T,)
    seg = s.floor().long().clamp(max=len(c2w) - 2)  # (T,) segment index
    t = s - seg  # (T,) position inside the segment
    quats = rotmat_to_quat(c2w[:, :3, :3])  # (V, 4)
    path = torch.eye(4, dtype=c2w.dtype, device=c2w.device).repeat(n_frames, 1, 1)  # (T, 4, 4)
    for i in range(n_frames):
        q = slerp(quats[seg[i]], quats[seg[i] + 1], t[i : i + 1])  # (1, 4)
        path[i, :3, :3] = render.quat_to_rotmat(q)[0]
        path[i, :3, 3] = torch.lerp(c2w[seg[i], :3, 3], c2w[seg[i] + 1, :3, 3], t[i])
    return path


def align_trajectory(c2w_pred, c2w_gt):
    """Express a predicted trajectory in the ground truth's world for plotting: the first cameras
    are made to coincide and the camera offsets from it are scaled by the ratio of the summed
    distances (the model's world has no absolute scale).  (V, 4, 4) each -> (V, 4, 4)."""
    to_gt = c2w_gt[0] @ render.invert_rigid(c2w_pred[0])  # (4, 4)
    aligned = to_gt @ c2w_pred  # (V, 4, 4)
    offsets = aligned[:, :3, 3] - aligned[:1, :3, 3]  # (V, 3)
    gt_offsets = c2w_gt[:, :3, 3] - c2w_gt[:1, :3, 3]
    length = offsets.norm(dim=-1).sum()
    scale = gt_offsets.norm(dim=-1).sum() / length if length > 0 else 1.0
    aligned = aligned.clone()
    aligned[:, :3, 3] = aligned[:1, :3, 3] + scale * offsets
    return aligned


# ----------------------------------------------------------------------------- exports


def ply_property_names(n_rest):
    """The vertex properties of a 3DGS .ply with n_rest higher-order SH numbers."""
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def write_ply(path, means, quats, scales, opacities, sh, max_sh_degree=3):
    """Write one scene's Gaussians as a standard 3DGS .ply (the layout of Kerbl et al.'s code).

    means (N, 3); quats (N, 4) wxyz; scales (N, 3) > 0; opacities (N,) in [0, 1]; sh (N, M, 3).
    Binary little-endian float32 properties x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2
    rot_0..3: normals zero, f_rest channel-major (all red coefficients, then green, then blue),
    opacity as a logit, scales as logs and quaternions unit, because viewers apply sigmoid, exp
    and normalisation when loading. SH bands above max_sh_degree are dropped (the common viewers
    read degree 3 at most).
    """
    N, M = sh.shape[0], sh.shape[1]
    expected = {"means": (N, 3), "quats": (N, 4), "scales": (N, 3), "opacities": (N,),
                "sh": (N, M, 3)}
    for name, value in zip(expected, (means, quats, scales, opacities, sh)):
        if tuple(value.shape) != expected[name]:
            raise ValueError(f"{name}: expected shape {expected[name]}, got {tuple(value.shape)}")
    if math.isqrt(M) ** 2 != M:
        raise ValueError(f"sh: expected (d + 1)^2 coefficients per channel, got {M}")
    sh = sh[:, : (min(math.isqrt(M) - 1, max_sh_degree) + 1) ** 2]  # (N, M', 3)
    rest = sh[:, 1:].transpose(1, 2).reshape(N, -1)  # (N, 3 (M' - 1)), channel-major as in 3DGS
    opacities = opacities.clamp(1e-6, 1 - 1e-6)
    columns = [means, torch.zeros_like(means), sh[:, 0], rest,
               torch.logit(opacities)[:, None], scales.log(), F.normalize(quats, dim=-1)]
    table = torch.cat([c.detach().float().cpu() for c in columns], dim=1).numpy()  # (N, P)
    names = ply_property_names(rest.shape[1])
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {N}\n"
              + "".join(f"property float {n}\n" for n in names) + "end_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(table.astype("<f4").tobytes())


def read_ply(path):
    """Read a 3DGS .ply written by write_ply (or by the 3DGS code) back into activated values:
    a dict of float32 tensors means (N, 3), quats (N, 4), scales (N, 3), opacities (N,),
    sh (N, M, 3)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"read_ply: no such file: {path}")
    with open(path, "rb") as f:
        header = [f.readline().decode("ascii", "replace").strip()]
        while header[-1] != "end_header":
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: expected a .ply header ending in end_header")
            header.append(line.decode("ascii", "replace").strip())
        body = f.read()
    if header[:2] != ["ply", "format binary_little_endian 1.0"]:
        raise ValueError(f"{path}: expected a binary little-endian .ply, got header {header[:2]}")
    props = [line.split() for line in header if line.startswith("property")]
    if any(p[1] != "float" for p in props):
        raise ValueError(f"{path}: expected float properties only, got {[p[1] for p in props]}")
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    names = [p[2] for p in props]
    table = np.frombuffer(body, dtype="<f4", count=n * len(names)).reshape(n, len(names))
    col = {name: torch.from_numpy(table[:, i].copy()) for i, name in enumerate(names)}
    stack = lambda *keys: torch.stack([col[k] for k in keys], dim=-1)  # noqa: E731
    n_rest = sum(name.startswith("f_rest_") for name in names)
    rest = torch.zeros(n, 0)  # SH degree 0 has no f_rest
    if n_rest:
        rest = stack(*(f"f_rest_{i}" for i in range(n_rest)))  # (N, 3 (M - 1))
    rest = rest.reshape(n, 3, n_rest // 3).transpose(1, 2)  # (N, M - 1, 3), channel-major on file
    sh = torch.cat([stack("f_dc_0", "f_dc_1", "f_dc_2")[:, None], rest], dim=1)  # (N, M, 3)
    return {"means": stack("x", "y", "z"), "quats": stack("rot_0", "rot_1", "rot_2", "rot_3"),
            "scales": stack("scale_0", "scale_1", "scale_2").exp(),
            "opacities": torch.sigmoid(col["opacity"]), "sh": sh}


def write_transforms(path, c2w, K, image_size, file_paths=None):
    """Write cameras as an instant-ngp transforms.json (the NeRF world convention).

    c2w (V, 4, 4) OpenCV; K (V, 3, 3) pixels; image_size (H, W). instant-ngp and NeRF use OpenGL
    camera axes (x right, y up, z backward), so the camera's y and z axes are flipped:
    c2w_gl = c2w_cv diag(1, -1, -1, 1). Shared intrinsics come from view 0, every frame also
    carries its own.
    """
    H, W = image_size
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    c2w_gl = c2w.detach().double().cpu() @ flip  # (V, 4, 4)
    K = K.detach().double().cpu()

    def camera(k):
        return {"fl_x": k[0, 0].item(), "fl_y": k[1, 1].item(), "cx": k[0, 2].item(),
                "cy": k[1, 2].item(), "w": W, "h": H,
                "camera_angle_x": 2 * math.atan(W / (2 * k[0, 0].item())),
                "camera_angle_y": 2 * math.atan(H / (2 * k[1, 1].item()))}

    names = file_paths or [f"{v:03d}.png" for v in range(len(c2w_gl))]
    frames = [{"file_path": str(name), "transform_matrix": m.tolist(), **camera(k)}
              for name, m, k in zip(names, c2w_gl, K)]
    with open(path, "w") as f:
        json.dump({**camera(K[0]), "frames": frames}, f, indent=2)


# ----------------------------------------------------------------------------- pictures

ERROR_GAIN = 4  # error strips show 4 |render - target|, so an error of 0.25 is full scale


def _to_uint8(image):
    return (np.clip(image, 0, 1) * 255).round().astype(np.uint8)


def _upscale(image, min_size=256):
    """Nearest-neighbour upscaling so that 32 or 64 pixel images are visible in a viewer."""
    k = max(1, min_size // image.shape[0])
    return image.repeat(k, axis=0).repeat(k, axis=1)


def error_strip(pred, target):
    """Rows of render | target | error, one row per view, as a uint8 image.

    pred, target: (V, 3, H, W) in [0, 1]. Returns (V H', 3 W', 3) with nearest upscaling; the
    error column is ERROR_GAIN x the channel-mean absolute error in the magma colour map.
    """
    _check_image_pair(pred, target)
    p = pred.permute(0, 2, 3, 1).detach().cpu().float().numpy()  # (V, H, W, 3)
    t = target.permute(0, 2, 3, 1).detach().cpu().float().numpy()
    err = np.clip(ERROR_GAIN * np.abs(p - t).mean(-1), 0, 1)  # (V, H, W)
    e = matplotlib.colormaps["magma"](err)[..., :3]  # (V, H, W, 3)
    rows = [np.concatenate([p[v], t[v], e[v]], axis=1) for v in range(len(p))]
    return _upscale(_to_uint8(np.concatenate(rows, axis=0)))


def save_error_strip(path, pred, target, name=""):
    """Labelled rows of render | target | error, one per target view (PNG, about 280 px a
    panel): the error is ERROR_GAIN x the channel-mean absolute error in the magma colour map.
    pred, target (Vt, 3, H, W) in [0, 1]."""
    p = pred.permute(0, 2, 3, 1).detach().cpu().float().numpy()  # (V, H, W, 3)
    t = target.permute(0, 2, 3, 1).detach().cpu().float().numpy()
    err = matplotlib.colormaps["magma"](np.clip(ERROR_GAIN * np.abs(p - t).mean(-1), 0, 1))
    panels = [[p[v], t[v], err[v, ..., :3]] for v in range(len(p))]
    train.save_image_grid(path, panels, ["render, predicted camera", "target",
                                         f"{ERROR_GAIN} x |error|"],
                          [f"target {v}" for v in range(len(p))], f"scene {name}".strip())


def depth_figure(pred, gt=None, images=None, path=None):
    """Depth maps with a shared colour bar: [image |] prediction [| ground truth] per row.

    pred, gt: (V, H, W) z-depth; images (V, 3, H, W). With ground truth the prediction is shown
    median-scaled to it (depth is up to scale, as in depth_metrics). Saved to `path` if given.
    """
    pred = pred.detach().cpu().double()
    columns = []
    if images is not None:
        columns.append(("image", images.detach().cpu().permute(0, 2, 3, 1).float()))  # (V, H, W, 3)
    if gt is None:
        columns.append(("predicted", pred))
        ref, label = pred.flatten(), "predicted z-depth (model units)"
    else:
        gt = gt.detach().cpu().double()
        ok = torch.isfinite(gt) & (gt > 0)
        scale = torch.stack([g[o].median() / p[o].median() for p, g, o in zip(pred, gt, ok)])
        columns += [("predicted, median-scaled", pred * scale[:, None, None]), ("ground truth", gt)]
        ref, label = gt[ok], "z-depth (ground-truth units)"
    vmin, vmax = np.percentile(ref.numpy(), [2, 98])
    fig = Figure(figsize=(2.6 * len(columns) + 0.8, 2.4 * len(pred)), layout="constrained")
    axes = fig.subplots(len(pred), len(columns), squeeze=False)
    for v, row in enumerate(axes):
        for ax, (title, maps) in zip(row, columns):
            shown = ax.imshow(maps[v].numpy(), cmap="viridis", vmin=vmin, vmax=vmax)
            ax.set_title(f"{title}, view {v}", fontsize=10)
            ax.set_axis_off()
    fig.colorbar(shown, ax=axes, label=label)
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig


def frustum_segments(c2w, K, image_size, size):
    """Line segments of camera frustums: apex to the four image corners at depth `size`, and the
    image rectangle.  c2w (V, 4, 4); K (V, 3, 3). Returns (V, 8, 2, 3) world points."""
    H, W = image_size
    corners = torch.tensor([[0, 0, 1], [W, 0, 1], [W, H, 1], [0, H, 1]], dtype=c2w.dtype)  # (4, 3)
    rays = corners @ torch.linalg.inv(K).transpose(-1, -2)  # (V, 4, 3) camera rays, z = 1
    pts = rays * size @ c2w[:, :3, :3].transpose(-1, -2) + c2w[:, None, :3, 3]  # (V, 4, 3)
    apex = c2w[:, None, :3, 3].expand_as(pts)  # (V, 4, 3)
    sides = torch.stack([apex, pts], dim=2)  # (V, 4, 2, 3)
    rims = torch.stack([pts, pts.roll(-1, dims=1)], dim=2)  # (V, 4, 2, 3)
    return torch.cat([sides, rims], dim=1)


def _equal_axes(ax, points):
    """One scale on all three axes of a 3D plot of world points (P, 3) drawn as (x, z, -y)."""
    mid = ((points.amax(0) + points.amin(0)) / 2).tolist()
    half = (points.amax(0) - points.amin(0)).max().item() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[2] - half, mid[2] + half)
    ax.set_zlim(-mid[1] - half, -mid[1] + half)
    ax.set_box_aspect((1, 1, 1), zoom=0.85)  # zoom: room for the axis labels
    ax.set_xlabel("x")
    ax.set_ylabel("z (forward)")
    ax.set_zlabel("-y (up)")


def camera_figure(c2w_pred, K, image_size, c2w_gt=None, path=None):
    """3D plot of predicted (blue) and ground-truth (black) camera frustums.

    c2w_pred, c2w_gt: (V, 4, 4); K (V, 3, 3). With ground truth the prediction is aligned to it
    first (align_trajectory: first cameras coincide, offsets scaled to the ground truth's length).
    Plotted as (x, z, -y) so that the OpenCV "down" axis of the first camera points down.
    """
    c2w_pred, K = c2w_pred.detach().cpu().double(), K.detach().cpu().double()
    trajectories = [("predicted", "tab:blue", 1.0, c2w_pred)]
    title = "predicted cameras (model units)"
    if c2w_gt is not None:
        c2w_gt = c2w_gt.detach().cpu().double()
        trajectories = [("ground truth", "black", 2.0, c2w_gt),  # wider: visible under a match
                        ("predicted", "tab:blue", 1.0, align_trajectory(c2w_pred, c2w_gt))]
        title = "cameras: first frames coincide, predicted scaled to the ground-truth path length"
    centres = torch.cat([c[:, :3, 3] for *_, c in trajectories])  # (2 V, 3)
    extent = (centres - centres[0]).norm(dim=-1).max().item()
    size = 0.3 * extent if extent > 0 else 0.3
    fig = Figure(figsize=(6, 6), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    for label, color, width, c2w in trajectories:
        for segments in frustum_segments(c2w, K, image_size, size):
            for a, b in segments.numpy():
                ax.plot([a[0], b[0]], [a[2], b[2]], [-a[1], -b[1]], color=color, lw=width)
        x, y, z = c2w[:, :3, 3].numpy().T
        ax.plot(x, z, -y, "o-", color=color, lw=width, ms=3, label=label)
    _equal_axes(ax, torch.cat([centres, centres + size, centres - size]))
    ax.legend(loc="upper left", fontsize=10)
    ax.set_title(title, fontsize=10)
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig


def render_path(out, c2w, K, image_size, item=0, chunk=8):
    """Render batch item `item` of a model output from the cameras c2w (T, 4, 4) with the
    intrinsics K (3, 3). Returns (T, H, W, 3) colours in [0, 1]."""
    g = [x[item : item + 1] for x in (out.means, out.quats, out.scales, out.opacities, out.sh)]
    frames = []
    for c in c2w.split(chunk):
        w2c = render.invert_rigid(c)[None]  # (1, T', 4, 4)
        frames.append(render.rasterize(*g, w2c, K.expand(1, len(c), 3, 3), image_size).color[0])
    return torch.cat(frames).clamp(0, 1)


def save_flythrough(path, out, n_context, image_size, n_frames=36, fps=12):
    """A looping GIF of novel views along interpolate_cameras(context cameras) of batch item 0,
    rendered with view 0's predicted intrinsics."""
    c2w = interpolate_cameras(out.c2w[0, :n_context], n_frames)  # (T, 4, 4)
    frames = render_path(out, c2w, out.K[0, 0], image_size)  # (T, H, W, 3)
    frames = np.stack([_upscale(_to_uint8(f)) for f in frames.cpu().float().numpy()])
    iio.imwrite(path, frames, extension=".gif", duration=1000 / fps, loop=0)


# ----------------------------------------------------------------------------- evaluation

OVERLAP_BINS = (0.3, 0.55)  # small < 0.3 <= medium < 0.55 <= large, the RE10K split of NoPoSplat
BASELINES = {"nvs": "nearest context image", "depth": "constant depth",
             "pose": "identity rotation + mean training translation direction"}


def entry_frames(entry):
    """Frame indices of an index entry in model order [context..., target...]."""
    return list(entry["context"]) + list(entry["target"])


def bin_label(entry):
    """The bin an index entry is reported in: its overlap where the index has one (a label or a
    number cut at OVERLAP_BINS), else its frame gap (given, or last minus first context frame)."""
    overlap = entry.get("overlap")
    if isinstance(overlap, str):
        return f"overlap {overlap}"
    if overlap is not None:
        return f"overlap {('small', 'medium', 'large')[sum(overlap >= e for e in OVERLAP_BINS)]}"
    return f"gap {entry.get('gap', entry['context'][-1] - entry['context'][0])}"


def _bin_key(label):
    """Sort bins by number ("gap 5" before "gap 10") or by overlap size, small to large."""
    kind, _, value = label.partition(" ")
    sizes = ("small", "medium", "large")
    try:
        return kind, float(value), ""
    except ValueError:
        return kind, sizes.index(value) if value in sizes else len(sizes), value


def _has_scene(source, name):
    try:
        source.find(name)
        return True
    except KeyError:
        return False


def index_entries(source, index, max_scenes=None):
    """The (name, entry) pairs of `index` to evaluate: non-null entries whose scene is in
    `source` (a data.py source: ProceduralDataset, ChunkDataset, SceneList), in index order."""
    entries = [(n, e) for n, e in index.items() if e is not None and _has_scene(source, n)]
    return entries[:max_scenes]


def index_batches(source, entries, batch_size=8):
    """Yield (entries, data.Batch), up to batch_size consecutive entries with the same numbers
    of context and target views at once. Only the frames an entry names are loaded
    (procedural scenes ray-cast only those)."""
    views = lambda e: (len(e["context"]), len(e["target"]))  # noqa: E731
    chunks = []
    for name, entry in entries:
        if not chunks or len(chunks[-1]) == batch_size or views(chunks[-1][0][1]) != views(entry):
            chunks.append([])
        chunks[-1].append((name, entry))
    for chunk in chunks:
        frames = [entry_frames(entry) for _, entry in chunk]
        scenes = [source.scene(source.find(name), f) for (name, _), f in zip(chunk, frames)]
        batch = data.make_batch(scenes, len(chunk[0][1]["context"]), frames)
        yield [entry for _, entry in chunk], batch


def pose_prior_from_dataset(source, index, n_scenes=100):
    """The data's constant pose prior: the mean ground-truth translation direction of the last
    context camera in the first one's frame, over the first n_scenes scenes of a training source
    sampled like the index (scene s takes the outer context frames of entry s mod len(index);
    scenes too short for them are skipped). Returns (3,)."""
    pairs = [[e["context"][0], e["context"][-1]] for e in index.values() if e is not None]
    c2w = []
    for s in range(min(n_scenes, len(source))):
        pair = pairs[s % len(pairs)]
        if source.num_frames(s) <= max(pair):
            continue
        if hasattr(source, "spec"):  # procedural: the camera path, without ray casting images
            c2w.append(source.spec(s).c2w[pair])
        else:
            c2w.append(source.scene(s, pair).c2w)
    if not c2w:
        raise ValueError("source: no training scene is long enough for the index's context frames")
    return mean_translation_direction(torch.stack(c2w))  # (S, 2, 4, 4) -> (3,)


def nearest_context(context, target):
    """For each target frame, the position in `context` of the nearest context frame index."""
    return [min(range(len(context)), key=lambda c: abs(context[c] - t)) for t in target]


def run_model(model, images, n_context, K=None):
    """(NAS3ROutput, its targets rendered with their predicted cameras, or None without
    targets). images (B, V, 3, H, W); K (B, V, 3, 3) reaches a NAS3R-I model only."""
    out = train.predict(model, images, n_context, K)
    return out, render_or_none(out, n_context, tuple(images.shape[-2:]))


def render_or_none(out, n_context, image_size):
    """The targets of a NAS3ROutput rendered with their predicted cameras (train.render_targets),
    or None when every view is a context view."""
    if out.c2w.shape[1] == n_context:
        return None
    return train.render_targets(out, n_context, image_size)


def batch_item(x, b):
    """Batch item b of a NAS3ROutput, RenderOutput or data.Batch, keeping a batch axis of 1."""
    if isinstance(x, tuple):  # RenderOutput (a NamedTuple)
        return type(x)(*(t[b : b + 1] for t in x))
    fields = {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}
    return dataclasses.replace(x, **{k: v[b : b + 1] for k, v in fields.items()
                                     if torch.is_tensor(v) or isinstance(v, list)})


def nvs_scores(pred, target, lpips):
    """PSNR, SSIM and LPIPS per view of pred, target (V, 3, H, W), as lists of floats."""
    scores = {"psnr": psnr(pred, target).tolist(), "ssim": ssim(pred, target).tolist()}
    scores["lpips"] = lpips(pred, target).tolist() if lpips is not None else None
    return scores


def depth_correlation(pred, gt):
    """Pearson correlation of predicted with true depth over all valid pixels of one scene's
    context maps, pred, gt (Vc, H, W): 1 for any positive multiple of the truth (scale-free),
    undefined (None) for a constant map, about 0 for a depth that ignores the scene."""
    ok = torch.isfinite(gt) & (gt > 0) & torch.isfinite(pred)
    p, g = pred[ok].double(), gt[ok].double()
    p, g = p - p.mean(), g - g.mean()
    denominator = (p.norm() * g.norm()).item()
    return (p * g).sum().item() / denominator if denominator > 1e-12 else None


def side_scores(batch, out, rendered, lpips):
    """One model's numbers on one scene (batch, out, rendered hold just that scene)."""
    nc, images, scores = batch.n_context, batch.images[0], {}
    if rendered is not None:
        pred = rendered.color[0].permute(0, 3, 1, 2).clamp(0, 1)  # (Vt, 3, H, W)
        scores = nvs_scores(pred, images[nc:], lpips)
    if batch.c2w is not None:
        scores.update({k: v.item() for k, v in pose_errors(out.c2w[0, :nc],
                                                           batch.c2w[0, :nc]).items()})
        scores["pair_pose"] = pair_pose_errors(out.c2w[0, :nc], batch.c2w[0, :nc]).tolist()
    if batch.depth is not None:
        abs_rel, tau = depth_metrics(out.depth[0], batch.depth[0, :nc])  # (Vc,) each
        scores.update(abs_rel=abs_rel.tolist(), tau=tau.tolist(),
                      depth_corr=depth_correlation(out.depth[0], batch.depth[0, :nc]))
    return scores


def baseline_scores(entry, batch, lpips, pose_prior):
    """The baselines' numbers on one scene: copy the nearest context image, the pose prior, a
    constant depth."""
    nc, images, scores = batch.n_context, batch.images[0], {}
    if images.shape[0] > nc:
        nearest = images[nearest_context(entry["context"], entry["target"])]  # (Vt, 3, H, W)
        scores = nvs_scores(nearest, images[nc:], lpips)
    if batch.c2w is not None and pose_prior is not None:
        gt = batch.c2w[0, :nc]  # (Vc, 4, 4)
        prior = pose_errors(prior_c2w(pose_prior, gt), gt[[0, -1]])
        scores.update({k: v.item() for k, v in prior.items()})
        scores["pair_pose"] = pair_pose_errors(prior_c2w(pose_prior, gt, nc), gt).tolist()
    if batch.depth is not None:
        gt = batch.depth[0, :nc]
        abs_rel, tau = depth_metrics(torch.ones_like(gt), gt)
        scores.update(abs_rel=abs_rel.tolist(), tau=tau.tolist())
    return scores


def summarize_side(records):
    """Means over target views (NVS) and context views (depth); AUC and medians over scenes."""
    summary = {}
    for key in ("psnr", "ssim", "lpips", "abs_rel", "tau"):
        values = [v for r in records if r.get(key) is not None for v in r[key]]
        summary[key] = float(np.mean(values)) if values else None
    errors = {k: [r[k] for r in records if k in r] for k in ("rot", "trans", "pose")}
    aucs = pose_auc(errors["pose"]) if errors["pose"] else [None] * 3
    summary.update({f"auc@{t}": a for t, a in zip((5, 10, 20), aucs)})
    for k in ("rot", "trans"):
        summary[f"{k}_err_median"] = float(np.median(errors[k])) if errors[k] else None
    pairs = [e for r in records for e in r.get("pair_pose", [])]
    many = any(len(r.get("pair_pose", [])) > 1 for r in records)  # two views: the same AUC
    aucs = pose_auc(pairs) if many else [None] * 3
    summary.update({f"pairs_auc@{t}": a for t, a in zip((5, 10, 20), aucs)})
    corr = [r["depth_corr"] for r in records if r.get("depth_corr") is not None]
    summary["depth_corr"] = float(np.median(corr)) if corr else None
    return summary


def summarize(records):
    """{"n_scenes", "network", "measures": {name: ...}, "baseline"} over scene records."""
    names = records[0]["measures"] if records else {}
    return {"n_scenes": len(records),
            "network": summarize_side([r["network"] for r in records]),
            "measures": {m: summarize_side([r["measures"][m] for r in records]) for m in names},
            "baseline": summarize_side([r["baseline"] for r in records])}


def bundle_adjustment_measure(model, config):
    """A measure for evaluate: the network's output with its cameras refined by
    beyond_paper.bundle_adjust (test-time, no ground truth), config a BundleAdjustConfig."""
    near, far = model.config.near, model.config.far
    return lambda out, batch: beyond_paper.bundle_adjusted(out, batch.images, batch.n_context,
                                                           near, far, config)


@torch.no_grad()
def evaluate(model, dataset, index, device=None, lpips=None, max_scenes=None, pose_prior=None,
             batch_size=8, out_dir=None, n_figures=0, gif_frames=36, progress=False,
             measures=None):
    """The protocol of the module docstring over an evaluation index: the network alone, each
    explicit measure, and the baselines, on the same scenes.

    dataset: a data.py source (index keys are its scene names); lpips: an LPIPS module or None
    (reported as unavailable, never estimated); pose_prior: the prior's translation direction
    (3,) from pose_prior_from_dataset, or None (no pose baseline); measures: {name: f(out,
    batch) -> NAS3ROutput}, test-time tools applied to the network's output (e.g.
    bundle_adjustment_measure). With out_dir, the first n_figures scenes get pictures of the
    network alone and the first also the exports (save_scene_outputs). progress: one line per
    batch with the scenes done and the time left. Returns {"n_scenes", "network", "measures",
    "baseline", "baseline_names", "bins" (when the index has several), "notes", "scenes"}; a
    metric the data cannot give is None. The model's train/eval mode is restored afterwards.
    """
    device = device or next(model.parameters()).device
    todo, measures = index_entries(dataset, index, max_scenes), measures or {}
    if not todo:
        raise ValueError("index: none of its (non-null) scenes is in the dataset")
    was_training, records, start = model.training, [], time.time()
    model.eval()
    try:
        for entries, batch in index_batches(dataset, todo, batch_size):
            batch = batch.to(device)
            out, rendered = run_model(model, batch.images, batch.n_context, batch.K)
            refined = {}
            for name, measure in measures.items():
                o = measure(out, batch)
                refined[name] = (o, render_or_none(o, batch.n_context, batch.images.shape[-2:]))
            for b, entry in enumerate(entries):
                one = lambda *xs: [batch_item(x, b) if x is not None else None for x in xs]
                item = one(batch, out, rendered)
                records.append({"name": batch.names[b], "bin": bin_label(entry),
                                "frames": batch.frames[b], "network": side_scores(*item, lpips),
                                "measures": {m: side_scores(item[0], *one(*r), lpips)
                                             for m, r in refined.items()},
                                "baseline": baseline_scores(entry, item[0], lpips, pose_prior)})
                if out_dir is not None and len(records) <= n_figures:
                    save_scene_outputs(out_dir, *item, exports=len(records) == 1,
                                       gif_frames=gif_frames)
            if progress:
                elapsed = time.time() - start
                left = elapsed / len(records) * (len(todo) - len(records))
                print(f"eval {len(records):6d}/{len(todo)} scenes | {elapsed:6.1f} s | "
                      f"eta {left:6.1f} s", flush=True)
    finally:
        model.train(was_training)
    metrics = {**summarize(records), "baseline_names": BASELINES}
    bins = sorted({r["bin"] for r in records}, key=_bin_key)
    if len(bins) > 1:
        metrics["bins"] = {b: summarize([r for r in records if r["bin"] == b]) for b in bins}
    metrics["notes"] = evaluation_notes(measures, lpips)
    metrics["scenes"] = records
    return metrics


def evaluation_notes(measures, lpips):
    """What a reader of an evaluation's table needs to know, one sentence each."""
    notes = ["network: the model alone, targets rendered with its predicted cameras, no "
             "test-time alignment",
             "pose: last context view relative to the first; 'all pairs' (more than two "
             "context views): every pair of context views",
             "depth: each map median-scaled to the ground truth; depth corr: median over scenes "
             "of the per-scene correlation with the true depth"]
    notes += [f"{m}: a test-time tool beyond the paper, applied to the network's output (no "
              f"ground truth); not the network" for m in measures]
    if lpips is None:
        notes.append("LPIPS unavailable: no pretrained VGG16 / LPIPS weights")
    return notes


# ----------------------------------------------------------------------------- outputs


def _file_name(name):
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))


def save_scene_outputs(out_dir, batch, out, rendered, exports=False, gif_frames=36):
    """Pictures of one evaluated scene (batch, out, rendered hold just that scene) in
    out_dir/<scene name>/: strip.png (render | target | error), depth.png, cameras.png; with
    exports also gaussians.ply, transforms.json and flythrough.gif."""
    folder = Path(out_dir) / _file_name(batch.names[0])
    folder.mkdir(parents=True, exist_ok=True)
    nc, images = batch.n_context, batch.images[0]  # (V, 3, H, W)
    image_size = tuple(images.shape[-2:])
    if rendered is not None:
        pred = rendered.color[0].permute(0, 3, 1, 2).clamp(0, 1)  # (Vt, 3, H, W)
        save_error_strip(folder / "strip.png", pred, images[nc:], batch.names[0])
    gt_depth = batch.depth[0, :nc] if batch.depth is not None else None
    depth_figure(out.depth[0], gt_depth, images[:nc], folder / "depth.png")
    gt_c2w = batch.c2w[0] if batch.c2w is not None else None
    camera_figure(out.c2w[0], out.K[0], image_size, gt_c2w, folder / "cameras.png")
    if exports:
        write_ply(folder / "gaussians.ply", out.means[0], out.quats[0], out.scales[0],
                  out.opacities[0], out.sh[0])
        write_transforms(folder / "transforms.json", out.c2w[0], out.K[0], image_size)
        save_flythrough(folder / "flythrough.gif", out, nc, image_size, gif_frames)


TABLE_ROWS = (  # metric key, label, number format, baseline group
    ("psnr", "PSNR (dB)", "{:.2f}", "nvs"), ("ssim", "SSIM", "{:.3f}", "nvs"),
    ("lpips", "LPIPS", "{:.3f}", "nvs"),
    ("auc@5", "pose AUC@5", "{:.1f}", "pose"), ("auc@10", "pose AUC@10", "{:.1f}", "pose"),
    ("auc@20", "pose AUC@20", "{:.1f}", "pose"),
    ("pairs_auc@5", "pose AUC@5, all pairs", "{:.1f}", "pose"),
    ("pairs_auc@10", "pose AUC@10, all pairs", "{:.1f}", "pose"),
    ("pairs_auc@20", "pose AUC@20, all pairs", "{:.1f}", "pose"),
    ("rot_err_median", "median rot. error (deg)", "{:.2f}", "pose"),
    ("trans_err_median", "median transl. error (deg)", "{:.2f}", "pose"),
    ("abs_rel", "depth abs-rel", "{:.3f}", "depth"),
    ("tau", "depth tau<1.25 (%)", "{:.1f}", "depth"),
    ("depth_corr", "depth correlation (median)", "{:.2f}", "depth"),
)


def format_table(summary, title="all scenes"):
    """A fixed-width table metric | network | each measure | baseline | which baseline, from a
    summarize() dict. Rows the data cannot fill are left out; LPIPS shows n/a without weights."""
    cell = lambda fmt, v: fmt.format(v) if v is not None else "n/a"  # noqa: E731
    columns = [("network", summary["network"])] + list(summary["measures"].items())
    lines = [f"{title} ({summary['n_scenes']} scenes)",
             f"{'metric':<28}" + "".join(f"{n[:19]:>20}" for n, _ in columns)
             + f"{'baseline':>10}  baseline"]
    for key, label, fmt, group in TABLE_ROWS:
        if summary["network"][key] is None and key != "lpips":
            continue
        cells = "".join(f"{cell(fmt, side[key]):>20}" for _, side in columns)
        base = "-" if key == "depth_corr" else cell(fmt, summary["baseline"][key])
        lines.append(f"{label:<28}{cells}{base:>10}  {BASELINES[group]}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line


def load_checkpoint(path, device):
    """Rebuild the model of a train.py checkpoint: nas3r.NAS3R, or beyond_paper.TinyScaleNAS3R
    where it was trained with the tiny scale's measures. Returns (model in eval mode on
    `device`, the checkpoint dict)."""
    ckpt = train.read_checkpoint(path)
    try:
        config = nas3r.NAS3RConfig(**ckpt["model_config"])
        tiny = beyond_paper.TinyScaleConfig(**ckpt.get("tiny_scale_config", {}))
    except TypeError as err:
        raise ValueError(f"--ckpt {path}: written by another version of train.py ({err})") from None
    model = beyond_paper.build_model(config, tiny)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise ValueError(f"--ckpt {path}: its weights do not fit its configuration "
                         f"({str(err).splitlines()[0][:160]})") from None
    return model.to(device).eval(), ckpt


@torch.no_grad()
def reconstruct_images(model, folder, out_dir, image_size=None, gif_frames=36, fov=None):
    """Your own photos (2 or more, resized and centre-cropped to image_size, default the model's):
    every image is a context view. A checkpoint with known intrinsics needs fov, the field of
    view in degrees across the cropped image's larger side, for every view's K
    (nas3r.intrinsics_from_fov); any other predicts its own K and refuses one. Writes
    gaussians.ply, transforms.json, cameras.png, depth.png and flythrough.gif into out_dir.
    Returns the model output."""
    image_size = tuple(image_size or model.config.image_size)
    scene = data.load_image_folder(folder, image_size)
    sizes = sorted({tuple(iio.improps(f).shape[1::-1]) for f in data.image_files(folder)})
    sizes = ", ".join(f"{w} x {h}" for w, h in sizes)  # W x H of the files as they are
    print(f"--images {folder}: {len(scene)} images resized and centre-cropped from {sizes} to "
          f"{image_size[1]} x {image_size[0]} (the model's input)", flush=True)
    if len(scene) < 2:
        raise ValueError(f"--images {folder}: expected at least 2 images, found {len(scene)}")
    if model.config.known_intrinsics and fov is None:
        raise ValueError(f"--ckpt: a checkpoint with known intrinsics (NAS3R-I, flow cameras) "
                         f"needs the photos' field of view, which --images {folder} does not "
                         f"give: pass --fov DEGREES")
    if fov is not None and not model.config.known_intrinsics:
        raise ValueError(f"--fov: this checkpoint predicts its own intrinsics (no known "
                         f"intrinsics); leave --fov {fov} out")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    images = scene.images.to(next(model.parameters()).device)  # (V, 3, H, W)
    K = None if fov is None else nas3r.intrinsics_from_fov(
        torch.tensor([math.radians(fov)], device=images.device), image_size, len(scene))
    out, _ = run_model(model, images[None], len(scene), K)  # K (1, V, 3, 3) or None
    write_ply(out_dir / "gaussians.ply", out.means[0], out.quats[0], out.scales[0],
              out.opacities[0], out.sh[0])
    names = [p.name for p in sorted(Path(folder).iterdir())
             if p.suffix.lower() in data.IMAGE_SUFFIXES]  # the order load_image_folder uses
    write_transforms(out_dir / "transforms.json", out.c2w[0], out.K[0], image_size, names)
    camera_figure(out.c2w[0], out.K[0], image_size, path=out_dir / "cameras.png")
    depth_figure(out.depth[0], images=images, path=out_dir / "depth.png")
    save_flythrough(out_dir / "flythrough.gif", out, len(scene), image_size, gif_frames)
    return out


def procedural_sources(ckpt, image_size, n_scenes=None, split="test"):
    """(evaluated, train) ProceduralDatasets of the checkpoint's scene kind (train.py's
    scene_kind); split "test" (reported) or "val" (what train.py validates on)."""
    if split not in ("test", "val"):
        raise ValueError(f"--split: procedural scenes have the splits 'test' and 'val', "
                         f"got {split!r}")
    kind = (ckpt.get("train_config") or {}).get("scene_kind", "mixed")
    return (data.ProceduralDataset(split, kind=kind, image_size=image_size, n_scenes=n_scenes),
            data.ProceduralDataset("train", kind=kind, image_size=image_size))


def real_source(path, split, image_size, llff_factor=None):
    """A data.py source over a real data set's split: pixelSplat chunks through their
    index.json (random access), any other format loaded into a SceneList."""
    if any((p / "index.json").is_file() for p in (path / split, path)):
        return data.ChunkDataset(path, split, image_size)
    return data.SceneList(data.load_scenes(path, split, image_size, factor=llff_factor))


def training_source(path, image_size):
    """The training split next to a real evaluation split, or None where the format has none
    (a single instant-ngp, LLFF or photo folder)."""
    if (path / "train" / "index.json").is_file():
        return data.ChunkDataset(path, "train", image_size)
    if (path / "transforms_train.json").is_file():
        return data.SceneList(data.load_scenes(path, "train", image_size))
    return None


def add_flag(group, name, **kwargs):
    """A flag spelt --n-scenes, with --n_scenes accepted too (the style of train.py's flags)."""
    alias = "--" + name[2:].replace("-", "_")
    group.add_argument(name, *([alias] if alias != name else []), **kwargs)


def parse_args(argv=None):
    p = train.OneLineParser(description="Evaluate a NAS3R checkpoint: the network alone, any "
                            "test-time measure asked for, and the baselines, on the same scenes "
                            "(NVS, pose, depth); pictures and exports; or reconstruct your own "
                            "photos with --images.")
    add_flag(p, "--ckpt", required=True, help="checkpoint written by train.py (RUN/ckpt.pt)")
    add_flag(p, "--out", help="output folder (default: RUN/eval/<what was evaluated>)")
    add_flag(p, "--overwrite", type=train.parse_bool, default=False,
             help="write into an output folder that already holds an evaluation")
    add_flag(p, "--device", help="torch device (default: cuda if available, else cpu)")
    add_flag(p, "--threads", type=int, default=0, help="CPU threads (0: all cores)")
    add_flag(p, "--quiet", type=train.parse_bool, default=False,
             help="print only the progress lines and errors, no tables (train.py's validation)")
    g = p.add_argument_group("test-time measures (beyond_paper.py; never the network)")
    add_flag(g, "--bundle-adjust-steps", type=int, default=0,
             help="also report the network's cameras refined by this many steps of test-time "
             "photometric bundle adjustment (beyond_paper.bundle_adjust); 0: off")
    g = p.add_argument_group("data")
    add_flag(g, "--data", help="'procedural' or a data folder (pixelSplat chunks, Blender, "
             "instant-ngp, LLFF); default: the checkpoint's training data")
    add_flag(g, "--split", default="test", help="split of a data folder to evaluate; "
             "procedural: 'test' (default) or 'val' (train.py's validation scenes)")
    add_flag(g, "--index", help="evaluation index JSON {scene: {context: [..], target: [..]}}; "
             "default: built with --gaps and --n-targets (data.make_eval_index)")
    add_flag(g, "--gaps", type=int, nargs="+", default=[5, 10, 15],
             help="frame gaps of the default index")
    add_flag(g, "--n-context", type=int, help="context views per scene of the default index, "
             "2 to 10: the first and last frames of the gap and the others between them "
             "(default 2)")
    add_flag(g, "--llff-factor", type=int, help="LLFF: read images_N/ for this N (default: "
             "images/, else the smallest images_N/ that covers the model's input)")
    add_flag(g, "--n-targets", type=int, default=3, help="target views per scene of the default "
             "index")
    add_flag(g, "--n-scenes", type=int, help="procedural test scenes (default: data.py's 30)")
    add_flag(g, "--max-scenes", type=int, help="evaluate at most this many index entries")
    add_flag(g, "--prior-scenes", type=int, default=100, help="training scenes for the pose prior")
    add_flag(g, "--batch-size", type=int, default=8, help="scenes per forward pass")
    g = p.add_argument_group("outputs")
    add_flag(g, "--images", help="a folder of your own photos (>= 2): reconstruct, no metrics")
    add_flag(g, "--fov", type=float, help="--images: the photos' field of view in degrees, "
             "across the larger side as cropped, for checkpoints with known intrinsics (flow "
             "cameras, NAS3R-I); the others predict their own")
    add_flag(g, "--image-size", type=int, nargs=2, metavar=("H", "W"),
             help="input size (default: the model's config.image_size)")
    add_flag(g, "--n-figures", type=int, default=4, help="scenes that get pictures")
    add_flag(g, "--gif-frames", type=int, default=36, help="frames of the fly-through GIF")
    add_flag(g, "--lpips-vgg", help="torchvision VGG16 weights, or a folder with both LPIPS files")
    add_flag(g, "--lpips-lin", help="LPIPS v0.1 lin layers (the lpips package's "
             "weights/v0.1/vgg.pth)")
    args = p.parse_args(argv)
    for name in ("bundle_adjust_steps", "n_targets", "n_scenes", "max_scenes", "prior_scenes",
                 "batch_size", "n_figures", "gif_frames", "threads"):
        value, least = getattr(args, name), 0 if name in ("bundle_adjust_steps", "n_figures",
                                                          "threads") else 1
        if value is not None and value < least:
            p.error(f"--{name.replace('_', '-')}: expected >= {least}, got {value}")
    if args.fov is not None and not 0 < args.fov < 180:
        p.error(f"--fov: expected degrees in (0, 180), got {args.fov}")
    if any(g < 1 for g in args.gaps):
        p.error(f"--gaps: expected frame gaps >= 1, got {args.gaps}")
    if args.n_context is not None and not 2 <= args.n_context <= 10:
        p.error(f"--n-context: expected 2 to 10 context views, got {args.n_context}")
    if args.n_context is not None and args.index:
        p.error("--n-context: the --index file names its own context views; give one of them")
    return args


def output_folder(args, ckpt_path, data_arg):
    """Where this evaluation writes: --out, or RUN/eval/<what>[-<N>views][-ba<steps>]."""
    if args.out:
        return Path(args.out)
    what = (f"images-{Path(args.images).name}" if args.images
            else f"{Path(data_arg).name}-{args.split}" if data_arg != "procedural"
            else f"procedural-{args.split}")
    if args.n_context and args.n_context != 2:
        what += f"-{args.n_context}views"
    if args.bundle_adjust_steps:
        what += f"-ba{args.bundle_adjust_steps}"
    return Path(ckpt_path).parent / "eval" / _file_name(what)


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, ckpt = load_checkpoint(args.ckpt, device)
    data_arg = args.data or (ckpt.get("train_config") or {}).get("data", "procedural")
    out_dir = output_folder(args, args.ckpt, data_arg)
    earlier = out_dir / ("gaussians.ply" if args.images else "metrics.json")
    if earlier.exists():
        if not args.overwrite:
            raise FileExistsError(f"--out {out_dir}: holds an earlier evaluation; pass "
                                  f"--overwrite true or another --out")
    image_size = tuple(args.image_size or model.config.image_size)
    if args.images:
        reconstruct_images(model, args.images, out_dir, image_size, args.gif_frames, args.fov)
        say(f"wrote gaussians.ply, transforms.json, cameras.png, depth.png, flythrough.gif to "
            f"{out_dir}")
        return
    source, prior, index, notes = evaluation_data(args, ckpt, data_arg, image_size)
    lpips = train.LPIPS.load(args.lpips_vgg, args.lpips_lin)
    if lpips is None:
        say(train.find_lpips_weights(args.lpips_vgg, args.lpips_lin)[2])
    measures = {}
    if args.bundle_adjust_steps:
        config = beyond_paper.BundleAdjustConfig(steps=args.bundle_adjust_steps)
        measures["bundle adjustment"] = bundle_adjustment_measure(model, config)
    metrics = evaluate(model, source, index, device, lpips and lpips.to(device), args.max_scenes,
                       prior, args.batch_size, out_dir, args.n_figures, args.gif_frames,
                       progress=True, measures=measures)
    metrics["notes"] += notes
    metrics["pose_prior_direction"] = prior.tolist()
    out_dir.mkdir(parents=True, exist_ok=True)
    say(format_table(metrics))
    for label, summary in metrics.get("bins", {}).items():
        say("\n" + format_table(summary, label))
    say("\n" + "\n".join(f"note: {n}" for n in metrics["notes"]))
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    say(f"wrote {out_dir / 'metrics.json'} and pictures of "
        f"{min(args.n_figures, metrics['n_scenes'])} scenes to {out_dir}")


def evaluation_data(args, ckpt, data_arg, image_size):
    """(source, pose prior direction, index, notes) for a procedural or real evaluation."""
    notes = []
    if data_arg == "procedural":
        source, train_set = procedural_sources(ckpt, image_size, args.n_scenes, args.split)
    else:
        path = Path(data_arg)
        if not path.exists():
            raise FileNotFoundError(f"--data {path}: no such folder")
        source = real_source(path, args.split, image_size, args.llff_factor)
        train_set = training_source(path, image_size)
        notes.append(f"images resized and centre-cropped to {image_size[1]} x {image_size[0]}, "
                     f"K with them (data.resize_crop)")
        if (path / "poses_bounds.npy").is_file():
            folder = data.llff_folder(path, args.llff_factor, image_size,
                                      *np.load(path / "poses_bounds.npy")[0, [4, 9]])
            notes.append(f"LLFF images from {folder.name}/")
        if train_set is None:
            train_set = source
            notes.append("pose prior from the evaluation scenes themselves (no training split)")
    index = (data.load_index(args.index) if args.index
             else data.make_eval_index(source, tuple(args.gaps), args.n_targets,
                                       n_context=args.n_context or 2))
    return source, pose_prior_from_dataset(train_set, index, args.prior_scenes), index, notes


if __name__ == "__main__":
    train.cli(main, sys.argv[1:])
