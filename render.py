"""render.py: a pure-PyTorch differentiable 3D Gaussian splatter.

NAS3R learns only through this file: the photometric error of a rendered target view is the whole
training signal, and every gradient that reaches the predicted cameras and the predicted
Gaussians passes through here. It is plain PyTorch (no compiled extension), so the same code runs
on a CPU, Apple MPS and CUDA, and it reads top to bottom next to the papers: 3D Gaussian splatting
(Kerbl et al. 2023, "3DGS" below) and EWA splatting (Zwicker et al. 2002, "EWA").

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

The algorithm, for one camera and one pixel (the code does all of them at once)
----------------------------------------------------------------------------------
1. Project (``project``). A Gaussian has a mean mu, a rotation q, scales s, an opacity o and SH
   coefficients k; its covariance is Sigma = R(q) diag(s)^2 R(q)^T (3DGS eq. 6). With
   w2c = [W | t], the camera-frame mean is p = W mu + t = (x, y, z). A Gaussian with
   z <= near (0.01) is culled, and its z is replaced by 1 *before* anything divides by it, so
   neither the forward nor the backward ever sees 1/0. Its centre lands at
   mu' = (fx x / z + cx, fy y / z + cy). EWA replaces the perspective map by its Jacobian at p
   (EWA eq. 29, 3DGS eq. 5):

       J = [[fx / z, 0, -fx x' / z], [0, fy / z, -fy y' / z]],   Sigma' = J W Sigma W^T J^T + 0.3 I,

   where x' = x / z is clamped to [-(cx + 0.3 W / 2) / fx, (W - cx + 0.3 W / 2) / fx] (the
   frustum widened by 30 % of tan(fov_x / 2) = W / 2 / fx on each side, i.e. 1.3 tan(fov / 2)
   when cx = W / 2), and y' = y / z likewise: far outside the view the linearisation means
   nothing and the clamp keeps the footprint bounded. The 0.3 px^2 is 3DGS's anti-aliasing
   low-pass filter (without opacity compensation). The conic Sigma'^-1 = L L^T is kept as its
   Cholesky factor L, which has a closed form for a 2x2 matrix.
2. Colour (``sh_colors``). c = max(sum_lm k_lm Y_lm(d) + 0.5, 0), with d the unit vector from
   the camera centre -W^T t to mu and Y_lm the real spherical harmonics of degree <= 4 in the
   sign convention of 3DGS (Condon-Shortley phase, m = -l..l).
3. Bin (``plan_tiles``). At pixel centre x the power of a Gaussian is
   q = 1/2 (mu' - x)^T Sigma'^-1 (mu' - x) and its alpha is alpha = min(0.99, o exp(-q))
   (3DGS eqs. 2-3). Pairs with alpha < 1/255 are skipped (3DGS Sec. 6), so a Gaussian reaches
   only pixels with q <= ln(255 o): an ellipse whose bounding box has half-widths
   sqrt(2 ln(255 o) Sigma'_xx) and sqrt(2 ln(255 o) Sigma'_yy). This opacity-aware box (1 %
   wider, against rounding) replaces 3DGS's 3-sigma radius; it never drops a pair that the alpha
   rule keeps, so the image is exactly the one the rules below define, with no extra cut-off.
   Each (tile, Gaussian) pair whose box touches the tile is listed, sorted by image, tile and
   depth (3DGS Sec. 6). Tiles are 4 x 4 pixels, and their lists, longest first, are padded into
   dense blocks of T tiles x L slots x S = 16 pixels (``TilePlan``).
4. Composite (``_Composite``), front to back along each pixel's list (3DGS eqs. 1-3):

       T_i = prod_{j < i} (1 - alpha_j),   w_i = alpha_i T_i,
       color = sum_i w_i c_i + (1 - alpha) bg,   depth = sum_i w_i z_i,   alpha = sum_i w_i,

   and alpha = 1 - T, T the transmittance left behind the last composited Gaussian. Early
   stop: Gaussian i is composited only while the transmittance *after* it, T_i (1 - alpha_i), is
   still >= 1e-4; the first one that would take T below 1e-4 is left out, and so is everything
   behind it (the rule of the 3DGS CUDA kernel). Skipped pairs count as alpha_i = 0. Depth is
   the expected z, not divided by alpha (``RenderOutput.normalized_depth`` does that).
   On a block, q = 1/2 |L^T (mu' - x)|^2 = 1/2 (u^2 + v^2) with u affine in the pixel and v
   constant along a pixel row, so ln alpha = ln o - q for all its pixels is one small matrix
   product; the sums over i are a batched matrix product too.
5. Backward (``_Composite.backward``), by hand, so that no per-pixel autograd graph is stored.
   With h_i = dL/dw_i (the pixel's output gradient dotted with Gaussian i's colour, depth and
   1 for alpha), the 3DGS backward reads, as a suffix sum instead of a back-to-front loop,

       dL/dalpha_k = T_k h_k - (sum_{i > k} w_i h_i) / (1 - alpha_k),

   (1 - alpha >= 0.01 by the clamp, which itself passes no gradient). Then
   dL/d(ln alpha) = alpha dL/dalpha, and the chain rule through u and v reaches the 2D mean,
   L and ln o of every pair. Everything before the compositing (projection, colour, the
   Cholesky factor) is ordinary autograd, which carries the gradients on to the means,
   quaternions, scales, opacities, SH coefficients, the pose w2c and the intrinsics fx, fy, cx,
   cy. The tile plan is discrete (piecewise constant) and needs none.

Memory is bounded: blocks are composited ``RasterConfig.chunk_size`` elements at a time, and the
forward keeps the alphas and transmittances for the backward only up to ``cache_size``; the rest
is recomputed block by block. Speed: see bench.py.
"""
import bisect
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
    tile_size: int = 4          # tile side in pixels; 4 measured fastest on a CPU (bench.py)
    chunk_size: int = 2 ** 18   # most (tile, list slot, pixel) elements composited at once:
                                # bounds the working memory (1 MB per float32 buffer)
    cache_size: int = 2 ** 25   # most elements whose alpha and T the forward keeps for the
                                # backward (8 bytes each in float32); the rest is recomputed

    def __post_init__(self):
        if not 0 < self.alpha_min <= self.alpha_max < 1:
            raise ValueError(f"RasterConfig: need 0 < alpha_min <= alpha_max < 1, got "
                             f"alpha_min={self.alpha_min}, alpha_max={self.alpha_max}")
        if self.low_pass <= 0:
            raise ValueError(f"RasterConfig: low_pass must be > 0 (it keeps every 2D covariance "
                             f"invertible), got {self.low_pass}")
        if self.tile_size < 1 or self.chunk_size < 1 or self.cache_size < 0:
            raise ValueError(f"RasterConfig: need tile_size >= 1, chunk_size >= 1 and "
                             f"cache_size >= 0, got {self.tile_size}, {self.chunk_size} and "
                             f"{self.cache_size}")


