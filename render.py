"""render.py: a pure-PyTorch differentiable 3D Gaussian splatter.

NAS3R learns only through this file: the photometric error of a rendered target view is the whole
training signal, and every gradient that reaches the predicted cameras and the predicted
Gaussians passes through here. It is plain PyTorch (no compiled extension), so the same code runs
on a CPU, Apple MPS and CUDA, and it can be read top to bottom next to the papers: 3D Gaussian
splatting (Kerbl et al. 2023, "3DGS" below) and EWA splatting (Zwicker et al. 2002, "EWA").

Conventions (the one place they are written; every other module refers here)
------------------------------------------------------------------------------
Shapes: B batch, V views (cameras) per scene, Vc context views, Vt target views,
N Gaussians, M spherical-harmonic coefficients per colour channel, H, W image height and width,
C channels. A shape comment reads like ``# (B, V, 4, 4)``.

- Images: float in [0, 1], (B, V, 3, H, W) in the model and data; the renderer returns
  channels-last (B, V, H, W, 3). Views are ordered [context..., target...].
- Cameras: OpenCV axes, x right, y down, z forward. ``c2w`` is camera-to-world (4x4),
  ``w2c`` its inverse. View 0 is the reference frame: its c2w is the identity.
- Intrinsics ``K``: 3x3 in pixels, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]. Pixel (u, v) has its
  centre at (u + 0.5, v + 0.5); the image centre is (W / 2, H / 2).
- Quaternions: wxyz (scalar first, as in gsplat), not necessarily unit; normalised where used.
- Depth: z-depth along the camera's optical axis, not ray length.

The algorithm, one camera and one pixel at a time (the code does all of them at once)
-----------------------------------------------------------------------------------------
1. Project (``project``). A Gaussian has a mean mu, a rotation q, scales s, an opacity o and
   SH colour coefficients k. Its covariance is Sigma = R(q) diag(s)^2 R(q)^T (3DGS eq. 6). With
   w2c = [W | t] the camera-frame mean is p = W mu + t = (x, y, z); a Gaussian with
   z <= ``near`` is culled, and z is replaced by 1 for it *before* any division, so neither the
   forward nor the backward ever sees 1/0. Its centre lands on the pixel plane at
   u = fx x / z + cx, v = fy y / z + cy. EWA approximates the perspective map by its Jacobian at
   p (EWA eq. 29, 3DGS eq. 5),

       J = [[fx / z, 0, -fx x' / z], [0, fy / z, -fy y' / z]],    Sigma' = J W Sigma W^T J^T + 0.3 I,

   where x' = x / z and y' = y / z are clamped to the view frustum widened by 30 % of the half
   field of view on each side, i.e. to [-(cx + 0.3 W / 2) / fx, (W - cx + 0.3 W / 2) / fx] (and
   likewise in y): 1.3 tan(fov / 2) about the centre when cx = W / 2. Far outside the view the
   linearisation is meaningless and the clamp keeps the footprint bounded. The 0.3 px^2 on the
   diagonal is the anti-aliasing low-pass filter of 3DGS (EWA's screen-space pre-filter, without
   opacity compensation). The conic is Sigma'^-1.
2. Colour (``sh_colors``). c = max(sum_lm k_lm Y_lm(d) + 0.5, 0), with d the unit direction
   from the camera centre to mu and Y_lm the real spherical harmonics of degree <= 4 in the sign
   convention of 3DGS (Condon-Shortley phase, m = -l..l).
3. Bin into tiles (``plan_tiles``). The power of Gaussian i at pixel centre x is
   q_i(x) = 1/2 (mu'_i - x)^T Sigma'^-1 (mu'_i - x) and its alpha is
   alpha_i = min(0.99, o_i exp(-q_i))  (3DGS eq. 3 and Sec. 6). A pair with alpha < 1/255 is
   skipped, so a Gaussian can only touch pixels with q <= ln(255 o): an ellipse whose bounding
   box has half-widths sqrt(2 ln(255 o) Sigma'_xx) and sqrt(2 ln(255 o) Sigma'_yy). This
   opacity-aware box (widened by 1 % against rounding) replaces 3DGS's 3-sigma radius: it never
   drops a pair that the alpha rule keeps, so the image is exactly the one defined by the rules
   below, with no extra cut-off. Every (tile, Gaussian) pair whose box touches the tile is
   listed, sorted by image, tile and depth (3DGS Sec. 6), and each tile's depth-sorted list is
   padded into a dense block.
4. Composite (``_Composite``), front to back along each pixel's list (3DGS eqs. 1-3):

       T_i = prod_{j < i} (1 - alpha_j),    w_i = alpha_i T_i,
       color = sum_i w_i c_i + T bg,   depth = sum_i w_i z_i,   alpha = 1 - T,

   where T is the product over all composited Gaussians. Early stop: Gaussian i is composited
   only if the transmittance *after* it, T_i (1 - alpha_i), is still >= 1e-4; the first one that
   would take T below 1e-4 is left out and so is everything behind it (the rule of the 3DGS
   CUDA kernel). Skipped pairs count as alpha = 0. Depth is the expected z, not divided by alpha
   (``RenderOutput.normalized_depth`` does that).
5. Backward (``_Composite.backward``), written by hand so that no per-pixel autograd graph is
   stored. With h_i = dL/dw_i (the pixel's output gradient dotted with Gaussian i's features),
   the derivative of the composite with respect to alpha_k is

       dL/dalpha_k = T_k h_k - (sum_{i > k} w_i h_i + T dL/dT) / (1 - alpha_k),

   (the 3DGS backward, written as a suffix sum instead of a back-to-front loop; 1 - alpha >= 0.01
   by the clamp). Then alpha = o exp(-q) gives dL/do and dL/dq, and q gives the derivatives for
   the 2D mean and the conic. The pairs are recomputed in the backward tile group by tile group,
   so memory stays bounded by ``RasterConfig.chunk_size``. Everything before the compositing
   (projection, SH) is ordinary autograd, which carries the gradients on to the means,
   quaternions, scales, opacities, SH coefficients, the pose w2c and the intrinsics fx, fy, cx,
   cy.
"""
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable


