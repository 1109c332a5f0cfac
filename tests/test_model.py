"""Tests of nas3r.py: the NAS3R model, its configuration switches and its size.

Run: python -m pytest tests/test_model.py -q      (CPU only, about 15-20 s on 2 cores)

Most tests use two micro configurations (one per architecture) at H != W; every check is against
an independent reference or a property: target images cannot reach context outputs, lifting
inverts projection, RoPE depends only on position differences, switches agree with each other
under shared weights, and the full-scale presets match the paper's parameter and GMac counts
(counted on the meta device).
"""
import dataclasses
import functools
import itertools
import math

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

import render
from nas3r import (IDENTITY_FOV, IMAGENET_MEAN, IMAGENET_STD, PRESETS, SH_C0, NAS3R, NAS3RConfig, apply_rope, camera_depth,
                   count_gmacs, count_params, intrinsics_from_fov, lift_depth, relative_c2w,
                   rope_tables, rotation_from_6d, correlation_features, correlation_shifts,
                   correlation_summary, normalise_baseline, box_filter, plane_sweep_cost,
                   sweep_depth, sweep_planes, refine_poses, match_cost, start_directions,
                   planar_grid, GRID_SIZE, downsample_view, judge_terms, JUDGE_PLANES,
                   sgm_scanline, sgm_aggregate, JUDGE_P1, JUDGE_P2, stereo_depth,
                   sweep_partner_depth, STEREO_PLANES, STEREO_MIN_AGREEMENT,
                   JUDGE_WINDOW)

H, W = 32, 48  # H != W on purpose
MICRO = {
    "vggt": NAS3RConfig(
        image_size=(H, W), enc_dim=32, enc_depth=1, enc_heads=2, enc_registers=1,
        enc_layerscale=1.0, dec_dim=32, dec_depth=2, dec_heads=2, n_registers=1, camera_depth=1,
        camera_heads=2, camera_iterations=2, dpt_hooks=(0, 0, 1, 1), dpt_layer_dims=(8, 8, 16, 16),
        dpt_features=8, dpt_hidden=8, sh_degree=1),
    "croco": NAS3RConfig(
        arch="croco", image_size=(H, W), enc_dim=32, enc_depth=1, enc_heads=2, dec_dim=32,
        dec_depth=2, dec_heads=2, n_registers=0, dec_layerscale=None, qk_norm=False,
        dpt_hooks=(0, 1, 2, 2), dpt_layer_dims=(8, 8, 16, 16), dpt_features=8, dpt_hidden=8,
        gs_merge_full_width=True, sh_degree=1),
}
FIELDS = ("c2w", "K", "depth", "means", "quats", "scales", "opacities", "sh")


def make_model(arch="vggt", seed=0, cameras=True, **changes):
    """A micro model; with cameras=True its camera head is perturbed away from the identity init
    (zero last-layer weights would make every pose input-independent and the tests toothless)."""
    torch.manual_seed(seed)
    model = NAS3R(dataclasses.replace(MICRO[arch], **changes))
    if cameras:
        with torch.no_grad():
            for p in model.camera_head.parameters():
                p.add_(0.05 * torch.randn_like(p))
    return model


def images(B=2, V=3, seed=1, h=H, w=W):
    return torch.rand(B, V, 3, h, w, generator=torch.Generator().manual_seed(seed))


def context_outputs(out, n_context):
    """Everything that must not depend on the targets: context cameras, depth and Gaussians."""
    return {"c2w": out.c2w[:, :n_context], "K": out.K[:, :n_context], "depth": out.depth,
            "means": out.means, "quats": out.quats, "scales": out.scales,
            "opacities": out.opacities, "sh": out.sh}


def project(points, c2w, K):
    """Reference pinhole projection of world points (B, V, ..., 3) into cameras (B, V): pixels
    (B, V, ..., 2) and z-depth, through render.invert_rigid and K, no shared code with lifting."""
    w2c = render.invert_rigid(c2w)
    shape = points.shape
    X = points.reshape(shape[0], shape[1], -1, 3)  # (B, V, P, 3)
    cam = X @ w2c[..., :3, :3].transpose(-1, -2) + w2c[:, :, None, :3, 3]
    pix = cam @ K.transpose(-1, -2)
    uv = pix[..., :2] / pix[..., 2:]
    return uv.reshape(*shape[:-1], 2), cam[..., 2].reshape(shape[:-1])


def pixel_centres(h, w, dtype=torch.float64):
    v, u = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    return torch.stack([u, v], dim=-1) + 0.5  # (h, w, 2)


# ----------------------------------------------------------------------------- no leakage

@pytest.mark.parametrize("arch", ["vggt", "croco"])
@pytest.mark.parametrize("n_context", [1, 2])
@pytest.mark.parametrize("radius,symmetric,sweep,refine", [
    (0, False, 0, 0), (4, False, 0, 0), (4, True, 0, 0), (0, False, 6, 0), (4, True, 6, 0),
    (0, False, 0, 3), (4, True, 6, 3), (0, False, 0, (3, 4))])
def test_context_outputs_ignore_target_images(arch, n_context, radius, symmetric, sweep, refine):
    # radius 4: the correlation tokens read view 0 too; symmetric: and view 0 reads view 1;
    # sweep: the plane sweep reads the context views with their predicted cameras; refine: the
    # cameras' bundle adjustment, where the targets are adjusted too ((steps, grid): with the
    # grid's starts, where every view scores its motions)
    refine, grid = refine if isinstance(refine, tuple) else (refine, 0)
    model = make_model(arch, correlation_radius=radius, correlation_symmetric=symmetric,
                       depth_sweep=sweep, pose_refine_steps=refine, pose_refine_grid=grid,
                       context_baseline=0.5 if refine and n_context > 1 else 0.0).eval()
    x = images(V=4)
    y = x.clone()
    y[:, n_context:] = torch.rand_like(y[:, n_context:])  # new target images
    with torch.no_grad():
        a, b = model(x, n_context), model(y, n_context)
        alone = model.reconstruct(x[:, :n_context])  # no targets at all
    for name, value in context_outputs(a, n_context).items():
        assert (value - context_outputs(b, n_context)[name]).abs().max() <= 1e-6, name
        # rtol: the sweep's sharp soft-argmax (cost / 0.02) amplifies float32 rounding of the
        # differently batched pass up to ~1e-5 relative on depths of up to 20. The refinement's
        # normalised gradient steps amplify it to ~1e-4 in the cameras, and the sweep then to ~1%
        # in depth: with refine only the cameras are compared (the target check above is exact)
        if refine and name != "c2w":
            continue
        tol = dict(atol=1e-3, rtol=1e-3) if refine else dict(atol=1e-5, rtol=1e-4)
        assert torch.allclose(value, context_outputs(alone, n_context)[name], **tol), name
    # the test has teeth: the target cameras do follow the target images
    assert (a.c2w[:, n_context:] - b.c2w[:, n_context:]).abs().max() > 1e-4


@pytest.mark.parametrize("arch", ["vggt", "croco"])
def test_unmasked_attention_leaks_targets_into_context(arch):
    model = make_model(arch, mask_attention=False)
    x = images(V=3)
    y = x.clone()
    y[:, 2:] = torch.rand_like(y[:, 2:])
    with torch.no_grad():
        a, b = model(x, 2), model(y, 2)
    assert (a.depth - b.depth).abs().max() > 1e-4
    assert (a.c2w[:, 1] - b.c2w[:, 1]).abs().max() > 1e-5


def test_translation_scale_scales_only_the_translations():
    """translation_scale k: the same weights give k times the relative translations, the same
    rotations and intrinsics, and depth unchanged."""
    x = images(V=3)
    with torch.no_grad():
        a = make_model()(x, 2)
        b = make_model(translation_scale=2.5)(x, 2)
    assert torch.allclose(b.c2w[..., :3, 3], 2.5 * a.c2w[..., :3, 3], atol=1e-6)
    assert a.c2w[:, 1:, :3, 3].abs().max() > 1e-3  # the test has teeth: translations are not 0
    assert torch.allclose(b.c2w[..., :3, :3], a.c2w[..., :3, :3]) and torch.equal(b.K, a.K)
    assert torch.equal(b.depth, a.depth)


