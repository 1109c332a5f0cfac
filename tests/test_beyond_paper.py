"""Tests of beyond_paper.py: the tiny scale's measures and the test-time bundle adjustment.

    python -m pytest tests/test_beyond_paper.py -q      (CPU only, seconds)

Each is checked against a property or an independent reference: the cost volume peaks at the
shift between two views, the fixed baseline is one factor per scene, the measured model keeps
NAS3R's rule that no target image reaches a context output, the plane sweep peaks at the depth a
known shift implies and is differentiable in the cameras, and the bundle adjustment moves a
perturbed pose towards the truth and never ends worse than it starts.
"""
import dataclasses
import math

import pytest
import torch

import beyond_paper as bp
import data
import render
from nas3r import NAS3R, NAS3RConfig

H, W = 32, 48
MICRO = NAS3RConfig(image_size=(H, W), enc_dim=32, enc_depth=1, enc_heads=2, dec_dim=32,
                    dec_depth=2, dec_heads=2, n_registers=1, camera_heads=2,
                    dpt_hooks=(0, 0, 1, 1), dpt_layer_dims=(8, 8, 16, 16), dpt_features=8,
                    dpt_hidden=8, near=0.5, far=10.0)
CROCO = dataclasses.replace(MICRO, arch="croco", n_registers=0, dec_layerscale=None,
                            qk_norm=False, dpt_hooks=(0, 1, 2, 2))


def make_model(config=MICRO, seed=0, **tiny):
    """A micro TinyScaleNAS3R, its camera head perturbed away from the identity init."""
    torch.manual_seed(seed)
    model = bp.build_model(config, bp.TinyScaleConfig(**tiny))
    with torch.no_grad():
        for p in model.camera_head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


def images(B=2, V=3, seed=1, h=H, w=W):
    return torch.rand(B, V, 3, h, w, generator=torch.Generator().manual_seed(seed))


# ----------------------------------------------------------------------------- the measured model

def test_build_model_is_plain_nas3r_with_every_measure_off():
    assert type(bp.build_model(MICRO)) is NAS3R
    assert type(bp.build_model(MICRO, bp.TinyScaleConfig(context_baseline=0.5))) \
        is bp.TinyScaleNAS3R