# ----------------------------------------------------------------------------- camera helpers

def quat_to_rotmat(quats):
    """Rotation matrices from wxyz quaternions.  (..., 4) -> (..., 3, 3).

    The quaternion is normalised first (F.normalize divides by max(|q|, 1e-12), so gradients
    stay finite); an all-zero quaternion then gives all-zero components, which the formula
    below maps to the identity.
    """
    w, x, y, z = F.normalize(quats, dim=-1).unbind(-1)
    rot = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return rot.unflatten(-1, (3, 3))  # (..., 3, 3)


def invert_rigid(T):
    """Inverse of a rigid 4x4 transform (c2w <-> w2c) without a general matrix inverse.

    [R t; 0 1]^-1 = [R^T  -R^T t; 0 1].  (..., 4, 4) -> (..., 4, 4).
    """
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 3] = 1
    return torch.cat([top, bottom], dim=-2)


def focal_from_fov(fov, size):
    """Focal length in pixels from a full field of view in radians: f = size / (2 tan(fov / 2))."""
    return size / (2 * torch.tan(fov / 2))


def fov_from_focal(focal, size):
    """Full field of view in radians from a focal length in pixels."""
    return 2 * torch.atan(size / (2 * focal))


def intrinsics(fx, fy, cx, cy):
    """3x3 pixel intrinsics from tensors of shape (...). Returns (..., 3, 3)."""
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    K = torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], dim=-1)
    return K.unflatten(-1, (3, 3))


# ----------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class RasterConfig:
    near: float = 0.01          # Gaussians with camera-frame z <= near are culled (world units)
    low_pass: float = 0.3       # px^2 added to the 2D covariance's diagonal (3DGS anti-aliasing)
    clip_margin: float = 0.3    # x/z, y/z clamped in J to the frustum widened by this * tan(fov/2)
    alpha_min: float = 1 / 255  # (pixel, Gaussian) pairs with a smaller alpha are skipped
    alpha_max: float = 0.99     # alpha is clamped to this, so 1 - alpha never vanishes
    t_min: float = 1e-4         # compositing stops before transmittance would fall below this
    tile_size: int = 8          # tile side in pixels; 8 measured fastest on a CPU (bench.py)
    chunk_size: int = 2 ** 18   # most (tile, list slot, pixel) elements composited at once:
                                # bounds the working memory (1 MB per float32 buffer)
    cache_size: int = 2 ** 25   # most elements whose alpha and T the forward keeps for the
                                # backward (8 bytes each in float32); the rest is recomputed

    def __post_init__(self):
        if not 0 < self.alpha_min <= self.alpha_max < 1:
            raise ValueError(f"RasterConfig: need 0 < alpha_min <= alpha_max < 1, got "
                             f"alpha_min={self.alpha_min}, alpha_max={self.alpha_max}")
        if self.tile_size < 1 or self.chunk_size < 1:
            raise ValueError(f"RasterConfig: tile_size and chunk_size must be >= 1, got "
                             f"{self.tile_size} and {self.chunk_size}")