@pytest.mark.parametrize("n_context", [2, 3])
def test_context_baseline_fixes_the_scale_from_the_context_views(n_context):
    """context_baseline b: the same weights give each scene's camera centres times one factor,
    so that the context views' mean distance from view 0 is b (up to eps), with the same
    rotations, intrinsics and depth; and the targets still cannot reach the context outputs."""
    x = images(V=4)
    y = x.clone()
    y[:, n_context:] = torch.rand_like(y[:, n_context:])
    with torch.no_grad():
        a = make_model()(x, n_context)
        b, b2 = (make_model(context_baseline=0.7)(z, n_context) for z in (x, y))
    ca, cb = a.c2w[..., :3, 3], b.c2w[..., :3, 3]  # (B, V, 3)
    m = ca[:, 1:n_context].norm(dim=-1).mean(1)  # (B,)
    assert m.min() > 0.05  # the test has teeth: the unnormalised baseline is not already 0.7
    expected = 0.7 / (m.square() + 0.01 ** 2).sqrt()  # eps = 0.01, normalise_baseline's default
    assert torch.allclose(cb, ca * expected[:, None, None], atol=1e-5)
    assert torch.allclose(cb[:, 1:n_context].norm(dim=-1).mean(1), torch.full_like(m, 0.7),
                          atol=1e-2)
    assert torch.allclose(b.c2w[..., :3, :3], a.c2w[..., :3, :3]) and torch.equal(b.K, a.K)
    assert torch.equal(b.depth, a.depth)
    for name, value in context_outputs(b, n_context).items():
        assert (value - context_outputs(b2, n_context)[name]).abs().max() <= 1e-6, name
    with pytest.raises(ValueError, match="n_context >= 2"):
        normalise_baseline(b.c2w, 1, 0.7)


def test_correlation_peaks_at_the_shift_between_the_views():
    """A view that is view 0 shifted by d (its pixel x shows view 0's x + d) correlates best
    at d, away from the borders; view 0 with itself at 0. Each patch sees its own shift."""
    g = torch.Generator().manual_seed(0)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 80, 80, generator=g), 3, 1)
    # base (1, 3, 78, 78): smoothed noise, so the correlation has one clear peak
    shifts = correlation_shifts(4)  # step 1: every integer shift in [-4, 4]
    view0 = base[..., 7:7 + 64, 7:7 + 64]
    for dy, dx in [(2, -3), (-4, 1), (0, 0)]:
        view1 = base[..., 7 + dy:7 + dy + 64, 7 + dx:7 + dx + 64]
        cost = correlation_features(torch.stack([view0, view1], 1), 4, 8)  # (1, 2, 64, S)
        grid = cost[0, 1].view(8, 8, -1)[2:6, 2:6]  # patches well inside the image
        assert all(shifts[k] == (dy, dx) for k in grid.argmax(-1).flatten().tolist())
        assert shifts[cost[0, 0].mean(0).argmax()] == (0, 0)
        # view 0 against view 1 instead (correlation_symmetric): the opposite shift
        swapped = correlation_features(torch.stack([view0, view1], 1), 4, 8, view0_partner=1)
        grid = swapped[0, 0].view(8, 8, -1)[2:6, 2:6]
        assert all(shifts[k] == (-dy, -dx) for k in grid.argmax(-1).flatten().tolist())
        assert torch.equal(swapped[:, 1], cost[:, 1])  # the other views still read view 0
        # what the camera head reads: each quarter's soft-argmax shift, here d / radius
        expected = correlation_summary(cost, (8, 8), 4)[0, 1, -8:].view(4, 2) * 4  # (4, 2)
        assert torch.allclose(expected, torch.tensor([dy, dx]).float().expand(4, 2), atol=0.1)
    assert len(correlation_shifts(8)) == 81 and correlation_shifts(8)[0] == (-8, -8)


@pytest.mark.parametrize("arch", ["vggt", "croco"])
def test_cost_volume_reaches_the_patch_tokens_and_the_camera_head(arch):
    """With correlation_radius, zeroing either of its two input layers changes the output it
    feeds: the cameras through the camera head's summary, depth through the patch tokens."""
    x = images(V=3)
    model = make_model(arch, correlation_radius=4)
    with torch.no_grad():
        ref = model(x, 2)
        for layer in model.correlation_camera.modules():
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
                layer.bias.zero_()
        no_camera = model(x, 2)
        model.correlation_embed.weight.zero_()
        model.correlation_embed.bias.zero_()
        no_tokens = model(x, 2)
    assert (ref.c2w[:, 1:] - no_camera.c2w[:, 1:]).abs().max() > 1e-4
    assert torch.equal(ref.depth, no_camera.depth)  # the camera summary reaches only cameras
    assert (no_camera.depth - no_tokens.depth).abs().max() > 1e-6
    # correlation_symmetric is wired: the same weights, view 0 now compared with view 1, change
    # view 0's depth; with one context view there is no view 1 to read, and nothing changes
    symmetric = make_model(arch, correlation_radius=4, correlation_symmetric=True)
    with torch.no_grad():
        plain, sym = make_model(arch, correlation_radius=4)(x, 2), symmetric(x, 2)
        alone = make_model(arch, correlation_radius=4).reconstruct(x[:, :1])
    assert (plain.depth[:, 0] - sym.depth[:, 0]).abs().max() > 1e-6
    assert torch.equal(alone.depth, symmetric.reconstruct(x[:, :1]).depth)


def shifted_pair(h, w, s, seed=0):
    """Two views of a fronto-parallel texture: view 1 is view 0 moved s pixels to the left, what a
    camera stepped sideways by b sees of a plane at depth f b / s. (1, 2, 3, h, w)."""
    g = torch.Generator().manual_seed(seed)
    tex = torch.nn.functional.avg_pool2d(torch.rand(1, 3, h, w + s + 8, generator=g), 3, 1, 1)
    return torch.stack([tex[..., :w], tex[..., s:s + w]], 1)


def test_plane_sweep_peaks_at_the_depth_of_the_shift():
    """A sideways step b = 1 and a shift of s = 4 px at focal 32: the plane at f b / s = 8 wins at
    every pixel away from the borders, in both views (view 0 reads view 1 and view 1 view 0),
    and the soft-argmax depth is close to it; a single context view has no partner, cost 0."""
    f, h, w, s = 32.0, 24, 32, 4
    pair = shifted_pair(h, w, s)
    K = render.intrinsics(*torch.tensor([f, f, w / 2, h / 2])).expand(1, 2, 3, 3)
    c2w = torch.eye(4).repeat(1, 2, 1, 1)
    c2w[0, 1, 0, 3] = 1.0  # view 1's centre at x = 1
    planes = torch.tensor([2.0, 4.0, 8.0, 16.0, 32.0])
    cost = plane_sweep_cost(pair, K, c2w, planes)  # (1, 2, 5, h, w)
    inner = cost[0, :, :, 4:-4, 8:-8]  # away from the borders (and the shifted-out columns)
    assert (inner.argmax(1) == 2).all()
    depth = sweep_depth(cost, torch.zeros_like(cost), planes)[0, :, 4:-4, 8:-8]
    assert (depth - 8).abs().median() < 0.5
    assert torch.equal(plane_sweep_cost(pair[:, :1], K[:, :1], c2w[:, :1], planes),
                       torch.zeros(1, 1, 5, h, w))
    # the planes: uniform in inverse depth from near to far
    p = sweep_planes(0.5, 10.0, 5, cost)
    assert torch.allclose(p[[0, -1]], torch.tensor([0.5, 10.0])) and \
        torch.allclose((1 / p).diff(), (1 / p).diff()[:1].expand(4))