@pytest.mark.parametrize("config", [MICRO, CROCO], ids=["vggt", "croco"])
@pytest.mark.parametrize("n_context", [2, 3])
def test_measured_model_keeps_targets_out_of_the_context_outputs(config, n_context):
    """The cost volume reads view 0 (and, symmetric, view 1), the baseline the context views
    only: new target images leave every context output exactly as it was."""
    model = make_model(config, correlation_radius=4, correlation_symmetric=True,
                       context_baseline=0.5)
    x = images(V=4)
    y = x.clone()
    y[:, n_context:] = torch.rand_like(y[:, n_context:])
    with torch.no_grad():
        a, b = model(x, n_context), model(y, n_context)
    for name in ("depth", "means", "scales", "opacities", "sh"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(a.c2w[:, :n_context], b.c2w[:, :n_context])
    assert (a.c2w[:, n_context:] - b.c2w[:, n_context:]).abs().max() > 1e-5  # it has teeth


@pytest.mark.parametrize("n_context", [2, 3])
def test_context_baseline_fixes_the_scale_from_the_context_views(n_context):
    """context_baseline b: the same weights give each scene's camera centres times one factor,
    the context views' mean distance from view 0 then b (up to eps), with the same rotations,
    intrinsics and depth."""
    x = images(V=4)
    with torch.no_grad():
        a = make_model(correlation_radius=4)(x, n_context)
        b = make_model(correlation_radius=4, context_baseline=0.7)(x, n_context)
    ca, cb = a.c2w[..., :3, 3], b.c2w[..., :3, 3]  # (B, V, 3)
    m = ca[:, 1:n_context].norm(dim=-1).mean(1)  # (B,)
    assert m.min() > 0.05  # the test has teeth: the unnormalised baseline is not already 0.7
    expected = 0.7 / (m.square() + 0.01 ** 2).sqrt()  # eps = 0.01, normalise_baseline's default
    assert torch.allclose(cb, ca * expected[:, None, None], atol=1e-5)
    assert torch.allclose(b.c2w[..., :3, :3], a.c2w[..., :3, :3]) and torch.equal(b.K, a.K)
    assert torch.equal(b.depth, a.depth)
    with pytest.raises(ValueError, match="n_context >= 2"):
        bp.normalise_baseline(b.c2w, 1, 0.7)


def test_correlation_peaks_at_the_shift_between_the_views():
    """A view that is view 0 shifted by d (its pixel x shows view 0's x + d) correlates best
    at d, away from the borders; view 0 with itself at 0, with view 1 at -d."""
    g = torch.Generator().manual_seed(0)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 80, 80, generator=g), 3, 1)
    shifts = bp.correlation_shifts(4)  # step 1: every integer shift in [-4, 4]
    view0 = base[..., 7:7 + 64, 7:7 + 64]
    for dy, dx in [(2, -3), (-4, 1), (0, 0)]:
        view1 = base[..., 7 + dy:7 + dy + 64, 7 + dx:7 + dx + 64]
        cost = bp.correlation_features(torch.stack([view0, view1], 1), 4, 8)  # (1, 2, 64, S)
        grid = cost[0, 1].view(8, 8, -1)[2:6, 2:6]  # patches well inside the image
        assert all(shifts[k] == (dy, dx) for k in grid.argmax(-1).flatten().tolist())
        assert shifts[cost[0, 0].mean(0).argmax()] == (0, 0)
        swapped = bp.correlation_features(torch.stack([view0, view1], 1), 4, 8, view0_partner=1)
        grid = swapped[0, 0].view(8, 8, -1)[2:6, 2:6]
        assert all(shifts[k] == (-dy, -dx) for k in grid.argmax(-1).flatten().tolist())
        # the camera tokens' summary: each quarter's soft-argmax shift, here d / radius
        expected = bp.correlation_summary(cost, (8, 8), 4)[0, 1, -8:].view(4, 2) * 4
        assert torch.allclose(expected, torch.tensor([dy, dx]).float().expand(4, 2), atol=0.1)
    assert len(bp.correlation_shifts(8)) == 81 and bp.correlation_shifts(8)[0] == (-8, -8)


@pytest.mark.parametrize("config", [MICRO, CROCO], ids=["vggt", "croco"])
def test_cost_volume_reaches_the_patch_tokens_and_the_camera_tokens(config):
    """Zeroing either input layer of the cost volume changes what it feeds: the cameras through
    the camera tokens' summary, depth through the patch tokens."""
    x = images(V=3)
    model = make_model(config, correlation_radius=4)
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


@pytest.mark.parametrize("changes,match", [
    (dict(correlation_radius=-1), "correlation_radius"),
    (dict(context_baseline=-1.0), "context_baseline"),
    (dict(correlation_symmetric=True), "correlation_symmetric")])
def test_bad_measure_config_raises_a_clear_value_error(changes, match):
    with pytest.raises(ValueError, match=match):
        bp.TinyScaleConfig(**changes)


# ----------------------------------------------------------------------------- plane sweep

def shifted_pair(h, w, s, seed=0):
    """Two views of a fronto-parallel texture: view 1 is view 0 moved s pixels to the left, what a
    camera stepped sideways by b sees of a plane at depth f b / s. (1, 2, 3, h, w)."""
    g = torch.Generator().manual_seed(seed)
    tex = torch.nn.functional.avg_pool2d(torch.rand(1, 3, h, w + s + 8, generator=g), 3, 1, 1)
    return torch.stack([tex[..., :w], tex[..., s:s + w]], 1)


def test_box_filter_matches_cropped_average_pooling():
    x = torch.randn(3, 2, 9, 13, dtype=torch.float64)
    ref = torch.nn.functional.avg_pool2d(x.flatten(0, 1)[:, None], 5, 1, 2,
                                         count_include_pad=False).view(x.shape)
    assert torch.allclose(bp.box_filter(x, 5), ref, atol=1e-12)


