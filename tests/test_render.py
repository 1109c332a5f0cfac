"""Tests of render.py: the splatter against a naive dense renderer, gradcheck, analytic images and
the robustness cases of issue #2.

    python -m pytest tests/test_render.py -q

The reference below is written to be obviously correct rather than fast: every pixel against
every Gaussian, explicit 2x3 Jacobians and 3x3 covariances, a general matrix inverse for the
conic, quaternion rotation by Hamilton products and spherical harmonics from the associated
Legendre recurrence. It shares no code with render.py except the RasterConfig constants. All
tests run on the CPU in a few seconds.
"""
import math

import pytest
import torch

import render
from render import RasterConfig


# ----------------------------------------------------------------------------- the reference

def rotate_by_quaternion(q, v):
    """q v q* for unit-normalised wxyz quaternions q (..., 4) and vectors v (..., 3)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, u = q[..., :1], q[..., 1:]
    t = 2 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def rotation_matrices(q):
    """Columns are the rotated basis vectors. (..., 4) -> (..., 3, 3)."""
    eye = torch.eye(3, dtype=q.dtype)
    return torch.stack([rotate_by_quaternion(q, e.expand(*q.shape[:-1], 3)) for e in eye], -1)


def real_sh(dirs, degree):
    """Real spherical harmonics with the Condon-Shortley phase, m = -l..l, from the definition
    Y_lm = sqrt(2) K_lm P_l^|m|(cos theta) {cos m phi | sin |m| phi}. dirs (..., 3) unit."""
    x, y, z = dirs.unbind(-1)
    phi = torch.atan2(y, x)
    out = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            p_mm = (-1) ** am * math.prod(range(1, 2 * am, 2)) * (1 - z * z).clamp_min(0) ** (am / 2)
            p_prev, p = p_mm, z * (2 * am + 1) * p_mm  # P_m^m, P_{m+1}^m
            for ll in range(am + 2, l + 1):
                p_prev, p = p, ((2 * ll - 1) * z * p - (ll + am - 1) * p_prev) / (ll - am)
            legendre = p_mm if l == am else p
            k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am)
                          / math.factorial(l + am))
            if m == 0:
                out.append(k * legendre)
            else:
                trig = torch.cos(m * phi) if m > 0 else torch.sin(am * phi)
                out.append(math.sqrt(2) * k * trig * legendre)
    return torch.stack(out, -1)


def dense_render(means, quats, scales, opacities, sh, w2c, K, image_size, background=None,
                 config=RasterConfig()):
    """Every pixel against every Gaussian, with the rules of render.py's docstring."""
    B, N, _ = means.shape
    V, (H, W) = w2c.shape[1], image_size
    degree = round(math.sqrt(sh.shape[2])) - 1
    ys, xs = torch.meshgrid(torch.arange(H, dtype=means.dtype), torch.arange(W, dtype=means.dtype),
                            indexing="ij")
    pixels = torch.stack([xs, ys], -1).reshape(-1, 2) + 0.5  # (H*W, 2) pixel centres
    colors, depths, alphas = [], [], []
    for b in range(B):
        for v in range(V):
            img = _dense_view(means[b], quats[b], scales[b], opacities[b], sh[b], w2c[b, v],
                              K[b, v], (H, W), pixels, degree, config)
            c, d, a = img
            if background is not None:
                c = c + (1 - a)[:, None] * background[b]
            colors.append(c.reshape(H, W, 3))
            depths.append(d.reshape(H, W))
            alphas.append(a.reshape(H, W))
    stack = lambda xs: torch.stack(xs).unflatten(0, (B, V))
    return stack(colors), stack(depths), stack(alphas)