def test_box_filter_matches_cropped_average_pooling():
    x = torch.randn(3, 2, 9, 13, dtype=torch.float64)
    ref = torch.nn.functional.avg_pool2d(x.flatten(0, 1)[:, None], 5, 1, 2,
                                         count_include_pad=False).view(x.shape)
    assert torch.allclose(box_filter(x, 5), ref, atol=1e-12)


def test_plane_sweep_gradients_reach_the_cameras():
    """The cost is differentiable in c2w and K (finite differences, float64): matching in the
    sweep pulls on the predicted cameras."""
    pair = shifted_pair(8, 10, 2).double()
    K = render.intrinsics(*torch.tensor([9.0, 9.0, 5.1, 3.9], dtype=torch.float64))
    K = K.expand(1, 2, 3, 3).clone()
    c2w = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    c2w[0, 1, :3, :3] = render.quat_to_rotmat(torch.tensor([1.0, 0.02, -0.03, 0.01],
                                                           dtype=torch.float64))
    c2w[0, 1, :3, 3] = torch.tensor([0.37, 0.05, 0.02], dtype=torch.float64)
    planes = torch.tensor([1.3, 2.9, 6.1], dtype=torch.float64)
    f = lambda c, k: plane_sweep_cost(pair, k, c, planes)
    assert torch.autograd.gradcheck(f, (c2w.requires_grad_(), K.requires_grad_()), atol=1e-6)


@pytest.mark.parametrize("arch", ["vggt", "croco"])
def test_depth_sweep_is_the_soft_argmax_of_the_cost_at_init(arch):
    """With depth_sweep the depth head starts at zero logits, so the model's depth is exactly the
    soft-argmax of the plane-sweep cost under its own predicted context cameras (recomputed here
    from the outputs), inside [near, far]; the head's logits then move it."""
    model = make_model(arch, depth_sweep=8, near=1.0, far=20.0)
    x = images(V=3)
    with torch.no_grad():
        out = model(x, 2)
        normed = (x[:, :2] - model.mean) / model.std
        planes = sweep_planes(1.0, 20.0, 8, x)
        cost = plane_sweep_cost(normed, out.K[:, :2], out.c2w[:, :2], planes)
        assert cost.abs().max() > 0.1  # the cameras differ: not a uniform cost
        assert torch.allclose(out.depth, sweep_depth(cost, torch.zeros_like(cost), planes),
                              atol=1e-5)
        assert out.depth.min() >= 1.0 and out.depth.max() <= 20.0
        for p in model.depth_head.parameters():
            p.add_(0.1 * torch.randn_like(p))
        assert (model(x, 2).depth - out.depth).abs().max() > 1e-3


def room_pair(seed=0, gap=10, size=64):
    """A procedural room's two views normalised as the model sees them, their K, and the true
    c2w relative to view 0 with the baseline scaled to 0.5."""
    import data
    scene = data.ProceduralDataset("val", kind="room", image_size=(size, size)).scene(seed,
                                                                                    [0, gap])
    mean, std = (torch.tensor(x).view(3, 1, 1) for x in (IMAGENET_MEAN, IMAGENET_STD))
    normed = ((scene.images - mean) / std)[None]  # (1, 2, 3, size, size)
    c2w = (torch.linalg.inv(scene.c2w[:1]) @ scene.c2w)[None]
    c2w[..., :3, 3] *= 0.5 / c2w[0, 1, :3, 3].norm()
    c2w[:, 0] = torch.eye(4)  # exactly, as the model's
    return normed, scene.K[None], c2w


def turned(c2w, yaw_deg, direction_deg):
    """View 1 of c2w turned by yaw_deg about its y axis and its centre turned direction_deg
    about the world y axis (view 0's)."""
    q = lambda deg: render.quat_to_rotmat(torch.tensor(
        [math.cos(math.radians(deg) / 2), 0.0, math.sin(math.radians(deg) / 2), 0.0]))
    out = c2w.clone()
    out[:, 1, :3, :3] = out[:, 1, :3, :3] @ q(yaw_deg)
    out[:, 1, :3, 3] = out[:, 1, :3, 3] @ q(direction_deg).T
    return out