def test_plane_sweep_peaks_at_the_depth_of_the_shift():
    """A sideways step b = 1 and a shift of s = 4 px at focal 32: the plane at f b / s = 8 wins at
    every pixel away from the borders, in both views (view 0 reads view 1, view 1 view 0)."""
    f, h, w, s = 32.0, 24, 32, 4
    g = bp.local_normalise(shifted_pair(h, w, s))
    K = render.intrinsics(*torch.tensor([f, f, w / 2, h / 2])).expand(1, 2, 3, 3)
    c2w = torch.eye(4).repeat(1, 2, 1, 1)
    c2w[0, 1, 0, 3] = 1.0  # view 1's centre at x = 1
    cost = bp.plane_sweep(g, K, c2w, torch.tensor([2.0, 4.0, 8.0, 16.0, 32.0]))  # (1, 2, 5, h, w)
    assert (cost[0, :, :, 4:-4, 8:-8].argmax(1) == 2).all()  # away from the borders


def test_plane_sweep_gradients_reach_the_cameras():
    """The cost is differentiable in c2w and K (finite differences, float64)."""
    g = bp.local_normalise(shifted_pair(8, 10, 2).double())
    K = render.intrinsics(*torch.tensor([9.0, 9.0, 5.1, 3.9], dtype=torch.float64))
    K = K.expand(1, 2, 3, 3).clone()
    c2w = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    c2w[0, 1, :3, :3] = render.quat_to_rotmat(torch.tensor([1.0, 0.02, -0.03, 0.01],
                                                           dtype=torch.float64))
    c2w[0, 1, :3, 3] = torch.tensor([0.37, 0.05, 0.02], dtype=torch.float64)
    planes = torch.tensor([1.3, 2.9, 6.1], dtype=torch.float64)
    f = lambda c, k: bp.plane_sweep(g, k, c, planes)  # noqa: E731
    assert torch.autograd.gradcheck(f, (c2w.requires_grad_(), K.requires_grad_()), atol=1e-6)


# ----------------------------------------------------------------------------- bundle adjustment

def room_pair(seed=0, gap=10, size=64):
    """A procedural validation room's two views in [0, 1], their K, and the true c2w relative to
    view 0 with the baseline scaled to 0.5."""
    scene = data.ProceduralDataset("val", kind="room", image_size=(size, size)).scene(seed,
                                                                                    [0, gap])
    c2w = (torch.linalg.inv(scene.c2w[:1]) @ scene.c2w)[None]
    c2w[..., :3, 3] *= 0.5 / c2w[0, 1, :3, 3].norm()
    c2w[:, 0] = torch.eye(4)
    return scene.images[None], scene.K[None], c2w