class RenderOutput(NamedTuple):
    color: torch.Tensor  # (B, V, H, W, 3) composited colour over the background
    depth: torch.Tensor  # (B, V, H, W) expected z-depth sum_i w_i z_i, NOT divided by alpha
    alpha: torch.Tensor  # (B, V, H, W) accumulated opacity 1 - T

    def normalized_depth(self, eps=1e-6):
        """Depth of the visible surface, depth / alpha (0 where nothing was drawn)."""
        return self.depth / self.alpha.clamp_min(eps)


# ----------------------------------------------------------------------------- 1. projection

class Projection(NamedTuple):
    means2d: torch.Tensor  # (B, V, N, 2) pixel coordinates of the centres
    cov2d: torch.Tensor    # (B, V, N, 3) [xx, xy, yy] of Sigma' (low-pass included)
    chol: torch.Tensor     # (B, V, N, 3) [l00, l10, l11]: the conic Sigma'^-1 = L L^T with
                           # L = [[l00, 0], [l10, l11]], so the power is q = |L^T d|^2 / 2
    depths: torch.Tensor   # (B, V, N) camera-frame z
    visible: torch.Tensor  # (B, V, N) bool: in front of the near plane with a finite footprint


def project(means, quats, scales, w2c, K, image_size, config=RasterConfig()):
    """EWA projection of every Gaussian into every camera (step 1 of the module docstring).

    means (B, N, 3), quats (B, N, 4), scales (B, N, 3), w2c (B, V, 4, 4), K (B, V, 3, 3).
    Sigma' = J W Sigma W^T J^T = (J W M)(J W M)^T with M = R(q) diag(s), so its entries are
    dot products of the two rows u, v of J W M and no 3x3 covariance is formed.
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
    # The conic Sigma'^-1 = [[yy, -xy], [-xy, xx]] / det factors as L L^T in closed form:
    chol = torch.stack([(yy / det).sqrt(), -xy / (yy * det).sqrt(), yy.rsqrt()], dim=-1)
    cov2d = torch.stack([xx, xy, yy], dim=-1)  # (B, V, N, 3)
    return Projection(means2d, cov2d, chol, z, in_front & finite)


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
    gids: torch.Tensor     # (P,) the Gaussian (index into I*N) in every list slot; I*N = padding
    centres: torch.Tensor  # (2, P) pixel coordinates (x, y) of the centre of every slot's tile
    blocks: list         # [(tiles (T,), start, T, L)]: T tiles whose lists, padded to length L,
                         # fill the slots [start, start + T * L) row by row
    n_images: int        # I = B * V
    tiles_yx: tuple      # (tiles per column, tiles per row)


@torch.no_grad()
def plan_tiles(means2d, cov2d, opacities, depths, visible, image_size, config=RasterConfig()):
    """List, for every tile of every image, the Gaussians that may touch it, front to back.

    means2d (I, N, 2), cov2d (I, N, 3), opacities (I, N), depths (I, N), visible (I, N); all
    detached (the plan is discrete). Returns a TilePlan whose blocks hold tiles of similar load,
    each tile's list padded to the block's longest (step 3 of the module docstring).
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
    column = k - row * width.index_select(0, gid)
    tile = first_tile.index_select(0, gid) + row * tiles_yx[1] + column  # (P,) global tile id
    n_tiles = I * tiles_yx[0] * tiles_yx[1]
    key = tile.to(torch.int16 if n_tiles <= 2 ** 15 else torch.int32)  # small keys sort faster
    tile, perm = torch.sort(key, stable=True)
    gid = gid.index_select(0, perm)
    load = torch.bincount(tile, minlength=n_tiles)  # (I * tiles,) list lengths
    gids, slot_tiles, blocks = _pack_blocks(gid, load, I * N, s * s, config.chunk_size)
    ty, tx = torch.meshgrid(torch.arange(tiles_yx[0]), torch.arange(tiles_yx[1]), indexing="ij")
    centres = torch.stack([tx.flatten(), ty.flatten()]).repeat(1, I) * s + s / 2  # (2, tiles)
    centres = centres.to(means2d).index_select(1, slot_tiles)  # (2, P)
    return TilePlan(gids, centres, blocks, I, tiles_yx)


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