def pose_error_deg(a, b):
    """Rotation angle between view 1's rotations and angle between its centres (degrees)."""
    R = a[:, 1, :3, :3].transpose(-1, -2) @ b[:, 1, :3, :3]
    rot = torch.rad2deg(torch.acos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    cos = torch.nn.functional.cosine_similarity(a[:, 1, :3, 3], b[:, 1, :3, 3], dim=-1)
    return rot, torch.rad2deg(torch.acos(cos.clamp(-1, 1)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pose_refinement_moves_a_perturbed_pose_towards_the_truth(seed):
    """Bundle adjustment of a procedural room pair from the truth perturbed by 3 deg of yaw and
    15 deg of translation direction: both errors shrink, the match terms fall, the baseline stays
    0.5 and view 0 stays I."""
    normed, K, truth = room_pair(seed)
    start = turned(truth, 3.0, 15.0)
    refined, first, last = refine_poses(normed, K, start, 2, 0.5, 10.0, 10, baseline=0.5)
    rot0, trans0 = pose_error_deg(start, truth)
    rot1, trans1 = pose_error_deg(refined, truth)
    assert rot1 < rot0 - 0.5 and trans1 < trans0 - 3, (rot1, trans1)
    assert last.sum() < first.sum()
    assert torch.allclose(refined[:, 1, :3, 3].norm(dim=-1), torch.tensor(0.5), atol=1e-4)
    assert torch.equal(refined[:, 0], torch.eye(4)[None])


def overlapping_views(V):
    """Two scenes of V random 32 x 32 images, K (2, V, 3, 3) with focal 30, and c2w (2, V, 4, 4)
    relative to view 0: identity rotations (so the views overlap) and short random translations."""
    x = images(B=2, V=V, h=32, w=32)
    K = render.intrinsics(*torch.tensor([30.0, 30.0, 16.0, 16.0])).expand(2, V, 3, 3)
    c2w = random_cameras(2, V, seed=3, dtype=torch.float32)[0]
    c2w[:, 0] = torch.eye(4)
    c2w[..., :3, :3] = torch.eye(3)
    c2w[..., :3, 3] *= 0.2
    return x, K, c2w


def test_pose_refinement_never_matches_worse_and_adjusts_groups_apart():
    """On random images each group (the context views; each target) keeps an iterate at least
    as good as its start; and the context result does not change when the targets do."""
    x, K, c2w = overlapping_views(V=4)
    refined, first, last = refine_poses(x, K, c2w, 2, 0.5, 10.0, 6)
    assert (last[:, :2].sum(1) <= first[:, :2].sum(1) + 1e-6).all()
    assert (last[:, 2:] <= first[:, 2:] + 1e-6).all()
    y = x.clone()
    y[:, 2:] = torch.rand_like(y[:, 2:])
    other = refine_poses(y, K, c2w, 2, 0.5, 10.0, 6)[0]
    assert torch.equal(other[:, :2], refined[:, :2])
    assert (other[:, 2:] - refined[:, 2:]).abs().max() > 0


def test_start_directions_are_the_cube_grid():
    """6: the axes; 14: and the 8 diagonals; 26: every non-zero point of {-1, 0, 1}^3; unit,
    distinct and closed under d -> -d; other counts refused."""
    for n, ones in ((6, {1}), (14, {1, 3}), (26, {1, 2, 3})):
        d = start_directions(n, torch.zeros(()))
        assert d.shape == (n, 3) and torch.allclose(d.norm(dim=-1), torch.ones(n))
        assert len({tuple(x) for x in d.tolist()}) == n
        assert {int(k) for k in (d != 0).sum(-1)} == ones
        assert torch.cdist(-d, d).min(1).values.max() < 1e-6  # -d is in the set
    assert start_directions(0, torch.zeros(())).shape == (0, 3)
    with pytest.raises(ValueError, match="pose_refine_starts"):
        start_directions(8, torch.zeros(()))


def test_planar_grid_is_every_yaw_with_every_heading():
    """planar_grid: candidate (i, j) of view v is [R_v R_y(yaw_i) | dist_v (sin h_j, 0, cos h_j)],
    built here from quaternions: 17 yaws every 3 deg in [-24, 24] deg, 24 headings every 15 deg."""
    c2w = random_cameras(2, 3, seed=5, dtype=torch.float64)[0]
    dist = torch.rand(2, 2, 1, dtype=torch.float64) + 0.5
    grid = planar_grid(c2w, dist)
    assert grid.shape == (2, GRID_SIZE, 2, 4, 4) and GRID_SIZE == 17 * 24
    for i, yaw in ((0, -24.0), (5, -9.0), (8, 0.0), (16, 24.0)):
        for j, heading in ((0, 0.0), (7, 105.0), (23, 345.0)):
            a, h = math.radians(yaw), math.radians(heading)
            R_y = render.quat_to_rotmat(torch.tensor([math.cos(a / 2), 0, math.sin(a / 2), 0],
                                                     dtype=torch.float64))
            for b in range(2):
                for v in range(2):
                    expected = torch.eye(4, dtype=torch.float64)
                    expected[:3, :3] = c2w[b, v + 1, :3, :3] @ R_y
                    expected[:3, 3] = dist[b, v] * torch.tensor([math.sin(h), 0, math.cos(h)],
                                                                dtype=torch.float64)
                    assert torch.allclose(grid[b, 24 * i + j, v], expected, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 4])
def test_pose_refinement_restarts_recover_a_wrong_translation_direction(seed):
    """From the truth with the translation turned by 120 deg, plain refinement stays in the wrong
    basin (> 60 deg off); restarted from the 6 axis directions it finds the truth's (< 15 deg,
    rotation < 3 deg) and matches better."""
    normed, K, truth = room_pair(seed)
    start = turned(truth, 0.0, 120.0)
    plain = refine_poses(normed, K, start, 2, 0.5, 10.0, 10, baseline=0.5)
    restarted = refine_poses(normed, K, start, 2, 0.5, 10.0, 10, baseline=0.5, starts=6,
                             survivors=2)
    assert pose_error_deg(plain[0], truth)[1] > 60
    rot, trans = pose_error_deg(restarted[0], truth)
    assert rot < 3 and trans < 15, (rot, trans)
    assert restarted[2].sum() < plain[2].sum()
    assert torch.allclose(restarted[0][:, 1, :3, 3].norm(dim=-1), torch.tensor(0.5), atol=1e-4)


def test_pose_refinement_restarts_equal_the_best_of_separate_runs():
    """With every start surviving, refine_poses(starts=6) is, group by group, the best of 7
    plain runs: from the head's cameras and from each with every translation turned to one axis
    (length kept); with 2 survivors each group's result is one of those 7 runs' results."""
    x, K, c2w = overlapping_views(V=4)
    starts = [c2w]
    for d in torch.eye(3).repeat_interleave(2, 0) * torch.tensor([1.0, -1.0]).repeat(3)[:, None]:
        s = c2w.clone()
        s[:, 1:, :3, 3] = s[:, 1:, :3, 3].norm(dim=-1, keepdim=True) * d
        starts.append(s)
    runs = [refine_poses(x, K, s, 2, 0.5, 10.0, 6, baseline=0.5) for s in starts]
    c2ws = torch.stack([r[0] for r in runs], 1)  # (B, 7, V, 4, 4)
    terms = torch.stack([r[2] for r in runs], 1)  # (B, 7, V)
    group = torch.cat([terms[:, :, :2].sum(2, keepdim=True).expand(-1, -1, 2), terms[:, :, 2:]], 2)
    j = group.argmin(1)  # (B, V)
    expected = torch.stack([c2ws[b, j[b, v], v] for b in range(2) for v in range(4)]).view(
        2, 4, 4, 4)
    every = refine_poses(x, K, c2w, 2, 0.5, 10.0, 6, baseline=0.5, starts=6, survivors=7)
    assert torch.allclose(every[0], expected, atol=1e-4)
    assert torch.equal(every[1], runs[0][1])  # the start's terms are the head's cameras'
    assert (j > 0).any()  # some group is better off from another start: the check has teeth
    two = refine_poses(x, K, c2w, 2, 0.5, 10.0, 6, baseline=0.5, starts=6, survivors=2)[0]
    gap = (two[:, None] - c2ws).abs().flatten(3).amax(-1).amin(1)  # (B, V) to the nearest run
    assert gap.max() < 1e-4


@pytest.mark.parametrize("judge", [False, True])
def test_pose_refinement_grid_starts_are_the_best_planar_motions(judge):
    """With no descent (steps 0), refine_poses(grid=k) returns, group by group, the better (at
    1/2 resolution, or by judge_terms with judge=True) of the head's cameras and the k
    planar_grid motions whose match is best at 1/4 resolution: checked against a loop over all
    408 motions with plane_sweep_cost."""
    x, K, c2w = overlapping_views(V=3)
    planes = sweep_planes(0.5, 10.0, 16, x)
    dist = c2w[:, 1:, :3, 3].norm(dim=-1, keepdim=True)
    motions = planar_grid(c2w, dist)  # (B, G, 2, 4, 4)

    def terms(c, f, b=slice(None)):  # c (b, V, 4, 4) of scenes b -> match terms (b, V) at 1/f
        small, K_f = downsample_view(x[b], K[b], f)
        return match_cost(plane_sweep_cost(small, K_f, c, planes))

    def with_views(views, b=slice(None)):  # views (b, 2, 4, 4): views 1, 2 -> (b, V, 4, 4)
        return torch.cat([c2w[b, :1], views], 1)

    score = torch.stack([terms(with_views(motions[:, g]), 4) for g in range(GRID_SIZE)], 1)
    score[..., 1] += score[..., 0]  # view 1 answers for the context group's term of view 0
    for k in (1, 3):
        order = score[..., 1:].argsort(1)[:, :k]  # (B, k, 2): each view's k best motions
        expected = c2w.clone()
        for b in range(2):
            one = slice(b, b + 1)
            for v in (1, 2):
                candidates = [c2w[one]] + [with_views(motions[one, g], one) for g in
                                           order[b, :, v - 1].tolist()]
                judged = (lambda c: judge_terms(x[one], K[one], c, 0.5, 10.0)) if judge else (
                    lambda c: terms(c, 2, one))
                cost = torch.stack([judged(c)[0] for c in candidates])  # (1 + k, V)
                group = cost[:, :2].sum(1) if v == 1 else cost[:, v]
                expected[b, v] = candidates[int(group.argmin())][0, v]
        got = refine_poses(x, K, c2w, 2, 0.5, 10.0, 0, grid=k, survivors=1 + k, judge=judge)[0]
        assert torch.allclose(got, expected, atol=1e-5), k
        if judge and k == 3:  # here the judge picks otherwise than the 1/2-resolution score
            unjudged = refine_poses(x, K, c2w, 2, 0.5, 10.0, 0, grid=k, survivors=1 + k)[0]
            assert (got - unjudged).abs().max() > 0.1
        assert (got[:, 1:] - c2w[:, 1:]).abs().max() > 0.1  # a grid motion won: teeth
    with pytest.raises(ValueError, match="pose_refine_grid"):
        refine_poses(x, K, c2w, 2, 0.5, 10.0, 0, grid=GRID_SIZE + 1)


def test_sgm_scanline_is_the_least_energy_labelling_of_the_scanline():
    """sgm_scanline against brute force: at every pixel x and plane d, L(x, d) is, up to a
    constant per pixel, the least energy of all plane labellings of pixels 0..x that end at d
    (the costs plus p1 per step of one plane, p2 per larger jump), enumerated here."""
    g = torch.Generator().manual_seed(3)
    cost = torch.rand(2, 4, 3, 5, generator=g, dtype=torch.float64)  # (N, D, H, W)
    p1, p2 = 0.1, 0.35
    got = sgm_scanline(cost, p1, p2)
    penalty = lambda a, b: 0.0 if a == b else (p1 if abs(a - b) == 1 else p2)
    D, W = cost.shape[1], cost.shape[-1]
    for n, h in itertools.product(range(2), range(3)):
        for x in range(W):
            least = torch.full((D,), float("inf"), dtype=torch.float64)
            for labels in itertools.product(range(D), repeat=x + 1):
                energy = sum(cost[n, l, h, i] for i, l in enumerate(labels)) + sum(
                    penalty(a, b) for a, b in zip(labels, labels[1:]))
                least[labels[-1]] = min(least[labels[-1]], energy)
            L = got[n, :, h, x]
            assert torch.allclose(L - L.min(), least - least.min(), atol=1e-12), (n, h, x)
    assert not torch.allclose(got, cost)  # the penalties matter here: teeth


def test_sgm_aggregate_is_symmetric_and_free_without_penalties():
    """sgm_aggregate averages the 4 scanline directions, so it commutes with flipping and
    transposing the image; with p1 = p2 = 0 each scanline adds nothing to the cost."""
    g = torch.Generator().manual_seed(4)
    cost = torch.rand(2, 6, 7, 7, generator=g, dtype=torch.float64)  # (N, D, H, W)
    agg = lambda c: sgm_aggregate(c, 0.05, 0.4)
    assert torch.allclose(agg(cost.flip(-1)), agg(cost).flip(-1), atol=1e-12)
    assert torch.allclose(agg(cost.flip(-2)), agg(cost).flip(-2), atol=1e-12)
    assert torch.allclose(agg(cost.transpose(-1, -2)), agg(cost).transpose(-1, -2), atol=1e-12)
    assert torch.allclose(sgm_aggregate(cost, 0.0, 0.0), cost, atol=1e-12)
    assert not torch.allclose(agg(cost), cost, atol=1e-3)  # with penalties it does: teeth


def test_judge_terms_is_the_aggregated_colour_sweep():
    """judge_terms: for a grey image (three equal channels) it is the grey plane sweep's
    matching cost 1 - cost with JUDGE_PLANES planes and a JUDGE_WINDOW box, aggregated by
    sgm_aggregate, each pixel at its least plane, averaged; for a colour image the cost is the
    mean of the three channels' sweeps (each channel a grey image of its own); and it prefers
    the true cameras of a room pair to the same with the translation turned by 60 deg."""
    x, K, c2w = overlapping_views(V=3)
    planes = sweep_planes(0.5, 10.0, JUDGE_PLANES, x)
    sweep = lambda im: plane_sweep_cost(im, K, c2w, planes, JUDGE_WINDOW)  # (B, V, D, H, W)
    score = lambda cost: sgm_aggregate(1 - cost.flatten(0, 1), JUDGE_P1, JUDGE_P2).amin(1).mean(
        (-2, -1)).view(cost.shape[:2])
    grey = x[:, :, :1].expand(-1, -1, 3, -1, -1)
    assert torch.allclose(judge_terms(grey, K, c2w, 0.5, 10.0), score(sweep(grey)), atol=1e-5)
    per_channel = [sweep(x[:, :, i : i + 1].expand(-1, -1, 3, -1, -1)) for i in range(3)]
    colour = judge_terms(x, K, c2w, 0.5, 10.0)
    assert torch.allclose(colour, score(sum(per_channel) / 3), atol=1e-5)
    assert not torch.allclose(colour, score(sweep(x)), atol=1e-3)  # not the grey sweep
    plain = 1 - (sum(per_channel) / 3).amax(2).mean((-2, -1))  # each pixel at its best plane
    assert (colour - plain).abs().min() > 1e-3  # the aggregation costs something: teeth
    normed, K, truth = room_pair(0)
    wrong = judge_terms(normed, K, turned(truth, 0.0, 60.0), 0.5, 10.0)
    assert judge_terms(normed, K, truth, 0.5, 10.0).sum() < wrong.sum()


def test_sweep_partner_depth_of_a_plane_seen_by_a_sideways_step():
    """sweep_partner_depth against geometry worked by hand: a fronto-parallel plane at depth 2
    seen by view 0 and by view 1 moved 0.4 along x (focal 30): each pixel of view 0 lands
    30 * 0.4 / 2 = 6 px to its left in view 1 at the same depth 2 (column x on the centre of
    column x - 6, inside from column 6 on), and view 1's pixels 6 px to the right (inside up to
    column 25). The partner's depth is read at the pixel landed on: a column ramp given as view
    1's map comes back shifted by 6 columns."""
    K = render.intrinsics(*torch.tensor([30.0, 30.0, 16.0, 16.0])).expand(1, 2, 3, 3)
    c2w = torch.eye(4).repeat(1, 2, 1, 1)
    c2w[0, 1, 0, 3] = 0.4
    depth = torch.full((1, 2, 32, 32), 2.0)
    inverse, _, inside = sweep_partner_depth(depth, K, c2w)
    assert torch.allclose(inverse, torch.full_like(inverse, 0.5), atol=1e-6)
    columns = torch.arange(32)
    assert torch.equal(inside[0, 0], (columns >= 6).expand(32, 32))
    assert torch.equal(inside[0, 1], (columns <= 25).expand(32, 32))
    ramp = depth.clone()
    ramp[:, 1] = 2.0 + columns / 100  # (32,) per row: view 1's map, read by view 0's pixels
    _, partner, _ = sweep_partner_depth(ramp, K, c2w)  # view 0 still lifted at depth 2
    assert torch.allclose(partner[0, 0, :, 6:], ramp[0, 1, :, :-6])
    far = depth.clone()
    far[:, 1] = 4.0  # view 1 says the plane is twice as far: its partner sees inverse 1 / 4
    inverse, _, _ = sweep_partner_depth(far, K, c2w)
    assert torch.allclose(inverse[:, 1], torch.full_like(inverse[:, 1], 0.25), atol=1e-6)


def room_depth_pair(seed=0, gap=10):
    """room_pair's views, K and true c2w (baseline 0.5) with the true depth rescaled alike."""
    import data
    scene = data.ProceduralDataset("val", kind="room", image_size=(64, 64)).scene(seed, [0, gap])
    normed, K, c2w = room_pair(seed, gap)
    scale = 0.5 / (scene.c2w[1, :3, 3] - scene.c2w[0, :3, 3]).norm()
    return normed, K, c2w, (scene.depth * scale)[None]  # depth (1, 2, 64, 64)


def test_stereo_depth_finds_the_room_with_right_cameras_and_keeps_the_head_with_wrong_ones():
    """stereo_depth on a procedural room pair: with the true cameras most pixels pass the
    left-right check and the fused depth is nearer the truth than the constant head depth it
    starts from (median-scaled abs-rel), the passing pixels at their stereo depth; with view 1
    turned by 60 deg the views disagree and the head's depth comes back unchanged, as it does
    whenever the gate asks for more agreement than there is."""
    import eval as ev
    normed, K, c2w, truth = room_depth_pair(0)
    head = torch.full_like(truth, 3.0)
    fused = stereo_depth(normed, K, c2w, head, 0.5, 10.0)
    constant_error = ev.depth_metrics(head, truth)[0].mean()
    assert ev.depth_metrics(fused, truth)[0].mean() < 0.8 * constant_error
    planes = sweep_planes(0.5, 10.0, STEREO_PLANES, normed)
    on_plane = (fused[..., None] - planes).abs().amin(-1) < 1e-5  # (1, 2, H, W)
    assert on_plane.float().mean() > STEREO_MIN_AGREEMENT  # the passing pixels: stereo depths
    rest = fused[~on_plane] / head[~on_plane]
    assert torch.allclose(rest, rest[:1].expand_as(rest))  # the others: the head's, rescaled
    wrong = turned(c2w, 0.0, 60.0)
    assert torch.equal(stereo_depth(normed, K, wrong, head, 0.5, 10.0), head)
    assert torch.equal(stereo_depth(normed, K, c2w, head, 0.5, 10.0, min_agreement=1.0), head)


def test_depth_stereo_replaces_the_depth_and_lifts_the_gaussians_in_eval_mode_only(monkeypatch):
    """NAS3R(depth_stereo=True): in eval mode out.depth is stereo_depth of the same model's head
    depth with its cameras (here with the gate open, min_agreement 0, since a random micro model's
    views hardly agree) and the Gaussian centres are lifted from it; in training mode the model
    is the same as without it."""
    import nas3r
    monkeypatch.setattr(nas3r, "stereo_depth", functools.partial(stereo_depth, min_agreement=0.0))
    x = images(V=3)
    plain, stereo = (make_model(depth_stereo=flag).eval() for flag in (False, True))
    with torch.no_grad():
        out, got = plain(x, 2), stereo(x, 2)
        expected = stereo_depth(plain.normalise(x[:, :2]), out.K[:, :2], out.c2w[:, :2],
                                out.depth, plain.config.near, plain.config.far,
                                min_agreement=0.0)
    assert torch.equal(got.depth, expected)
    assert (expected - out.depth).abs().max() > 1e-3  # the stereo changed the depth: teeth
    means = lift_depth(expected, out.K[:, :2], out.c2w[:, :2]).flatten(1, 3)  # (B, N, 3)
    assert torch.allclose(got.means, means, atol=1e-5)
    assert torch.equal(got.c2w, out.c2w)
    plain.train(), stereo.train()
    assert torch.equal(stereo(x, 2).depth, plain(x, 2).depth)


def test_pose_refinement_grid_finds_a_pose_the_descent_misses():
    """The camera head's failure on new rooms: identity rotation and a translation direction
    40 deg off. On this room pair plain refinement and the 6 restarts stay > 25 deg off in
    translation; with the 8 best grid motions as starts it lands within 5 deg and 10 deg."""
    normed, K, truth = room_pair(3)
    start = truth.clone()
    start[:, 1, :3, :3] = torch.eye(3)
    start = turned(start, 0.0, 40.0)
    plain = refine_poses(normed, K, start, 2, 0.5, 10.0, 10, baseline=0.5)
    restarted = refine_poses(normed, K, start, 2, 0.5, 10.0, 10, baseline=0.5, starts=6)
    grid = refine_poses(normed, K, start, 2, 0.5, 10.0, 10, baseline=0.5, grid=8)
    assert pose_error_deg(plain[0], truth)[1] > 25 and pose_error_deg(restarted[0], truth)[1] > 25
    rot, trans = pose_error_deg(grid[0], truth)
    assert rot < 5 and trans < 10, (rot, trans)
    assert grid[2].sum() < plain[2].sum()
    assert torch.allclose(grid[0][:, 1, :3, 3].norm(dim=-1), torch.tensor(0.5), atol=1e-4)


def test_pose_refinement_is_wired_in_eval_mode_only():
    """pose_refine_steps: in eval mode the model's cameras are refine_poses of the head's
    cameras (everything else unchanged); in training mode they are the head's."""
    x = images(V=3)
    plain = make_model(context_baseline=0.5)
    model = make_model(context_baseline=0.5, pose_refine_steps=4)
    with torch.no_grad():
        head = plain(x, 2)
        assert torch.equal(model(x, 2).c2w, head.c2w)  # training mode: no refinement
        out = model.eval()(x, 2)
        normed = (x - model.mean) / model.std
        expected = refine_poses(normed, head.K, head.c2w, 2, 1.0, 100.0, 4, baseline=0.5)[0]
    assert torch.allclose(out.c2w, expected, atol=1e-5)
    assert (out.c2w - head.c2w).abs().max() > 1e-4  # refinement moved the cameras
    assert torch.equal(out.K, head.K) and torch.equal(out.opacities, head.opacities)
    restarted = make_model(context_baseline=0.5, pose_refine_steps=4, pose_refine_starts=6,
                           pose_refine_survivors=2).eval()
    with torch.no_grad():
        expected = refine_poses(normed, head.K, head.c2w, 2, 1.0, 100.0, 4, baseline=0.5,
                                starts=6, survivors=2)[0]
        assert torch.allclose(restarted(x, 2).c2w, expected, atol=1e-5)
    gridded = make_model(context_baseline=0.5, pose_refine_steps=4, pose_refine_grid=3).eval()
    with torch.no_grad():
        expected = refine_poses(normed, head.K, head.c2w, 2, 1.0, 100.0, 4, baseline=0.5,
                                grid=3)[0]
        assert torch.allclose(gridded(x, 2).c2w, expected, atol=1e-5)
    judged = make_model(context_baseline=0.5, pose_refine_steps=4, pose_refine_grid=3,
                        pose_refine_survivors=4, pose_refine_judge=True).eval()
    with torch.no_grad():
        expected = refine_poses(normed, head.K, head.c2w, 2, 1.0, 100.0, 4, baseline=0.5,
                                grid=3, survivors=4, judge=True)[0]
        assert torch.allclose(judged(x, 2).c2w, expected, atol=1e-5)
    assert (expected - out.c2w).abs().max() > 1e-4  # the restarts moved the cameras again


# ----------------------------------------------------------------------------- initialisation

@pytest.mark.parametrize("arch,iterations", [("vggt", 1), ("vggt", 3), ("croco", 1)])
def test_initial_cameras_are_identity_with_focal_equal_to_image_size(arch, iterations):
    model = make_model(arch, cameras=False, camera_iterations=iterations)
    with torch.no_grad():
        out = model(images(V=3), 2)
    eye = torch.eye(4).expand_as(out.c2w)
    assert torch.equal(out.c2w[:, 0], eye[:, 0])  # view 0 exactly I
    assert torch.allclose(out.c2w, eye, atol=1e-6)
    f = max(H, W)
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float32)
    assert torch.allclose(out.K, K.expand_as(out.K), atol=1e-4)
    c = model.config
    assert out.depth.min() >= c.near and out.depth.max() <= c.far


# ----------------------------------------------------------------------------- geometry

def random_cameras(B, V, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    c2w = torch.eye(4, dtype=dtype).repeat(B, V, 1, 1)
    c2w[..., :3, :3] = render.quat_to_rotmat(torch.randn(B, V, 4, generator=g, dtype=dtype))
    c2w[..., :3, 3] = torch.randn(B, V, 3, generator=g, dtype=dtype)
    f = 20 + 40 * torch.rand(B, V, 2, generator=g, dtype=dtype)
    c = torch.tensor([W, H], dtype=dtype) * (0.4 + 0.2 * torch.rand(B, V, 2, generator=g, dtype=dtype))
    return c2w, render.intrinsics(f[..., 0], f[..., 1], c[..., 0], c[..., 1])


def test_lift_then_project_returns_pixel_centres():
    c2w, K = random_cameras(2, 3)
    depth = 1 + 9 * torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(3),
                               dtype=torch.float64)
    points = lift_depth(depth, K, c2w)  # (B, V, H, W, 3)
    uv, z = project(points, c2w, K)
    assert torch.allclose(uv, pixel_centres(H, W).expand_as(uv), atol=1e-9)
    assert torch.allclose(z, depth, atol=1e-9)
    assert torch.allclose(camera_depth(points, c2w), depth, atol=1e-9)


def test_model_gaussian_centres_lie_on_the_pixel_rays():
    model = make_model("vggt").double()
    with torch.no_grad():
        out = model(images(V=3).double(), 2)
    means = out.means.view(2, 2, H, W, 3)  # N ordered (view, row, col)
    uv, z = project(means, out.c2w[:, :2], out.K[:, :2])
    assert torch.allclose(uv, pixel_centres(H, W).expand_as(uv), atol=1e-6)
    assert torch.allclose(z, out.depth, rtol=1e-9)
    assert (out.c2w[:, 1] - torch.eye(4, dtype=torch.float64)).abs().max() > 1e-3  # a real pose


def test_relative_poses_match_a_general_inverse():
    g = torch.Generator().manual_seed(0)
    R = render.quat_to_rotmat(torch.randn(2, 4, 4, generator=g, dtype=torch.float64))
    t = torch.randn(2, 4, 3, generator=g, dtype=torch.float64)
    c2w = relative_c2w(R, t)
    w2c = torch.eye(4, dtype=torch.float64).repeat(2, 4, 1, 1)
    w2c[..., :3, :3], w2c[..., :3, 3] = R, t
    absolute = torch.linalg.inv(w2c)  # independent reference
    expected = torch.linalg.inv(absolute[:, :1]) @ absolute
    assert torch.equal(c2w[:, 0], torch.eye(4, dtype=torch.float64).expand(2, 4, 4))
    assert torch.allclose(c2w, expected, atol=1e-12)


def test_rotation_from_6d_is_a_rotation_and_inverts_its_encoding():
    g = torch.Generator().manual_seed(0)
    R = rotation_from_6d(torch.randn(100, 6, generator=g, dtype=torch.float64))
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=torch.float64).expand_as(R),
                          atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(100, dtype=torch.float64))
    encoding = torch.cat([R[..., 0], R[..., 1]], dim=-1)  # first two columns
    assert torch.allclose(rotation_from_6d(encoding), R, atol=1e-12)
    identity = rotation_from_6d(torch.tensor([1.0, 0, 0, 0, 1, 0]))
    assert torch.equal(identity, torch.eye(3))