def turned(c2w, yaw_deg, direction_deg):
    """View 1 of c2w turned by yaw_deg about its y axis and its centre turned direction_deg
    about the world y axis (view 0's)."""
    q = lambda deg: render.quat_to_rotmat(torch.tensor(  # noqa: E731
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


def half_resolution_terms(x, K, c2w, n_planes=16):
    """What bundle_adjust judges its iterates by: the match cost at 1/2 resolution, (B, V)."""
    small, K2 = bp.downsample_view(x, K, 2)
    planes = 1 / torch.linspace(1 / 0.5, 1 / 10.0, n_planes)
    return bp.match_cost(bp.plane_sweep(bp.local_normalise(small), K2, c2w, planes))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bundle_adjustment_moves_a_perturbed_pose_towards_the_truth(seed):
    """From the truth of a procedural room pair perturbed by 3 deg of yaw and 15 deg of
    translation direction: both errors shrink, the match terms fall, the distance from view 0
    (the free scale) stays 0.5 and view 0 stays I."""
    x, K, truth = room_pair(seed)
    start = turned(truth, 3.0, 15.0)
    refined = bp.bundle_adjust(x, K, start, 2, 0.5, 10.0, bp.BundleAdjustConfig(steps=10))
    rot0, trans0 = pose_error_deg(start, truth)
    rot1, trans1 = pose_error_deg(refined, truth)
    assert rot1 < rot0 - 0.5 and trans1 < trans0 - 3, (rot1, trans1)
    assert half_resolution_terms(x, K, refined).sum() < half_resolution_terms(x, K, start).sum()
    assert torch.allclose(refined[:, 1, :3, 3].norm(dim=-1), torch.tensor(0.5), atol=1e-4)
    assert torch.equal(refined[:, 0], torch.eye(4)[None])


def test_bundle_adjustment_never_ends_worse_and_keeps_targets_out_of_the_context():
    """On random images each group (the context views together; each target alone) ends at an
    iterate at least as good as its start; the context cameras do not move when the target
    images change, the targets do."""
    x = images(B=2, V=4, h=32, w=32)
    K = render.intrinsics(*torch.tensor([30.0, 30.0, 16.0, 16.0])).expand(2, 4, 3, 3)
    c2w = torch.eye(4).repeat(2, 4, 1, 1)
    c2w[:, 1:, :3, 3] = 0.2 * torch.randn(2, 3, 3, generator=torch.Generator().manual_seed(3))
    cfg = bp.BundleAdjustConfig(steps=6)
    refined = bp.bundle_adjust(x, K, c2w, 2, 0.5, 10.0, cfg)
    first, last = half_resolution_terms(x, K, c2w), half_resolution_terms(x, K, refined)
    assert (last[:, :2].sum(1) <= first[:, :2].sum(1) + 1e-6).all()
    assert (last[:, 2:] <= first[:, 2:] + 1e-6).all()
    y = x.clone()
    y[:, 2:] = torch.rand_like(y[:, 2:])
    other = bp.bundle_adjust(y, K, c2w, 2, 0.5, 10.0, cfg)
    assert torch.equal(other[:, :2], refined[:, :2])
    assert (other[:, 2:] - refined[:, 2:]).abs().max() > 0


def test_bundle_adjusted_output_relifts_the_same_depth_along_the_new_rays():
    x = images(V=3)
    model = make_model(correlation_radius=4, context_baseline=0.5)
    with torch.no_grad():
        out = model(x, 2)
        new = bp.bundle_adjusted(out, x, 2, 0.5, 10.0, bp.BundleAdjustConfig(steps=4))
    from nas3r import lift_depth
    assert torch.equal(new.depth, out.depth) and torch.equal(new.sh, out.sh)
    assert torch.allclose(new.means, lift_depth(out.depth, out.K[:, :2],
                                                new.c2w[:, :2]).flatten(1, 3))
    with pytest.raises(ValueError, match="steps"):
        bp.BundleAdjustConfig(steps=0)


# ----------------------------------------------------------------------------- the diagnostic

def test_with_truth_replaces_one_half_and_relifts_the_centres():
    """--oracle cameras: the true c2w and K, the network's depth, centres lifted along the true
    rays; --oracle depth: the true depth along the network's rays. Anything else is refused."""
    from nas3r import lift_depth
    rooms = data.ProceduralDataset("train", kind="room", image_size=(H, W))
    batch = data.make_batch([rooms.scene(0, [0, 6, 3])], n_context=2)
    with torch.no_grad():
        out = make_model(correlation_radius=4)(batch.images, 2)
    cams = bp.with_truth(out, batch, "cameras")
    assert torch.equal(cams.c2w, batch.c2w) and torch.equal(cams.K, batch.K)
    assert torch.equal(cams.depth, out.depth)
    assert torch.allclose(cams.means, lift_depth(out.depth, batch.K[:, :2],
                                                 batch.c2w[:, :2]).flatten(1, 3))
    depth = bp.with_truth(out, batch, "depth")
    assert torch.equal(depth.depth, batch.depth[:, :2]) and torch.equal(depth.c2w, out.c2w)
    assert torch.allclose(depth.means, lift_depth(batch.depth[:, :2], out.K[:, :2],
                                                  out.c2w[:, :2]).flatten(1, 3))
    with pytest.raises(ValueError, match="--oracle"):
        bp.with_truth(out, batch, "poses")