def _pack_blocks(gid, load, pad, pixels, chunk_size):
    """Pack the tiles' depth-sorted lists into dense blocks of slots, padded with ``pad``.

    gid (P,) sorted by tile; load (I * tiles,) list lengths. Tiles are taken longest list first,
    and a block of T tiles, padded to the length L of its first list, ends when it would exceed
    ``chunk_size`` elements (T * L * pixels; at least one tile) or when the lists get shorter
    than L / 2, so padding never wastes more than half a block and usually much less.
    Returns the slots' gids and tiles, both (P',), and the blocks [(tiles, start, T, L)].
    """
    offsets = torch.cumsum(load, 0) - load
    order = torch.argsort(load, descending=True, stable=True)
    lengths = load.index_select(0, order).tolist()
    negated = [-x for x in lengths]  # ascending, for bisect
    n = bisect.bisect_left(negated, 0)  # tiles with a non-empty list
    gids, slot_tiles, blocks, i, start = [gid[:0]], [gid[:0]], [], 0, 0
    while i < n:
        L = lengths[i]
        end = min(i + max(1, chunk_size // (L * pixels)), n,
                  bisect.bisect_left(negated, -(L // 2), i))  # the first list <= L / 2
        tiles = order[i:end]  # (T,)
        slot = torch.arange(L, device=gid.device)  # (L,)
        index = (offsets.index_select(0, tiles)[:, None] + slot).clamp_max(gid.numel() - 1)
        block = gid.index_select(0, index.flatten()).view(index.shape)  # (T, L)
        empty = slot >= load.index_select(0, tiles)[:, None]
        gids.append(block.masked_fill(empty, pad).flatten())
        slot_tiles.append(tiles.repeat_interleave(L))
        blocks.append((tiles, start, end - i, L))
        start, i = start + (end - i) * L, end
    return torch.cat(gids), torch.cat(slot_tiles), blocks


# ----------------------------------------------------------------------------- 4-5. compositing

class _Blend(NamedTuple):
    alpha: torch.Tensor  # (T, L, S) alpha after the clamp and the skip (0 for skipped pairs)
    trans: torch.Tensor  # (T, L, S) T_i in front of the pair where it is drawn, 0 after the stop


def _footprints(g, centres, s):
    """The power of every slot's Gaussian on its tile, q = 1/2 (u^2 + v^2), as coefficients.

    g (6, P): the slots' [mean_x, mean_y, l00, l10, l11, ln o] (see Projection.chol); centres
    (2, P): their tiles' centres. With d = mean - p, q = 1/2 |L^T d|^2 = 1/2 (u^2 + v^2) where
    u = l00 dx + l10 dy is affine in the pixel and v = l11 dy depends on its row only. Every term
    stays of the size of sqrt(q), which keeps float32 exact to ~1e-7 for any tile size (expanding
    q into a quadratic polynomial of p would not). In coordinates relative to the tile's centre,
    returns u_coef (3, P) with u(p) = u_coef . [1, x, y], rows (s, P) = ln o - v^2 / 2 at the
    tile's rows, so that ln alpha = rows - u^2 / 2 before the clamp (3DGS eq. 4), and the local
    means and row offsets that the backward needs.
    """
    mx, my = g[0] - centres[0], g[1] - centres[1]  # (P,) the means relative to the tiles
    row_y = torch.arange(s, dtype=g.dtype, device=g.device) + (0.5 - s / 2)  # (s,)
    dy = my - row_y[:, None]  # (s, P)
    v = g[4] * dy
    rows = torch.addcmul(g[5], v, v, value=-0.5)  # (s, P)
    u_coef = torch.stack([g[2] * mx + g[3] * my, -g[2], -g[3]])  # (3, P)
    return u_coef, rows, (mx, my, dy, v)


def _footprint_grads(g, local, d_u_coef, d_rows):
    """Chain dL/du_coef (3, P) and dL/drows (s, P) back to g = [mean_x, mean_y, l00, l10, l11,
    ln o] (6, P), with u_coef and rows as in _footprints."""
    mx, my, dy, v = local
    gu, d_v = d_u_coef[0], -d_rows * v  # (P,), (s, P)
    return torch.stack([
        gu * g[2],                                     # mean_x
        gu * g[3] + g[4] * d_v.sum(0),                 # mean_y
        gu * mx - d_u_coef[1],                         # l00
        gu * my - d_u_coef[2],                         # l10
        (d_v * dy).sum(0),                             # l11
        d_rows.sum(0),                                 # ln o
    ])


def _pixel_basis(s, like):
    """[1, x, y] at the S = s * s pixel centres of a tile, relative to its centre, (S, 3), and
    the (S, s) indicator of each pixel's row."""
    offs = torch.arange(s, dtype=like.dtype, device=like.device) + (0.5 - s / 2)
    y, x = torch.meshgrid(offs, offs, indexing="ij")
    basis = torch.stack([torch.ones_like(x), x, y], dim=-1).view(s * s, 3)
    rows = torch.eye(s, dtype=like.dtype, device=like.device).repeat_interleave(s, dim=0)
    return basis, rows


def _blend(u_coef, rows, basis, row_of, shape, config):
    """Alphas and transmittances of one block (step 4). u_coef (3, T*L), rows (s, T*L),
    basis (S, 3) and row_of (S, s) from _pixel_basis, shape (T, L).

    This is the hot loop: it runs on T * L * S elements, so it works in place and uses
    F.threshold (a fast select) instead of masks. ln alpha is floored where alpha would be
    below alpha_min anyway, which changes nothing but keeps exp off its slow path (results that
    underflow to denormals cost ~15x on a CPU). The stop rule is applied to T, not to alpha:
    T_i = T_{i+1} / (1 - alpha_i) where T_{i+1} >= t_min, else 0.
    """
    u = u_coef.T @ basis.T  # (T*L, S): one matmul per block
    log_alpha = u.square_().addmm_(rows.T, row_of.T, beta=-0.5).view(*shape, -1)  # (T, L, S)
    alpha = log_alpha.clamp_min_(math.log(config.alpha_min) - 1).exp_()
    alpha.clamp_max_(config.alpha_max)
    F.threshold(alpha, _below(config.alpha_min, alpha.dtype), 0.0, inplace=True)  # skip faint
    one_minus = 1 - alpha
    after = torch.cumprod(one_minus, dim=1)  # (T, L, S): transmittance after each pair
    F.threshold(after, _below(config.t_min, alpha.dtype), 0.0, inplace=True)  # the stop
    return _Blend(alpha, after.div_(one_minus))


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

    params (6, I*N): rows [mean_x, mean_y, l00, l10, l11, ln o] of every (image, Gaussian), L
    the Cholesky factor of the conic (Projection.chol);
    feats (C, I*N): what is blended. Returns (I, H, W, C): sum_i w_i feats_i at every pixel; a
    feature that is 1 for every Gaussian blends to alpha = sum_i w_i = 1 - T. Rows rather than
    columns (structure of arrays) make every gathered quantity contiguous, and tiles are kept
    channel-first, (T, C, S): both are what the CPU kernels are fastest on. The forward keeps
    each block's alpha and T for the backward while they fit in ``config.cache_size``; the
    backward recomputes the others.
    """

    @staticmethod
    def forward(ctx, params, feats, plan, image_size, config):
        s, C = config.tile_size, feats.shape[0]
        pad = torch.tensor([0, 0, 1, 0, 1, -69.0], dtype=params.dtype, device=params.device)
        params = torch.cat([params, pad[:, None]], 1)  # padding column: o = 1e-30, never drawn
        feats = F.pad(feats, (0, 1))
        g = params.index_select(1, plan.gids)  # (6, P)
        u_coef, rows, _ = _footprints(g, plan.centres, s)  # (3, P), (s, P)
        fe = feats.index_select(1, plan.gids)  # (C, P)
        basis, row_of = _pixel_basis(s, params)  # (S, 3), (S, s)
        n_tiles = plan.n_images * plan.tiles_yx[0] * plan.tiles_yx[1]
        out = params.new_zeros(n_tiles, C, s * s)  # (I*tiles, C, S)
        budget = config.cache_size if any(ctx.needs_input_grad[:2]) else 0
        ctx.cache = []
        for tiles, start, T, L in plan.blocks:
            slots = slice(start, start + T * L)
            blend = _blend(u_coef[:, slots], rows[:, slots], basis, row_of, (T, L), config)
            weights = blend.alpha * blend.trans  # (T, L, S): w_i = alpha_i T_i, 3DGS eq. 3
            out[tiles] = torch.bmm(fe[:, slots].view(C, T, L).transpose(0, 1), weights)
            keep = weights.numel() <= budget
            budget -= weights.numel() if keep else 0
            ctx.cache.append(blend if keep else None)
        ctx.save_for_backward(params, feats, g, fe)
        ctx.plan, ctx.config = plan, config
        return _from_tiles(out, plan, s, image_size)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        params, feats, g, fe = ctx.saved_tensors  # g (6, P), fe (C, P): the slots' values
        plan, config, s, C = ctx.plan, ctx.config, ctx.config.tile_size, feats.shape[0]
        grad_out = _to_tiles(grad_out, plan, s)  # (I*tiles, C, S)
        u_coef, rows, local = _footprints(g, plan.centres, s)  # (3, P), (s, P)
        basis, row_of = _pixel_basis(s, params)  # (S, 3), (S, s)
        d_u_coef, d_rows, d_fe = map(torch.empty_like, (u_coef, rows, fe))
        for (tiles, start, T, L), blend in zip(plan.blocks, ctx.cache):
            slots = slice(start, start + T * L)
            u_c = u_coef[:, slots]
            if blend is None:  # not kept by the forward: recompute
                blend = _blend(u_c, rows[:, slots], basis, row_of, (T, L), config)
            g_out = grad_out[tiles]  # (T, C, S)
            weights = blend.alpha * blend.trans  # (T, L, S)
            d_w = torch.bmm(g_out, weights.transpose(1, 2))  # (T, C, L): sum_p w_i dL/dout
            d_fe[:, slots] = d_w.transpose(0, 1).reshape(C, -1)
            h = torch.bmm(fe[:, slots].view(C, T, L).permute(1, 2, 0), g_out)  # (T, L, S) dL/dw
            minus_d_log = _minus_log_alpha_grads(blend, weights, h, config)  # (T, L, S)
            u = (u_c.T @ basis.T).view(T, L, s * s)  # recomputed; ln alpha = rows - u^2 / 2
            d_u_coef[:, slots] = basis.T @ u.mul_(minus_d_log).view(T * L, -1).T
            d_rows[:, slots] = -(row_of.T @ minus_d_log.view(T * L, -1).T)
        d_g = _footprint_grads(g, local, d_u_coef, d_rows)  # (6, P)
        d_params = torch.zeros_like(params).index_add_(1, plan.gids, d_g)
        d_feats = torch.zeros_like(feats).index_add_(1, plan.gids, d_fe)
        return d_params[:, :-1], d_feats[:, :-1], None, None, None


def _minus_log_alpha_grads(blend, weights, h, config):
    """-dL/d(ln alpha) (T, L, S) of one block from w_i and h_i = dL/dw_i, (T, L, S) each.

    dL/dalpha_k = T_k h_k - sum_{i > k} w_i h_i / (1 - alpha_k) (module docstring, step 5). It
    vanishes by itself after the stop (T_k = 0 there, and so are all w_i behind). The clamp
    passes no gradient, and elsewhere dalpha / d(ln alpha) = alpha.
    """
    wh = weights.mul_(h)  # the weights are not needed any more: reuse their buffer
    cum = wh.cumsum(1)
    behind = cum[:, -1:] - cum  # sum_{i > k} w_i h_i, exactly 0 after the stop
    d_alpha = torch.addcdiv(blend.trans * h, behind, 1 - blend.alpha, value=-1)
    minus_free = F.threshold(-blend.alpha, -config.alpha_max, 0.0)  # -alpha if unclamped, else 0
    return d_alpha.mul_(minus_free)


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
    log_opac = torch.log(opac.clamp_min(1e-30))[None]  # (1, B, V, N); o = 0 is culled anyway
    params = torch.cat([proj.means2d.movedim(-1, 0), proj.chol.movedim(-1, 0), log_opac])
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