def test_predicted_intrinsics_have_the_fov_on_the_larger_side():
    fov = torch.tensor([IDENTITY_FOV, 0.4, 1.7], dtype=torch.float64)
    K = intrinsics_from_fov(fov, (H, W), V=2)  # (3, 2, 3, 3)
    assert K.shape == (3, 2, 3, 3)
    assert torch.allclose(K[0, :, 0, 0], torch.full((2,), float(W), dtype=torch.float64))
    assert torch.allclose(2 * torch.atan(W / (2 * K[:, 0, 0, 0])), fov)  # horizontal fov
    assert torch.equal(K[..., 0, 0], K[..., 1, 1])  # square pixels
    assert torch.allclose(K[..., 0, 2], torch.tensor(W / 2, dtype=torch.float64))
    assert torch.allclose(K[..., 1, 2], torch.tensor(H / 2, dtype=torch.float64))


def test_rope_scores_depend_only_on_position_differences():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 5, 16, generator=g, dtype=torch.float64)
    pos = torch.randint(0, 9, (5, 2), generator=g)
    shift = torch.tensor([3, -2])

    def scores(p):
        cos, sin = rope_tables(p, 16, 100.0, torch.float64)
        return apply_rope(q, cos, sin) @ apply_rope(k, cos, sin).T  # (5, 5)
    assert torch.allclose(scores(pos), scores(pos + shift), atol=1e-10)
    assert not torch.allclose(scores(pos), q @ k.T)  # the rotation does something
    cos, sin = rope_tables(pos, 16, 100.0, torch.float64)
    assert torch.allclose(apply_rope(q, cos, sin).norm(dim=-1), q.norm(dim=-1))