class RenderOutput(NamedTuple):
    color: torch.Tensor  # (B, V, H, W, 3) composited colour over the background
    depth: torch.Tensor  # (B, V, H, W) expected z-depth sum_i w_i z_i, NOT divided by alpha
    alpha: torch.Tensor  # (B, V, H, W) accumulated opacity 1 - T

    def normalized_depth(self, eps=1e-6):
        """Depth of the visible surface, depth / alpha (0 where nothing was drawn)."""
        return self.depth / self.alpha.clamp_min(eps)


# ----------------------------------------------------------------------------- 1. projection

def covariance_3d(quats, scales):
    """Sigma = R diag(s)^2 R^T (3DGS eq. 6).  quats (..., 4) wxyz, scales (..., 3) -> (..., 3, 3)."""
    M = quat_to_rotmat(quats) * scales[..., None, :]  # (..., 3, 3): R diag(s)
    return M @ M.transpose(-1, -2)


class Projection(NamedTuple):
    means2d: torch.Tensor  # (B, V, N, 2) pixel coordinates of the centres
    conics: torch.Tensor   # (B, V, N, 3) [a, b, c] of Sigma'^-1 = [[a, b], [b, c]]
    cov2d: torch.Tensor    # (B, V, N, 3) [xx, xy, yy] of Sigma' (low-pass included)
    depths: torch.Tensor   # (B, V, N) camera-frame z
    visible: torch.Tensor  # (B, V, N) bool: in front of the near plane with a finite footprint


def project(means, quats, scales, w2c, K, image_size, config=RasterConfig()):
    """EWA projection of every Gaussian into every camera (step 1 of the module docstring).

    means (B, N, 3), quats (B, N, 4), scales (B, N, 3), w2c (B, V, 4, 4), K (B, V, 3, 3).
    Sigma' = J W Sigma W^T J^T = (J W M)(J W M)^T with M = R(q) diag(s) (covariance_3d), so its
    entries are dot products of the two rows u, v of J W M and no 3x3 covariance is formed.
    Culled Gaussians get finite placeholder values and ``visible`` False, and no inf or NaN can
    reach the backward from them: each guard replaces a value *before* it is used.
    """
    H, W = image_size
    R, t = w2c[..., :3, :3], w2c[..., :3, 3]  # (B, V, 3, 3), (B, V, 3)
    p = means[:, None] @ R.transpose(-1, -2) + t[:, :, None]  # (B, V, N, 3) camera frame
    x, y, z = p.unbind(-1)  # (B, V, N) each
    in_front = z > config.near
    z = torch.where(in_front, z, torch.ones_like(z))  # guard before dividing
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]  # (B, V, 1)
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)  # (B, V, N, 2)

    # J (EWA eq. 29, 3DGS eq. 5) has rows (fx/z) [1, 0, -x/z] and (fy/z) [0, 1, -y/z], with x/z
    # and y/z clamped to the frustum widened by clip_margin * tan(fov/2), tan(fov_x/2) = W/2/fx.
    m = config.clip_margin
    tx = torch.minimum(torch.maximum(x / z, -(cx + m * W / 2) / fx), (W - cx + m * W / 2) / fx)
    ty = torch.minimum(torch.maximum(y / z, -(cy + m * H / 2) / fy), (H - cy + m * H / 2) / fy)
    M = quat_to_rotmat(quats) * scales[..., None, :]  # (B, N, 3, 3): R(q) diag(s)
    WM = torch.einsum("bvij,bnjk->bvnik", R, M)  # (B, V, N, 3, 3): the axes in the camera frame
    u = (fx / z)[..., None] * (WM[..., 0, :] - tx[..., None] * WM[..., 2, :])  # (B, V, N, 3)
    v = (fy / z)[..., None] * (WM[..., 1, :] - ty[..., None] * WM[..., 2, :])
    xx, xy, yy = (u * u).sum(-1), (u * v).sum(-1), (v * v).sum(-1)  # (B, V, N)
    finite = torch.isfinite(xx * yy - xy * xy)  # absurdly large scales overflow: cull them
    if not finite.all():  # and recompute from zeroed rows, so that the backward stays finite
        u, v = torch.where(finite[..., None], u, 0.0), torch.where(finite[..., None], v, 0.0)
        xx, xy, yy = (u * u).sum(-1), (u * v).sum(-1), (v * v).sum(-1)
    xx, yy = xx + config.low_pass, yy + config.low_pass  # the anti-aliasing low-pass filter
    det = xx * yy - xy * xy  # >= low_pass^2 > 0
    conics = torch.stack([yy / det, -xy / det, xx / det], dim=-1)  # (B, V, N, 3)
    cov2d = torch.stack([xx, xy, yy], dim=-1)  # (B, V, N, 3)
    return Projection(means2d, conics, cov2d, z, in_front & finite)