def _dense_view(means, quats, scales, opacities, sh, w2c, K, image_size, pixels, degree, config):
    H, W = image_size
    R, t = w2c[:3, :3], w2c[:3, 3]
    p = means @ R.T + t  # (N, 3)
    z = p[:, 2]
    front = z > config.near
    z_safe = torch.where(front, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    mean2d = torch.stack([fx * p[:, 0] / z_safe + cx, fy * p[:, 1] / z_safe + cy], -1)
    Rq = rotation_matrices(quats)
    cov3 = Rq @ torch.diag_embed(scales ** 2) @ Rq.transpose(-1, -2)
    m = config.clip_margin
    tx = torch.clamp(p[:, 0] / z_safe, -(cx + m * W / 2) / fx, (W - cx + m * W / 2) / fx)
    ty = torch.clamp(p[:, 1] / z_safe, -(cy + m * H / 2) / fy, (H - cy + m * H / 2) / fy)
    zero = torch.zeros_like(z)
    J = torch.stack([torch.stack([fx / z_safe, zero, -fx * tx / z_safe], -1),
                     torch.stack([zero, fy / z_safe, -fy * ty / z_safe], -1)], -2)  # (N, 2, 3)
    cov2 = J @ R @ cov3 @ R.T @ J.transpose(-1, -2) + config.low_pass * torch.eye(2, dtype=z.dtype)
    conic = torch.linalg.inv(cov2)
    d = means - (-R.T @ t)  # from the camera centre
    basis = real_sh(d / d.norm(dim=-1, keepdim=True), degree)  # (N, M)
    col = (torch.einsum("nm,nmc->nc", basis, sh) + 0.5).clamp_min(0)

    order = torch.argsort(z.detach().masked_fill(~front, math.inf), stable=True)  # front to back
    delta = mean2d[None] - pixels[:, None]  # (P, N, 2)
    power = 0.5 * torch.einsum("pni,nij,pnj->pn", delta, conic, delta)
    alpha = torch.clamp(opacities[None] * torch.exp(-power), max=config.alpha_max)
    alpha = (alpha * (alpha >= config.alpha_min) * front[None])[:, order]  # skip faint pairs
    with torch.no_grad():  # the stop: composite i only while T_i (1 - alpha_i) >= t_min
        used = torch.cumprod(1 - alpha, 1) >= config.t_min
    alpha = alpha * used
    T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
    w = alpha * T  # (P, N)
    return w @ col[order], w @ z[order], 1 - torch.prod(1 - alpha, 1)


# ----------------------------------------------------------------------------- scenes

def random_scene(B=2, N=60, V=2, H=20, W=28, degree=2, dtype=torch.float64, seed=0):
    """Gaussians in front of V slightly rotated and shifted cameras, a background colour."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.rand(*shape, generator=g, dtype=dtype)
    randn = lambda *shape: torch.randn(*shape, generator=g, dtype=dtype)
    means = 0.6 * randn(B, N, 3) + torch.tensor([0, 0, 3.0], dtype=dtype)
    c2w = torch.eye(4, dtype=dtype).repeat(B, V, 1, 1)
    c2w[..., :3, :3] = render.quat_to_rotmat(torch.cat([torch.ones(B, V, 1, dtype=dtype),
                                                        0.1 * randn(B, V, 3)], -1))
    c2w[..., :3, 3] = 0.2 * randn(B, V, 3)
    f = 0.9 * W
    K = render.intrinsics(f + rand(B, V), 1.1 * f + rand(B, V), W / 2 + rand(B, V),
                          H / 2 + rand(B, V))
    inputs = [means, randn(B, N, 4), torch.exp(0.5 * randn(B, N, 3) - 2.3), rand(B, N),
              0.3 * randn(B, N, (degree + 1) ** 2, 3), render.invert_rigid(c2w), K]
    return inputs, (H, W), rand(B, 3)


NAMES = ["means", "quats", "scales", "opacities", "sh", "w2c", "K", "background"]


def render_and_grads(fn, inputs, image_size, background, seed=1, **kwargs):
    """Outputs of fn and the gradients of a random linear function of them."""
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    background = background.detach().clone().requires_grad_(True)
    out = fn(*inputs, image_size, background, **kwargs)
    g = torch.Generator().manual_seed(seed)
    loss = sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in out)
    return [o.detach() for o in out], torch.autograd.grad(loss, inputs + [background])


def assert_grads_close(grads, ref, rtol):
    for name, a, b in zip(NAMES, grads, ref):
        if name == "w2c":  # only the top three rows of a rigid transform are used
            a, b = a[..., :3, :], b[..., :3, :]
        assert torch.isfinite(a).all(), name
        err = ((a - b).norm() / b.norm().clamp_min(1e-30)).item()
        assert err <= rtol, f"gradient of {name}: relative error {err:.2e}"


# ----------------------------------------------------------------------------- against the reference

def test_sh_basis_matches_legendre_definition():
    dirs = torch.nn.functional.normalize(torch.randn(200, 3, dtype=torch.float64), dim=-1)
    for degree in range(5):
        torch.testing.assert_close(render.sh_basis(dirs, degree), real_sh(dirs, degree),
                                   rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", [
    dict(),                                              # defaults: 2 scenes x 2 views
    dict(config=RasterConfig(tile_size=16)),
    dict(config=RasterConfig(tile_size=8, chunk_size=500, cache_size=0)),  # many blocks, recompute
    dict(config=RasterConfig(tile_size=3, chunk_size=1)),  # one tile per block
    dict(H=13, W=7, degree=0),                           # H != W, not divisible by the tile
    dict(B=1, V=3, degree=4, H=9, W=17),
    dict(B=3, V=1, degree=1, N=200),                     # dense overlaps: the stop rule fires
    dict(config=RasterConfig(alpha_max=0.999, t_min=1e-3, low_pass=0.1, near=2.9,
                             clip_margin=0.0, alpha_min=0.02)),
])
def test_matches_dense_reference_float64(case):
    config = case.pop("config", RasterConfig())
    inputs, size, bg = random_scene(**case)
    if case.get("N") == 200:
        inputs[3] = 0.5 + 0.5 * inputs[3]  # opaque enough to saturate pixels
    out, grads = render_and_grads(render.rasterize, inputs, size, bg, config=config)
    ref, ref_grads = render_and_grads(dense_render, inputs, size, bg, config=config)
    for name, a, b in zip(["color", "depth", "alpha"], out, ref):
        assert (a - b).abs().max() <= 1e-5, name
    assert_grads_close(grads, ref_grads, rtol=1e-6)


def test_stop_rule_fires_in_the_dense_case():
    """The dense case above is only a test of the stop rule if some pixels do stop."""
    inputs, size, bg = random_scene(B=3, V=1, degree=1, N=200)
    inputs[3] = 0.5 + 0.5 * inputs[3]
    loose = RasterConfig(t_min=1e-30)
    _, _, alpha = render.rasterize(*inputs, size, bg)
    _, _, alpha_loose = render.rasterize(*inputs, size, bg, config=loose)
    assert (alpha_loose - alpha).max() > 1e-6


def test_matches_dense_reference_float32():
    inputs, size, bg = random_scene(dtype=torch.float32)
    out, grads = render_and_grads(render.rasterize, inputs, size, bg)
    ref, ref_grads = render_and_grads(dense_render, inputs, size, bg)
    for name, a, b in zip(["color", "depth", "alpha"], out, ref):
        assert a.dtype == torch.float32 and (a - b).abs().max() <= 1e-5, name
    assert_grads_close(grads, ref_grads, rtol=1e-4)


def test_gradcheck_float64():
    """Finite differences through everything, the camera pose and intrinsics included."""
    inputs, size, bg = random_scene(B=1, N=5, V=2, H=7, W=6, degree=1, seed=3)
    inputs[0] = inputs[0] * 0.3 + torch.tensor([0, 0, 2.1], dtype=torch.float64)  # in view
    inputs[2] = inputs[2] + 0.15  # a few pixels wide
    inputs[3] = 0.3 + 0.5 * inputs[3]
    leaves = [x.clone().requires_grad_(True) for x in inputs + [bg]]

    def fn(*args):
        out = render.rasterize(*args[:7], size, args[7])
        return out.color, out.depth, out.alpha

    assert all(o.abs().sum() > 0 for o in fn(*leaves))  # the scene is in view
    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_batch_elements_are_independent():
    inputs, size, bg = random_scene(B=3, V=2)
    out = render.rasterize(*inputs, size, bg)
    one = render.rasterize(*[x[1:2] for x in inputs], size, bg[1:2])
    for a, b in zip(out, one):
        torch.testing.assert_close(a[1:2], b, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- analytic images

def one_gaussian(z=2.0, scale=0.05, opacity=0.8, color=(0.2, 0.5, 0.9), focal=20.0, size=(15, 17),
                 dtype=torch.float64):
    """An isotropic Gaussian on the optical axis of a camera at the origin."""
    sh = (torch.tensor(color, dtype=dtype) - 0.5) / render.SH_C0
    K = render.intrinsics(*torch.tensor([focal, focal, size[1] / 2, size[0] / 2], dtype=dtype))
    return [torch.tensor([[[0, 0, z]]], dtype=dtype), torch.tensor([[[1.0, 0, 0, 0]]], dtype=dtype),
            torch.full((1, 1, 3), scale, dtype=dtype), torch.tensor([[opacity]], dtype=dtype),
            sh.view(1, 1, 1, 3), torch.eye(4, dtype=dtype)[None, None], K[None, None]], size


def test_isotropic_gaussian_gives_the_analytic_image():
    z, scale, opacity, focal, color = 2.0, 0.05, 0.8, 20.0, torch.tensor([0.2, 0.5, 0.9])
    inputs, (H, W) = one_gaussian(z, scale, opacity, tuple(color.tolist()), focal)
    out = render.rasterize(*inputs, (H, W))
    # On the axis J = (f / z) [I | 0], so Sigma' = ((f s / z)^2 + 0.3) I about (W / 2, H / 2).
    var = (focal * scale / z) ** 2 + 0.3
    ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    r2 = ((xs - W / 2) ** 2 + (ys - H / 2) ** 2).double()
    alpha = (opacity * torch.exp(-0.5 * r2 / var)).clamp(max=0.99)
    alpha = alpha * (alpha >= 1 / 255)
    assert (alpha == 0).any() and (alpha > 0).sum() > 9  # the skip rule cuts the tails here
    torch.testing.assert_close(out.alpha[0, 0], alpha, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.color[0, 0], alpha[..., None] * color.double(), rtol=0,
                               atol=1e-12)
    torch.testing.assert_close(out.depth[0, 0], alpha * z, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.normalized_depth()[0, 0][alpha > 0],
                               torch.full_like(alpha[alpha > 0], z), rtol=0, atol=1e-12)


def test_alpha_is_clamped_at_alpha_max():
    inputs, size = one_gaussian(opacity=1.0, size=(2, 2))  # the mean is a pixel corner
    inputs[6][..., 0, 2] = inputs[6][..., 1, 2] = 0.5  # now it is pixel (0, 0)'s centre
    out = render.rasterize(*inputs, size)
    assert out.alpha[0, 0, 0, 0].item() == pytest.approx(0.99, abs=1e-12)


def test_stop_rule_leaves_out_the_gaussian_that_would_take_t_below_t_min():
    """Eight Gaussians of alpha 0.8 on one pixel: T after k of them is 0.2^k, and
    0.2^5 = 3.2e-4 >= 1e-4 > 0.2^6, so exactly five are composited."""
    n, dtype = 8, torch.float64
    colors = torch.rand(n, 3, dtype=dtype, generator=torch.Generator().manual_seed(0))
    means = torch.zeros(1, n, 3, dtype=dtype)
    means[0, :, 2] = 2.0 + torch.arange(n, dtype=dtype)  # front to back in index order
    K = render.intrinsics(*torch.tensor([10.0, 10.0, 0.5, 0.5], dtype=dtype))[None, None]
    inputs = [means, torch.tensor([1.0, 0, 0, 0], dtype=dtype).repeat(1, n, 1),
              torch.full((1, n, 3), 1e-3, dtype=dtype), torch.full((1, n), 0.8, dtype=dtype),
              ((colors - 0.5) / render.SH_C0).view(1, n, 1, 3), torch.eye(4, dtype=dtype)[None, None],
              K]
    out = render.rasterize(*inputs, (1, 1), torch.ones(1, 3, dtype=dtype))
    weights = 0.8 * 0.2 ** torch.arange(5, dtype=dtype)
    expected = weights @ colors[:5] + 0.2 ** 5  # + T times the white background
    torch.testing.assert_close(out.color[0, 0, 0, 0], expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.alpha[0, 0, 0, 0], 1 - torch.tensor(0.2 ** 5, dtype=dtype),
                               rtol=0, atol=1e-12)


def test_results_do_not_depend_on_tiling_or_chunking():
    inputs, size, bg = random_scene(dtype=torch.float32, H=19, W=23)
    ref, ref_grads = render_and_grads(render.rasterize, inputs, size, bg)
    for config in [RasterConfig(tile_size=1), RasterConfig(tile_size=5, chunk_size=1),
                   RasterConfig(cache_size=0), RasterConfig(tile_size=32)]:
        out, grads = render_and_grads(render.rasterize, inputs, size, bg, config=config)
        for a, b in zip(out, ref):
            assert (a - b).abs().max() <= 1e-5
        assert_grads_close(grads, ref_grads, rtol=1e-4)


# ----------------------------------------------------------------------------- robustness

def base_scene():
    inputs, size, bg = random_scene(B=1, N=8, V=1, H=12, W=16, degree=1, dtype=torch.float32)
    return inputs, size, bg


def render_finite(inputs, size, bg):
    """Render, backpropagate, and check that nothing is inf or NaN."""
    out, grads = render_and_grads(render.rasterize, inputs, size, bg)
    for name, o in zip(["color", "depth", "alpha"], out):
        assert torch.isfinite(o).all(), name
    for name, g in zip(NAMES, grads):
        assert torch.isfinite(g).all(), f"gradient of {name}"
    return out, grads


def without(inputs, i):
    """The scene without Gaussian i."""
    keep = [j for j in range(inputs[0].shape[1]) if j != i]
    return [x[:, keep] if k < 5 else x for k, x in enumerate(inputs)]


@pytest.mark.parametrize("z", [-1.0, 0.0, 0.005, 0.01])
def test_gaussian_behind_or_at_the_camera_contributes_nothing(z):
    inputs, size, bg = base_scene()
    inputs[0][0, 0] = torch.tensor([0.2, -0.1, z])
    inputs[2][0, 0] = 1.0  # large: it would cover the image if it were drawn
    out, grads = render_finite(inputs, size, bg)
    ref, _ = render_and_grads(render.rasterize, without(inputs, 0), size, bg)
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for name, g in zip(NAMES[:5], grads[:5]):
        assert (g[0, 0] == 0).all(), name


def test_gaussian_at_the_camera_centre():
    inputs, size, bg = base_scene()
    inputs[0][0, 0] = 0.0  # the SH direction is undefined here
    render_finite(inputs, size, bg)


@pytest.mark.parametrize("scale", [0.0, 1e3, 1e30])
def test_zero_and_huge_scales(scale):
    inputs, size, bg = base_scene()
    inputs[2][0, 0] = scale
    out, _ = render_finite(inputs, size, bg)
    if scale == 1e3:  # covers the whole image
        assert (out[2] >= inputs[3][0, 0] * 0.99 - 1e-6).all()
    if scale == 1e30:  # its covariance overflows float32: culled
        ref, _ = render_and_grads(render.rasterize, without(inputs, 0), size, bg)
        torch.testing.assert_close(out[0], ref[0], rtol=0, atol=0)


def test_zero_opacity_and_zero_quaternion():
    inputs, size, bg = base_scene()
    inputs[3][0, 0] = 0.0
    inputs[1][0, 1] = 0.0  # an all-zero quaternion reads as the identity
    out, _ = render_finite(inputs, size, bg)
    ref, _ = render_and_grads(render.rasterize, without(inputs, 0), size, bg)
    torch.testing.assert_close(out[0], ref[0], rtol=0, atol=0)


def test_nothing_visible_and_no_gaussians():
    inputs, size, bg = base_scene()
    inputs[0][..., 2] = -1.0
    for scene in [inputs, [x[:, :0] if k < 5 else x for k, x in enumerate(inputs)]]:
        out, _ = render_finite(scene, size, bg)
        torch.testing.assert_close(out[0], bg[:, None, None, None].expand_as(out[0]))
        assert (out[1] == 0).all() and (out[2] == 0).all()


@pytest.mark.parametrize("size", [(1, 1), (3, 50), (17, 5)])
def test_odd_image_sizes(size):
    inputs, _, bg = base_scene()
    render_finite(inputs, size, bg)


@pytest.mark.parametrize("name, bad", [
    ("means", torch.zeros(1, 8, 2)), ("quats", torch.zeros(1, 8, 3)),
    ("scales", torch.zeros(2, 8, 3)), ("opacities", torch.zeros(1, 8, 1)),
    ("sh", torch.zeros(1, 8, 5, 3)), ("w2c", torch.zeros(1, 4, 4)), ("K", torch.zeros(1, 2, 3, 3)),
    ("background", torch.zeros(3)), ("opacities", torch.zeros(1, 8, dtype=torch.float64)),
    ("means", torch.zeros(1, 8, 3, dtype=torch.int64)),
])
def test_bad_inputs_raise_value_error_naming_the_argument(name, bad):
    inputs, size, bg = base_scene()
    args = dict(zip(NAMES, inputs + [bg]))
    if name == "means" and bad.dtype == torch.int64:
        args = {k: v.long() for k, v in args.items()}
    args[name] = bad
    with pytest.raises(ValueError, match=name):
        render.rasterize(*[args[k] for k in NAMES[:7]], size, args["background"])


def test_bad_image_size_and_config_raise():
    inputs, _, bg = base_scene()
    with pytest.raises(ValueError, match="image_size"):
        render.rasterize(*inputs, (0, 4), bg)
    with pytest.raises(ValueError, match="alpha_max"):
        RasterConfig(alpha_max=1.0)
    with pytest.raises(ValueError, match="tile_size"):
        RasterConfig(tile_size=0)
    with pytest.raises(ValueError, match="low_pass"):
        RasterConfig(low_pass=0.0)


# ----------------------------------------------------------------------------- camera helpers

def test_camera_helpers():
    q = torch.randn(50, 4, dtype=torch.float64)
    R = render.quat_to_rotmat(q)
    torch.testing.assert_close(R, rotation_matrices(q))
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=q.dtype).expand_as(R))
    T = torch.eye(4, dtype=q.dtype).repeat(50, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, torch.randn(50, 3, dtype=q.dtype)
    torch.testing.assert_close(render.invert_rigid(T) @ T, torch.eye(4, dtype=q.dtype).expand_as(T))
    fov = torch.tensor([0.3, 1.0, 2.0], dtype=q.dtype)
    torch.testing.assert_close(render.fov_from_focal(render.focal_from_fov(fov, 64), 64), fov)
    K = render.intrinsics(*torch.tensor([10.0, 11.0, 3.0, 4.0]))
    assert K.tolist() == [[10, 0, 3], [0, 11, 4], [0, 0, 1]]