# ----------------------------------------------------------------------------- shapes

@pytest.mark.parametrize("arch", ["vggt", "croco"])
@pytest.mark.parametrize("V,n_context", [(2, 1), (3, 1), (3, 2), (5, 1), (5, 2), (5, 4)])
def test_output_shapes_and_ranges(arch, V, n_context):
    model = make_model(arch)
    with torch.no_grad():
        out = model(images(B=2, V=V), n_context)
    N, M = n_context * H * W, (model.config.sh_degree + 1) ** 2
    shapes = {"c2w": (2, V, 4, 4), "K": (2, V, 3, 3), "depth": (2, n_context, H, W),
              "means": (2, N, 3), "quats": (2, N, 4), "scales": (2, N, 3), "opacities": (2, N),
              "sh": (2, N, M, 3)}
    for name in FIELDS:
        value = getattr(out, name)
        assert tuple(value.shape) == shapes[name], name
        assert torch.isfinite(value).all(), name
    assert torch.equal(out.c2w[:, 0], torch.eye(4).expand(2, 4, 4))
    R = out.c2w[..., :3, :3]
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-5)
    assert torch.allclose(out.quats.norm(dim=-1), torch.ones(2, N), atol=1e-5)
    assert (out.opacities > 0).all() and (out.opacities < 1).all() and (out.scales > 0).all()