# ----------------------------------------------------------------------------- 2. colour

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)
SH_C4 = (2.5033429417967046, -1.7701307697799304, 0.9461746957575601, -0.6690465435572892,
         0.10578554691520431, -0.6690465435572892, 0.47308734787878004, -1.7701307697799304,
         0.6258357354491761)


def sh_basis(dirs, degree):
    """Real spherical harmonics Y_lm, l <= degree <= 4, m = -l..l, at unit directions.

    dirs (..., 3) -> (..., (degree + 1)^2). The polynomials are the standard real-SH table with
    the Condon-Shortley phase, the convention of 3DGS; tests/test_render.py checks them against
    the associated-Legendre definition.
    """
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        c = SH_C2
        out += [c[0] * x * y, c[1] * y * z, c[2] * (2 * zz - xx - yy), c[3] * x * z,
                c[4] * (xx - yy)]
    if degree >= 3:
        c = SH_C3
        out += [c[0] * y * (3 * xx - yy), c[1] * x * y * z, c[2] * y * (4 * zz - xx - yy),
                c[3] * z * (2 * zz - 3 * xx - 3 * yy), c[4] * x * (4 * zz - xx - yy),
                c[5] * z * (xx - yy), c[6] * x * (xx - 3 * yy)]
    if degree >= 4:
        c = SH_C4
        out += [c[0] * x * y * (xx - yy), c[1] * y * z * (3 * xx - yy), c[2] * x * y * (7 * zz - 1),
                c[3] * y * z * (7 * zz - 3), c[4] * (zz * (35 * zz - 30) + 3),
                c[5] * x * z * (7 * zz - 3), c[6] * (xx - yy) * (7 * zz - 1),
                c[7] * x * z * (xx - 3 * yy), c[8] * (xx * (xx - 3 * yy) - yy * (3 * xx - yy))]
    return torch.stack(out, dim=-1)


def sh_colors(sh, means, w2c):
    """View-dependent colour c = max(sum_lm k_lm Y_lm(d) + 0.5, 0) (step 2 of the docstring).

    sh (B, N, M, 3), means (B, N, 3), w2c (B, V, 4, 4) -> (B, V, N, 3). d is the unit vector from
    the camera centre -R^T t to the mean (F.normalize keeps d = 0 finite at the centre itself).
    """
    B, N, M, _ = sh.shape
    V = w2c.shape[1]
    if M == 1:  # degree 0: the same colour from every direction
        return (SH_C0 * sh[:, None, :, 0] + 0.5).clamp_min(0).expand(B, V, N, 3)
    R, t = w2c[..., :3, :3], w2c[..., :3, 3:]  # (B, V, 3, 3), (B, V, 3, 1)
    centres = -(R.transpose(-1, -2) @ t)[..., 0]  # (B, V, 3) camera centres in the world
    dirs = F.normalize(means[:, None] - centres[:, :, None], dim=-1)  # (B, V, N, 3)
    basis = sh_basis(dirs, math.isqrt(M) - 1)  # (B, V, N, M)
    return ((basis[..., None] * sh[:, None]).sum(-2) + 0.5).clamp_min(0)  # (B, V, N, 3)


# ----------------------------------------------------------------------------- 3. tiles

class TilePlan(NamedTuple):
    groups: list       # [(tiles (T,), gids (T, L))]: tile ids and their padded depth-sorted lists
    n_images: int      # I = B * V
    tiles_yx: tuple    # (tiles per column, tiles per row)
    pad: int           # gid of the padding entry (I * N): a Gaussian of opacity 0