@pytest.mark.parametrize("degree", range(5))
def test_sh_degree_sets_the_number_of_coefficients(degree):
    model = make_model(sh_degree=degree, pixel_colour=False)
    with torch.no_grad():
        out = model(images(B=1, V=2), 1)
    assert out.sh.shape == (1, H * W, (degree + 1) ** 2, 3)
    if degree:  # higher degrees are damped by 0.1 * 0.25^l at the output
        assert out.sh[:, :, 1:].abs().max() < 0.1 * out.sh[:, :, 0].abs().max()


# ----------------------------------------------------------------------------- switches

def same_weights(reference, **changes):
    """A model with `changes` carrying `reference`'s weights (the parameter sets agree)."""
    model = NAS3R(dataclasses.replace(reference.config, **changes))
    model.load_state_dict(reference.state_dict())
    return model.to(next(reference.parameters()).dtype)


def test_exp_depth_is_the_exponential_of_the_sigmoid_logit():
    sigmoid = make_model().double()
    exp = same_weights(sigmoid, depth_activation="exp")
    x = images(V=3).double()
    with torch.no_grad():
        d_sigmoid, d_exp = sigmoid(x, 2).depth, exp(x, 2).depth
    c = sigmoid.config
    logit = torch.logit((d_sigmoid - c.near) / (c.far - c.near))
    assert torch.allclose(d_exp, logit.exp(), rtol=1e-8)


def test_point_centres_regress_points_consistent_with_depth():
    model = make_model(centres="points").double()
    assert model.depth_head is None and model.point_head is not None
    with torch.no_grad():
        out = model(images(V=3).double(), 2)
    means = out.means.view(2, 2, H, W, 3)
    _, z = project(means, out.c2w[:, :2], out.K[:, :2])
    assert torch.allclose(z, out.depth, atol=1e-9)
    c = model.config  # initial points sit near the optical axis, mid-range
    assert (means[..., 2] - (c.near + c.far) / 2).abs().max() < (c.far - c.near) / 2


def test_point_head_flag_only_adds_unused_parameters():
    plain = make_model()
    extra = NAS3R(dataclasses.replace(plain.config, point_head=True))
    missing, unexpected = extra.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("point_head.") for k in missing)
    assert count_params(extra.config) - count_params(plain.config) == \
        sum(p.numel() for p in extra.point_head.parameters())
    x = images(V=3)
    a, b = plain(x, 2), extra(x, 2)
    for name in FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    b.means.sum().backward()
    assert all(p.grad is None for p in extra.point_head.parameters())


@pytest.mark.parametrize("arch", ["vggt", "croco"])
def test_known_intrinsics_become_a_token_and_the_output_K(arch):
    model = make_model(arch, known_intrinsics=True)
    x = images(V=3)
    _, K = random_cameras(2, 3, dtype=torch.float32)
    with torch.no_grad():
        a, b = model(x, 2, K), model(x, 2, K * torch.tensor([1.3, 1.3, 1.0])[:, None])
    assert torch.equal(a.K, K)
    assert (a.depth - b.depth).abs().max() > 1e-5  # the token reaches the network
    with pytest.raises(ValueError, match="intrinsics"):
        model(x, 2)


def test_given_intrinsics_without_the_token_only_change_the_cameras():
    model = make_model()
    x = images(V=3)
    _, K = random_cameras(2, 3, dtype=torch.float32)
    with torch.no_grad():
        predicted, given = model(x, 2), model(x, 2, K)
    assert torch.equal(given.K, K)
    assert torch.equal(given.depth, predicted.depth)  # the network did not see K
    assert not torch.allclose(given.means, predicted.means)  # the rays did change


def softplus_inverse(y):
    return torch.log(torch.expm1(y))


def test_relative_and_absolute_scales_come_from_the_same_logits():
    relative = make_model().double()
    absolute = same_weights(relative, scale_activation="absolute")
    x = images(V=3).double()
    with torch.no_grad():
        r, a = relative(x, 2), absolute(x, 2)
    focal = (r.K[:, :2, 0, 0] + r.K[:, :2, 1, 1])[:, :, None, None] / 2  # (B, Vc, 1, 1)
    footprint = (r.depth / focal).flatten(1)[..., None]  # (B, N, 1)
    logits_r = softplus_inverse(r.scales / footprint) - math.log(math.e - 1)
    logits_a = softplus_inverse(a.scales / 0.001)
    assert torch.allclose(logits_r, logits_a, atol=1e-6)
    assert a.scales.max() <= 0.3


def test_splat_scale_multiplies_only_the_scales():
    """splat_scale k: the same weights give k times the Gaussian scales and nothing else moves."""
    base = make_model()
    smaller = same_weights(base, splat_scale=0.3)
    x = images(V=3)
    with torch.no_grad():
        a, b = base(x, 2), smaller(x, 2)
    assert torch.allclose(b.scales, 0.3 * a.scales, rtol=1e-5)
    for name in ("means", "opacities", "quats", "sh", "depth", "c2w", "K"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(ValueError, match="splat_scale"):
        NAS3RConfig(splat_scale=0.0)


def test_pixel_colour_adds_the_pixel_rgb_to_the_dc_term():
    with_colour = make_model()
    without = same_weights(with_colour, pixel_colour=False)
    x = images(V=3)
    with torch.no_grad():
        a, b = with_colour(x, 2), without(x, 2)
    rgb = x[:, :2].permute(0, 1, 3, 4, 2).reshape(2, -1, 3)  # (B, N, 3), (view, row, col)
    assert torch.allclose(a.sh[:, :, 0] - b.sh[:, :, 0], (rgb - 0.5) / SH_C0, atol=1e-5)
    assert torch.equal(a.sh[:, :, 1:], b.sh[:, :, 1:])


def loss_of(out):
    return sum(getattr(out, name).square().mean() for name in FIELDS)


@pytest.mark.parametrize("arch", ["vggt", "croco"])
def test_gradient_checkpointing_gives_the_same_values_and_gradients(arch):
    plain = make_model(arch).train()
    ckpt = same_weights(plain, grad_checkpoint=True).train()
    x = images(V=3)
    loss_plain, loss_ckpt = loss_of(plain(x, 2)), loss_of(ckpt(x, 2))
    loss_plain.backward()
    loss_ckpt.backward()
    assert torch.allclose(loss_plain, loss_ckpt, rtol=1e-6)
    for (name, p), q in zip(plain.named_parameters(), ckpt.parameters()):
        assert torch.allclose(p.grad, q.grad, atol=1e-7, rtol=1e-5), name


def test_bf16_autocast_keeps_fp32_outputs_and_exact_reference_pose():
    fp32 = make_model()
    bf16 = same_weights(fp32, bf16=True)
    x = images(V=3)
    with torch.no_grad():
        a, b = fp32(x, 2), bf16(x, 2)
    for name in FIELDS:
        assert getattr(b, name).dtype == torch.float32, name
        assert torch.isfinite(getattr(b, name)).all(), name
    assert torch.equal(b.c2w[:, 0], torch.eye(4).expand(2, 4, 4))
    assert torch.allclose(a.depth, b.depth, rtol=0.05)
    assert torch.allclose(a.c2w, b.c2w, atol=0.05)
    assert not torch.equal(a.depth, b.depth)  # autocast was really on


def test_gradients_reach_every_parameter_and_the_cameras():
    model = make_model(cameras=False)
    out = model(images(V=3), 2)
    target = out.c2w[:, 2:, :3, 3].sum() + out.K[:, 2:, 0, 0].sum()
    (loss_of(out) + target).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.encoder.patch_embed.weight.grad.abs().max() > 0
    assert model.camera_head.mlp.fc2.weight.grad.abs().max() > 0  # the pose can learn


# ----------------------------------------------------------------------------- size and cost

@pytest.mark.parametrize("preset,params,gmacs", [("vggt", 1223.2e6, 607.65),
                                                 ("mast3r", 613.47e6, 404.52)])
def test_full_scale_presets_match_the_paper(preset, params, gmacs):
    assert abs(count_params(PRESETS[preset]) / params - 1) < 0.02
    assert abs(count_gmacs(PRESETS[preset], n_views=2) / gmacs - 1) < 0.10


def test_compute_flags_do_not_change_the_counts():
    """The GPU presets turn on bf16 and checkpointing; the counts are those of the bare model."""
    config = PRESETS["tiny"]
    flagged = dataclasses.replace(config, bf16=True, grad_checkpoint=True)
    assert count_params(flagged) == count_params(config)
    assert count_gmacs(flagged) == count_gmacs(config)


def test_meta_device_counts_equal_counts_on_a_real_model():
    config = PRESETS["tiny"]
    model = NAS3R(config)
    assert count_params(config) == sum(p.numel() for p in model.parameters())
    # the math backend spells attention as counted matrix products, as the meta device does
    with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        model.reconstruct(torch.rand(1, 2, 3, *config.image_size))
    assert count_gmacs(config, n_views=2) == pytest.approx(counter.get_total_flops() / 2e9)


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("shape,n_context,match", [
    ((2, 3, 3, 30, 48), 2, "divisible by the patch size 8"),
    ((2, 3, 3, 32, 44), 2, "divisible by the patch size 8"),
    ((2, 3, 3, 32, 48), 3, "n_context: expected"),
    ((2, 3, 3, 32, 48), 0, "n_context: expected"),
    ((2, 3, 3, 32, 48), 1.0, "n_context: expected"),
    ((3, 3, 32, 48), 1, r"images: expected \(B, V, 3, H, W\)"),
    ((2, 3, 4, 32, 48), 1, r"images: expected \(B, V, 3, H, W\)"),
    ((2, 1, 3, 32, 48), 1, "V >= 2"),
])
def test_bad_input_raises_a_clear_value_error(shape, n_context, match):
    model = make_model()
    with pytest.raises(ValueError, match=match):
        model(torch.rand(shape), n_context)


def test_bad_intrinsics_and_dtype_raise_value_errors():
    model = make_model()
    with pytest.raises(ValueError, match=r"intrinsics: expected shape \(2, 3, 3, 3\)"):
        model(images(V=3), 2, torch.eye(3).expand(2, 2, 3, 3))
    with pytest.raises(ValueError, match="images: expected floats"):
        model((images(V=3) * 255).to(torch.uint8), 2)


@pytest.mark.parametrize("changes,match", [
    (dict(arch="dust3r"), "arch"), (dict(sh_degree=5), "sh_degree"),
    (dict(near=5.0, far=1.0), "near"), (dict(depth_activation="relu"), "depth_activation"),
    (dict(dec_heads=3), "dec_dim / dec_heads"), (dict(dpt_hooks=(0, 1, 2, 9)), "dpt_hooks"),
    (dict(camera_iterations=0), "camera_iterations"),
    (dict(correlation_radius=-1), "correlation_radius"),
    (dict(translation_scale=0.0), "translation_scale"),
    (dict(context_baseline=-1.0), "context_baseline"),
    (dict(pose_refine_steps=-1), "pose_refine_steps"), (dict(depth_sweep=-2), "depth_sweep"),
    (dict(pose_refine_steps=4, pose_refine_starts=5), "pose_refine_starts"),
    (dict(pose_refine_steps=4, pose_refine_starts=6, pose_refine_survivors=0),
     "pose_refine_survivors"),
    (dict(pose_refine_steps=4, pose_refine_grid=-1), "pose_refine_grid"),
    (dict(pose_refine_steps=4, pose_refine_grid=409), "pose_refine_grid"),
    (dict(pose_refine_steps=4, pose_refine_judge=1), "pose_refine_judge"),
    (dict(depth_stereo=1), "depth_stereo"),
    (dict(depth_stereo=True, centres="points"), "depth_stereo"),
    (dict(depth_sweep=1), "depth_sweep"),
    (dict(depth_sweep=8, centres="points"), "depth_sweep"),
])
def test_bad_config_raises_a_clear_value_error(changes, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(MICRO["vggt"], **changes)