@torch.no_grad()
def plan_tiles(means2d, cov2d, opacities, depths, visible, image_size, config=RasterConfig()):
    """List, for every tile of every image, the Gaussians that may touch it, front to back.

    means2d (I, N, 2), cov2d (I, N, 3), opacities (I, N), depths (I, N), visible (I, N); all
    detached (the plan is discrete). Returns a TilePlan whose groups hold tiles of similar load,
    each tile's list padded to the group's longest (step 3 of the module docstring).
    """
    I, N = depths.shape
    s = config.tile_size
    tiles_yx = (-(-image_size[0] // s), -(-image_size[1] // s))
    lo, hi, visible = _pixel_boxes(means2d, cov2d, opacities, visible, image_size, config)
    t_lo, t_hi = lo // s, hi // s + 1  # (I, N, 2) tile box [t_lo, t_hi), x then y
    width = (t_hi - t_lo)[..., 0].flatten()  # (I*N,) tiles per box row
    counts = ((t_hi - t_lo).prod(-1) * visible).flatten()  # (I*N,) tiles per Gaussian
    image = torch.arange(I, device=lo.device)[:, None]  # (I, 1)
    first_tile = ((image * tiles_yx[0] + t_lo[..., 1]) * tiles_yx[1] + t_lo[..., 0]).flatten()

    # Visit Gaussians front to back in each image, enumerate their tiles, then sort stably by
    # tile: each tile's list comes out in depth order (3DGS Sec. 6), ties broken by index.
    order = torch.argsort(depths.masked_fill(~visible, math.inf), dim=1, stable=True)  # (I, N)
    order = (order + N * image).flatten()  # (I*N,) gids front to back
    counts = counts.index_select(0, order)
    pair = torch.repeat_interleave(counts)  # (P,) one entry per (tile, Gaussian) pair
    gid = order.index_select(0, pair)  # (P,)
    k = torch.arange(gid.numel(), device=gid.device) - (counts.cumsum(0) - counts)[pair]
    row = k // width.index_select(0, gid)  # (P,) k-th tile of the box, row-major
    tile = first_tile.index_select(0, gid) + row * tiles_yx[1] + k - row * width.index_select(0, gid)
    tile, perm = torch.sort(tile.int(), stable=True)  # int32 sorts twice as fast
    gid = gid.index_select(0, perm)
    load = torch.bincount(tile, minlength=I * tiles_yx[0] * tiles_yx[1])  # (I * tiles,)
    groups = _group_tiles(gid, load, I * N, s * s, config.chunk_size)
    return TilePlan(groups, I, tiles_yx, I * N)


def _pixel_boxes(means2d, cov2d, opacities, visible, image_size, config):
    """Opacity-aware pixel bounding boxes [lo, hi] (inclusive, x then y), clipped to the image.

    alpha >= alpha_min needs q <= ln(o / alpha_min), an ellipse of half-widths
    sqrt(2 ln(o / alpha_min) Sigma'_xx) and likewise in y. Pixel u is inside if its centre
    u + 0.5 is. Gaussians whose box misses the image are marked invisible.
    """
    H, W = image_size
    visible = visible & (opacities >= config.alpha_min)
    tau = 2 * torch.log(opacities.clamp_min(config.alpha_min) / config.alpha_min)  # (I, N)
    half = (tau[..., None] * cov2d[..., 0::2]).sqrt() * 1.01 + 1e-2  # (I, N, 2), 1 % margin
    size = torch.tensor([W, H], dtype=means2d.dtype, device=means2d.device)
    lo = torch.ceil(means2d - half - 0.5)  # (I, N, 2) first pixel inside
    hi = torch.floor(means2d + half - 0.5)  # last pixel inside
    visible = visible & ((lo <= hi) & (hi >= 0) & (lo <= size - 1)).all(-1)
    lo = torch.maximum(lo, torch.zeros_like(size)).minimum(size - 1).long()
    hi = torch.minimum(hi, size - 1).maximum(torch.zeros_like(size)).long()
    return lo, hi, visible


def _group_tiles(gid, load, pad, pixels, chunk_size):
    """Pack tiles into dense (T, L) blocks of gids, padded with ``pad``.

    Tiles are grouped by load rounded up to a power of two (at least 16), so padding wastes less
    than half of a block; a block holds at most ``chunk_size`` elements (T * L * pixels), but
    never less than one tile.
    """
    offsets = torch.cumsum(load, 0) - load
    tiles = torch.nonzero(load).squeeze(1)
    if tiles.numel() == 0:
        return []
    bucket = torch.ceil(torch.log2(load[tiles].double())).clamp_min(4).long()
    groups = []
    for b in range(int(bucket.max()), 3, -1):
        in_bucket = tiles[bucket == b]
        if in_bucket.numel() == 0:
            continue
        L = int(load[in_bucket].max())
        slot = torch.arange(L, device=gid.device)  # (L,)
        for chunk in in_bucket.split(max(1, chunk_size // (L * pixels))):
            index = (offsets[chunk, None] + slot).clamp_max(gid.numel() - 1)  # (T, L)
            gids = gid.index_select(0, index.flatten()).view(index.shape)
            groups.append((chunk, gids.masked_fill(slot >= load[chunk, None], pad)))
    return groups


# ----------------------------------------------------------------------------- 4-5. compositing

class _Blend(NamedTuple):
    alpha: torch.Tensor  # (T, L, S) alpha after clamp, skip and stop (0 where not composited)
    trans: torch.Tensor  # (T, L, S) T_i, transmittance in front of the pair


def _monomials(s, like):
    """phi(p) = [x^2, x y, y^2, x, y, 1] at the S = s * s pixel centres of a tile, in coordinates
    relative to the tile's centre (small numbers keep float32 rounding small). (S, 6) row-major."""
    offs = torch.arange(s, dtype=like.dtype, device=like.device) + (0.5 - s / 2)
    y, x = torch.meshgrid(offs, offs, indexing="ij")
    x, y = x.flatten(), y.flatten()  # (S,)
    return torch.stack([x * x, x * y, y * y, x, y, torch.ones_like(x)], dim=-1)


def _exponent_coeffs(g, tiles, plan, s):
    """Coefficients beta (T*L, 6) with o exp(-q(p)) = exp(-beta . phi(p)) on each pair's tile.

    g (6, T*L): the pairs' [mean_x, mean_y, a, b, c, o]. q = 1/2 (a dx^2 + c dy^2) + b dx dy with
    (dx, dy) = mean - p is quadratic in p, so with the mean m relative to the tile's centre,
    beta = [a/2, b, c/2, -(a mx + b my), -(b mx + c my), 1/2 a mx^2 + b mx my + 1/2 c my^2 - ln o]
    (3DGS eq. 4, with the opacity folded in). The padding column (o = 0) gets ln o = -69, so
    it never passes the alpha_min test. Also returns the tile-local means (mx, my), (T*L,) each.
    """
    T = tiles.numel()
    ty, tx = (tiles // plan.tiles_yx[1]) % plan.tiles_yx[0], tiles % plan.tiles_yx[1]  # (T,)
    mx = (g[0].view(T, -1) - (tx * s + s / 2)[:, None]).flatten()  # (T*L,)
    my = (g[1].view(T, -1) - (ty * s + s / 2)[:, None]).flatten()
    a, b, c, o = g[2:]
    lx, ly = a * mx + b * my, b * mx + c * my  # Sigma'^-1 m
    log_o = torch.log(o.clamp_min(1e-30))
    beta = torch.stack([0.5 * a, b, 0.5 * c, -lx, -ly, 0.5 * (mx * lx + my * ly) - log_o], dim=-1)
    return beta, (mx, my)


def _blend(beta, phi, shape, config):
    """Alphas and transmittances of one block (step 4). beta (T*L, 6), phi (S, 6), shape (T, L).

    This is the hot loop: it runs on T * L * S elements, so it works in place and uses
    F.threshold (a fast select) where a mask would cost a pass of its own. The exponent is
    capped where alpha would be below alpha_min anyway, which changes nothing but keeps exp
    off its slow path (results that underflow to denormals cost ~15x on a CPU).
    """
    exponent = (beta @ phi.T).view(*shape, -1)  # (T, L, S): q - ln o, one matmul per block
    raw = exponent.clamp_max_(1 - math.log(config.alpha_min)).neg_().exp_()  # o exp(-q)
    alpha = F.threshold(raw.clamp_max_(config.alpha_max), _below(config.alpha_min, raw.dtype), 0.0)
    incl = torch.cumprod(1 - alpha, dim=1)  # (T, L, S) transmittance after each pair
    alpha.mul_(incl >= config.t_min)  # stop before T would fall below t_min
    trans = F.pad(incl[:, :-1], (0, 0, 1, 0), value=1.0)  # exclusive: T in front of each pair
    return _Blend(alpha, trans)


def _below(x, dtype):
    """The largest number of ``dtype`` below x: F.threshold(v, _below(x), fill) keeps v >= x."""
    x = torch.tensor(x, dtype=dtype)
    return torch.nextafter(x, torch.tensor(-math.inf, dtype=dtype)).item()


def _to_tiles(img, plan, s):
    """(I, H, W, C) image -> (I * tiles, C, S) tile-major, zero-padded to whole tiles."""
    I, H, W, C = img.shape
    (ty, tx) = plan.tiles_yx
    img = F.pad(img, (0, 0, 0, tx * s - W, 0, ty * s - H))  # (I, ty*s, tx*s, C)
    return img.view(I, ty, s, tx, s, C).permute(0, 1, 3, 5, 2, 4).reshape(-1, C, s * s)


def _from_tiles(tiles, plan, s, image_size):
    """Inverse of _to_tiles: (I * tiles, C, S) -> (I, H, W, C)."""
    (ty, tx), C = plan.tiles_yx, tiles.shape[1]
    img = tiles.view(plan.n_images, ty, tx, C, s, s).permute(0, 1, 4, 2, 5, 3)
    return img.reshape(plan.n_images, ty * s, tx * s, C)[:, :image_size[0], :image_size[1]]


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of the planned blocks with a hand-written backward (step 5).

    params (6, I*N): rows [mean_x, mean_y, conic a, b, c, opacity] of every (image, Gaussian);
    feats (C, I*N): what is blended. Returns (I, H, W, C): sum_i w_i feats_i at every pixel; a
    feature that is 1 for every Gaussian blends to alpha = sum_i w_i = 1 - T. Rows rather than
    columns (structure of arrays) make every gathered quantity contiguous, and tiles are kept
    channel-first, (T, C, S): both are what the CPU kernels are fastest on. The forward keeps
    each block's alpha and T for the backward while they fit in ``config.cache_size``; the
    backward recomputes the others.
    """

    @staticmethod
    def forward(ctx, params, feats, plan, image_size, config):
        s = config.tile_size
        params, feats = F.pad(params, (0, 1)), F.pad(feats, (0, 1))  # padding column: o = 0
        phi = _monomials(s, params)  # (S, 6)
        n_tiles = plan.n_images * plan.tiles_yx[0] * plan.tiles_yx[1]
        out = params.new_zeros(n_tiles, feats.shape[0], s * s)  # (I*tiles, C, S)
        budget = config.cache_size if any(ctx.needs_input_grad[:2]) else 0
        ctx.cache = []
        for tiles, gids in plan.groups:
            beta, _ = _exponent_coeffs(params.index_select(1, gids.flatten()), tiles, plan, s)
            blend = _blend(beta, phi, gids.shape, config)
            fe = feats.index_select(1, gids.flatten()).view(-1, *gids.shape)  # (C, T, L)
            out[tiles] = torch.bmm(fe.transpose(0, 1), blend.alpha * blend.trans)  # (T, C, S)
            keep = blend.alpha.numel() <= budget  # w_i = alpha_i T_i, 3DGS eq. 3
            budget -= blend.alpha.numel() if keep else 0
            ctx.cache.append(blend if keep else None)
        ctx.save_for_backward(params, feats)
        ctx.plan, ctx.config = plan, config
        return _from_tiles(out, plan, s, image_size)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        params, feats = ctx.saved_tensors
        plan, config, s = ctx.plan, ctx.config, ctx.config.tile_size
        grad_out = _to_tiles(grad_out, plan, s)  # (I*tiles, C, S)
        phi = _monomials(s, params)  # (S, 6)
        d_params, d_feats = torch.zeros_like(params), torch.zeros_like(feats)
        for (tiles, gids), blend in zip(plan.groups, ctx.cache):
            index = gids.flatten()  # (T*L,)
            g = params.index_select(1, index)  # (6, T*L)
            beta, local_means = _exponent_coeffs(g, tiles, plan, s)
            blend = blend or _blend(beta, phi, gids.shape, config)
            g_out = grad_out[tiles]  # (T, C, S)
            weights = blend.alpha * blend.trans  # (T, L, S)
            d_fe = torch.bmm(g_out, weights.transpose(1, 2))  # (T, C, L): sum_p w_i dL/dout
            d_feats.index_add_(1, index, d_fe.transpose(0, 1).reshape(feats.shape[0], -1))
            fe = feats.index_select(1, index).view(-1, *gids.shape)  # (C, T, L)
            h = torch.bmm(fe.permute(1, 2, 0), g_out)  # (T, L, S): dL/dw_i
            d_beta = _exponent_grads(blend, weights, h, phi, config)  # (6, T*L)
            d_params.index_add_(1, index, _coeff_grads(d_beta, local_means, g))
        return d_params[:, :-1], d_feats[:, :-1], None, None, None


def _exponent_grads(blend, weights, h, phi, config):
    """dL/dbeta (6, T*L) of one block from w_i and h_i = dL/dw_i, (T, L, S) each.

    dL/dalpha_k = T_k h_k - sum_{i > k} w_i h_i / (1 - alpha_k) (module docstring, step 5);
    alpha = exp(-beta . phi) where unclamped, so dL/dbeta = -sum_p dL/dalpha alpha phi(p).
    """
    wh = weights.mul_(h)  # the weights are not needed any more: reuse their buffer
    behind = wh.cumsum(1).neg_().add_(wh.sum(1, keepdim=True))  # sum_{i > k} w_i h_i
    d_alpha = (blend.trans * h).sub_(behind.div_(1 - blend.alpha))
    d_alpha.mul_(blend.alpha).mul_(blend.alpha < config.alpha_max)  # 0 if clamped or not drawn
    return -(phi.T @ d_alpha.view(-1, phi.shape[0]).T)  # (6, T*L)


def _coeff_grads(d_beta, local_means, g):
    """Chain dL/dbeta (6, T*L) to dL/d[mean_x, mean_y, a, b, c, o] (6, T*L), beta as in
    _exponent_coeffs (the shift to tile-local coordinates has a unit Jacobian)."""
    mx, my = local_means
    a, b, c, o = g[2:]
    g_xx, g_xy, g_yy, g_x, g_y, g_1 = d_beta
    lx, ly = a * mx + b * my, b * mx + c * my
    return torch.stack([
        lx * g_1 - a * g_x - b * g_y,                      # mean_x
        ly * g_1 - b * g_x - c * g_y,                      # mean_y
        0.5 * (g_xx - 2 * mx * g_x + mx * mx * g_1),       # a
        g_xy - my * g_x - mx * g_y + mx * my * g_1,        # b
        0.5 * (g_yy - 2 * my * g_y + my * my * g_1),       # c
        -g_1 / o.clamp_min(1e-30),                         # o, via -ln o; padding has g_1 = 0
    ])


# ----------------------------------------------------------------------------- public entry

def rasterize(means, quats, scales, opacities, sh, w2c, K, image_size, background=None,
              config=RasterConfig()):
    """Render B scenes of N Gaussians into V cameras each (the module docstring walks through it).

    means (B, N, 3); quats (B, N, 4) wxyz, any norm; scales (B, N, 3) > 0; opacities (B, N) in
    [0, 1]; sh (B, N, M, 3) with M = (d + 1)^2, d in 0..4; w2c (B, V, 4, 4) OpenCV world-to-camera;
    K (B, V, 3, 3) in pixels; image_size (H, W); background (B, 3) or None for black.
    Returns RenderOutput(color (B, V, H, W, 3), depth (B, V, H, W), alpha (B, V, H, W)),
    differentiable with respect to every tensor argument.
    """
    B, N, V, H, W = _check_inputs(means, quats, scales, opacities, sh, w2c, K, image_size,
                                  background)
    proj = project(means, quats, scales, w2c, K, (H, W), config)
    colors = sh_colors(sh, means, w2c)  # (B, V, N, 3)
    opac = opacities[:, None].expand(B, V, N)  # (B, V, N)
    plan = plan_tiles(proj.means2d.detach().flatten(0, 1), proj.cov2d.detach().flatten(0, 1),
                      opac.detach().flatten(0, 1), proj.depths.detach().flatten(0, 1),
                      proj.visible.flatten(0, 1), (H, W), config)
    params = torch.cat([proj.means2d.movedim(-1, 0), proj.conics.movedim(-1, 0), opac[None]])
    ones = torch.ones_like(proj.depths)  # blends to alpha = sum_i w_i
    feats = torch.cat([colors.movedim(-1, 0), proj.depths[None], ones[None]])  # (5, B, V, N)
    blended = _Composite.apply(params.reshape(6, -1), feats.reshape(5, -1), plan, (H, W), config)
    blended = blended.view(B, V, H, W, 5)
    color, depth, alpha = blended[..., :3], blended[..., 3], blended[..., 4]
    if background is not None:
        color = color + (1 - alpha[..., None]) * background[:, None, None, None]  # + T bg
    return RenderOutput(color, depth, alpha)


def _check_inputs(means, quats, scales, opacities, sh, w2c, K, image_size, background):
    """Validate shapes, dtypes and devices; returns B, N, V, H, W. Raises ValueError."""
    if not (isinstance(image_size, (tuple, list)) and len(image_size) == 2
            and all(isinstance(v, int) and v > 0 for v in image_size)):
        raise ValueError(f"image_size: expected (H, W) positive ints, got {image_size!r}")
    if not (torch.is_tensor(means) and means.dim() == 3 and means.shape[-1] == 3):
        raise ValueError(f"means: expected (B, N, 3), got {_shape(means)}")
    B, N = means.shape[:2]
    V = w2c.shape[1] if torch.is_tensor(w2c) and w2c.dim() == 4 else -1
    M = sh.shape[2] if torch.is_tensor(sh) and sh.dim() == 4 else -1
    expected = {"quats": (quats, (B, N, 4)), "scales": (scales, (B, N, 3)),
                "opacities": (opacities, (B, N)), "sh": (sh, (B, N, M, 3)),
                "w2c": (w2c, (B, V, 4, 4)), "K": (K, (B, V, 3, 3))}
    if background is not None:
        expected["background"] = (background, (B, 3))
    for name, (tensor, shape) in expected.items():
        if not torch.is_tensor(tensor) or tuple(tensor.shape) != shape or -1 in shape:
            want = "(" + ", ".join("?" if d == -1 else str(d) for d in shape) + ")"
            raise ValueError(f"{name}: expected shape {want}, got {_shape(tensor)}")
        if tensor.dtype != means.dtype or tensor.device != means.device:
            raise ValueError(f"{name}: expected dtype {means.dtype} on {means.device} like means, "
                             f"got {tensor.dtype} on {tensor.device}")
    if not means.is_floating_point():
        raise ValueError(f"means: expected a floating-point dtype, got {means.dtype}")
    if M not in (1, 4, 9, 16, 25):
        raise ValueError(f"sh: expected M = (d + 1)^2 coefficients with d in 0..4, got M = {M}")
    return B, N, V, image_size[0], image_size[1]


def _shape(x):
    return tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
