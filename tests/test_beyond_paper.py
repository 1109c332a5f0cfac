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
import eval as ev
import render
from nas3r import NAS3R, NAS3RConfig, lift_depth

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
    (dict(correlation_symmetric=True), "correlation_symmetric"),
    (dict(flow_scale_from_depth=True), "flow_scale_from_depth")])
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
    return ev.rotation_error(a[:, 1, :3, :3], b[:, 1, :3, :3]), angle_deg(a[:, 1, :3, 3],
                                                                          b[:, 1, :3, 3])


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


# ----------------------------------------------------------------------------- flow cameras

def true_flow(batch, i, j):
    """The flow from view i to view j (B, 2, H, W) that the true depth and cameras imply."""
    X = lift_depth(batch.depth[:, i:i + 1], batch.K[:, i:i + 1],
                   batch.c2w[:, i:i + 1])[:, 0]  # (B, H, W, 3): view i's pixels, view 0's frame
    w2c = render.invert_rigid(batch.c2w[:, j])  # (B, 4, 4)
    p = torch.einsum("bij,bhwj->bhwi", w2c[:, :3, :3], X) + w2c[:, None, None, :3, 3]
    uv = torch.einsum("bij,bhwj->bhwi", batch.K[:, j], p)
    H, W = X.shape[1:3]
    ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    return (uv[..., :2] / uv[..., 2:] - torch.stack([xs, ys], -1)).permute(0, 3, 1, 2)


def angle_deg(a, b):
    """The angle between the vectors a and b (..., 3), degrees."""
    cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
    return torch.rad2deg(torch.acos(cos.clamp(-1, 1)))


def test_cameras_from_the_true_flows_are_the_true_cameras():
    """Flows that the true depth and cameras imply (occluded pixels fail the forward-backward
    test by themselves) give back every view's rotation and direction, and the target's distance
    relative to the context pair's, of three procedural rooms at gaps 5, 10, 15; given view 0's
    true depth, the true translations themselves, scale and all."""
    ds = data.ProceduralDataset("val", kind="room", n_scenes=3)
    for name, entry in data.make_eval_index(ds, (5, 10, 15), 1).items():
        batch = data.make_batch([ds.scene(ds.find(name), entry["context"] + entry["target"])], 2)
        forward = torch.stack([true_flow(batch, 0, v) for v in (1, 2)], 1)  # (1, 2, 2, H, W)
        backward = torch.stack([true_flow(batch, v, 0) for v in (1, 2)], 1)
        c2w = bp.cameras_from_flows(forward, backward, batch.K[:, 0])  # (1, 3, 4, 4)
        truth = batch.c2w.double()
        assert ev.rotation_error(c2w[0, 1:, :3, :3], truth[0, 1:, :3, :3]).max() < 0.1, name
        assert angle_deg(c2w[0, 1:, :3, 3], truth[0, 1:, :3, 3]).max() < 0.1, name
        assert c2w[0, 1, :3, 3].norm() == pytest.approx(1.0)
        ratio = c2w[0, 2, :3, 3].norm() / (truth[0, 2, :3, 3].norm() / truth[0, 1, :3, 3].norm())
        assert ratio == pytest.approx(1.0, abs=1e-3), name
        assert torch.equal(c2w[0, 0], torch.eye(4, dtype=c2w.dtype))
        depth0 = batch.depth[:, 0].flatten(1)  # (1, H W)
        scaled = bp.cameras_from_flows(forward, backward, batch.K[:, 0], depth0)
        assert torch.allclose(scaled[0, 1:, :3, 3], truth[0, 1:, :3, 3], atol=1e-3), name


def synthetic_matches(n=300, seed=0, noise=0.0, outliers=0.0):
    """Random points in front of two cameras: rays x0, x1 (1, n, 3) of the true (R, t), unit t."""
    g = torch.Generator().manual_seed(seed)
    X = torch.cat([torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 - 2,
                   torch.rand(n, 1, generator=g, dtype=torch.float64) * 6 + 3], -1)
    R = bp.axis_angle_rotation(torch.tensor([0.05, -0.12, 0.03], dtype=torch.float64))
    t = torch.nn.functional.normalize(torch.tensor([0.7, 0.1, 0.2], dtype=torch.float64), dim=0)
    X1 = X @ R.T + t
    x0, x1 = X / X[:, 2:], X1 / X1[:, 2:]
    x1 = x1 + noise * torch.cat([torch.randn(n, 2, generator=g, dtype=torch.float64),
                                 torch.zeros(n, 1, dtype=torch.float64)], -1)
    wrong = torch.rand(n, generator=g) < outliers
    x1[wrong, :2] += torch.rand(int(wrong.sum()), 2, generator=g, dtype=torch.float64) * 0.3 - 0.15
    return x0[None], x1[None], R[None], t[None]


def test_sampson_is_the_constraint_over_its_gradient_in_the_four_coordinates():
    """Sampson's distance, from its definition: the epipolar constraint f = x1^T E x0 over the
    norm of f's gradient in the matches' four image coordinates (u0, v0, u1, v1), the gradient
    taken by autograd; zero for exact matches."""
    x0, x1, R, t = synthetic_matches(n=50, noise=0.01)
    uv = torch.cat([x0[0, :, :2], x1[0, :, :2]], -1).requires_grad_(True)  # (M, 4)
    ones = torch.ones(len(uv), 1, dtype=uv.dtype)
    E = bp.skew(t[0]) @ R[0]
    f = (torch.cat([uv[:, 2:], ones], -1) @ E * torch.cat([uv[:, :2], ones], -1)).sum(-1)
    grad, = torch.autograd.grad(f.sum(), uv)  # row m: f_m's gradient (each f_m reads row m)
    expected = f.detach() / grad.norm(dim=-1)
    got = bp.sampson(R, t, x0.transpose(1, 2), x1.transpose(1, 2))[0]  # rays as columns
    assert torch.allclose(got, expected, rtol=1e-9, atol=1e-12)
    assert expected.abs().max() > 1e-3  # the noise puts the matches off their epipolar lines
    exact = synthetic_matches(n=50)
    assert bp.sampson(exact[2], exact[3], *(x.transpose(1, 2) for x in exact[:2])).abs().max() \
        < 1e-12


def test_eight_point_solves_exact_matches_and_the_refinement_resists_outliers():
    """Exact matches: the 8-point algorithm gives the true pose (the decomposition with the
    points in front). 10 % outliers: it is tens of degrees off, and the Cauchy-weighted
    Levenberg-Marquardt brings it back within a degree and never raises its own cost."""
    x0, x1, R, t = synthetic_matches()
    w = torch.ones(1, x0.shape[1], dtype=torch.float64)
    R8, t8 = bp.eight_point(x0, x1, w)
    assert torch.allclose(R8, R, atol=1e-8) and torch.allclose(t8, t, atol=1e-8)
    x0, x1, R, t = synthetic_matches(noise=0.002, outliers=0.1)
    R8, t8 = bp.eight_point(x0, x1, w)
    Rr, tr = bp.refine_pose(R8, t8, x0, x1, w, torch.tensor([0.005], dtype=torch.float64))
    err = lambda Ra, ta: (angle_deg(ta, t).item(), torch.linalg.matrix_norm(Ra - R).item())
    assert err(R8, t8)[0] > 10 and err(Rr, tr)[0] < 1.0  # degrees of the direction
    assert err(Rr, tr)[1] < 0.1 * err(R8, t8)[1]
    columns = x0.transpose(1, 2), x1.transpose(1, 2)  # (N, 3, M): sampson's layout
    cauchy = lambda Ra, ta: torch.log1p((bp.sampson(Ra, ta, *columns) / 0.005) ** 2).sum()
    assert cauchy(Rr, tr) <= cauchy(R8, t8)


def test_the_solvers_drop_only_matches_without_weight():
    """heaviest keeps, per row, every match above the floor (rows padded with their lightest),
    so a weighted sum over the matches is unchanged; and the refinement of a pair gives the same
    pose whether wrong matches of weight 0 are there or not, wherever they sit in the rows."""
    w = torch.tensor([[0.0, 2.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 3.0]], dtype=torch.float64)
    points = torch.arange(30, dtype=torch.float64).reshape(2, 5, 3)
    kept, (chosen,) = bp.heaviest(w, points)
    assert torch.equal(kept, torch.tensor([[2.0, 1.0], [3.0, 0.0]], dtype=torch.float64))
    assert torch.equal((kept[..., None] * chosen).sum(1), (w[..., None] * points).sum(1))
    x0, x1, R, t = synthetic_matches(noise=0.002)
    M = x0.shape[1]
    g = torch.Generator().manual_seed(2)
    junk = lambda: torch.cat([torch.rand(1, M, 2, generator=g, dtype=torch.float64) - 0.5,  # noqa
                              torch.ones(1, M, 1, dtype=torch.float64)], -1)
    order = torch.randperm(2 * M, generator=g)  # the matches and as many wrong ones, shuffled
    w = torch.cat([torch.ones(1, M), torch.zeros(1, M)], 1).double()[:, order]
    a0, a1 = (torch.cat([x, junk()], 1)[:, order] for x in (x0, x1))
    start = bp.axis_angle_rotation(torch.tensor([[0.0, 0.03, 0.0]], dtype=torch.float64)) @ R
    scale = torch.tensor([0.005], dtype=torch.float64)
    R_all, t_all = bp.refine_pose(start, t, a0, a1, w, scale)
    R_in, t_in = bp.refine_pose(start, t, x0, x1, torch.ones(1, M, dtype=torch.float64), scale)
    assert torch.allclose(R_all, R_in, atol=1e-9) and torch.allclose(t_all, t_in, atol=1e-9)
    assert ev.rotation_error(R_in, R) < 0.2


def test_registration_recovers_a_view_from_known_points_despite_outliers():
    """register_view, from a start 3 degrees and 20 % of the distance off, brings a view's pose
    back to within 0.1 degree and 1 % from noisy projections of known points, 10 % of them
    wrong by about 6 degrees."""
    x0, _, R, t = synthetic_matches()
    X = x0 * torch.linspace(3, 9, x0.shape[1], dtype=torch.float64)[None, :, None]  # (1, M, 3)
    x1 = (X @ R.transpose(1, 2) + t[:, None])  # the true projections, then noise and outliers
    x1 = x1 / x1[..., 2:]
    g = torch.Generator().manual_seed(1)
    x1[..., :2] += 0.001 * torch.randn(x1[..., :2].shape, generator=g, dtype=torch.float64)
    wrong = torch.rand(x1.shape[1], generator=g) < 0.1
    x1[:, wrong, :2] += 0.1
    w = torch.ones(1, X.shape[1], dtype=torch.float64)
    R0 = bp.axis_angle_rotation(torch.tensor([[0.0, 0.05, 0.02]], dtype=torch.float64)) @ R
    R1, t1 = bp.register_view(R0, 1.2 * t, X, x1, w, torch.tensor([0.002], dtype=torch.float64))
    assert ev.rotation_error(R1, R) < 0.1 and (t1 - t).norm() < 0.01 * t.norm()


def test_cheirality_picks_the_true_pose_among_the_four_of_an_essential_matrix():
    """The Sampson distance cannot tell the four poses of E = [t]_x R up to sign apart: (R, -t)
    and the twisted pair (R rotated half a turn about t, with t or -t). Whichever of them the
    refinement ends at, decompose_essential gives back the pose with the points in front."""
    x0, x1, R, t = synthetic_matches(noise=0.002)
    w = torch.ones(1, x0.shape[1], dtype=torch.float64)
    twisted = bp.axis_angle_rotation(torch.pi * t) @ R  # (1, 3, 3)
    for Ra, ta in ((R, t), (R, -t), (twisted, t), (twisted, -t)):
        z0, z1 = bp.depths_in_both(Ra, ta, x0, x1)
        assert ((z0 > 0) & (z1 > 0)).all() == (Ra is R and ta is t)
        Rd, td = bp.decompose_essential(bp.skew(ta) @ Ra, x0, x1, w)
        assert torch.allclose(Rd, R, atol=1e-8) and torch.allclose(td, t, atol=1e-8)


def test_warp_inside_and_consistency_follow_a_known_shift():
    """A flow of (+2, -1) px reads image(x + 2, y - 1); matches leaving the image are outside;
    a flow and its negative are consistent where both stay inside, a flow and itself are not."""
    image = torch.rand(1, 3, 16, 24, generator=torch.Generator().manual_seed(0))
    flow = torch.tensor([2.0, -1.0]).view(1, 2, 1, 1).expand(1, 2, 16, 24).contiguous()
    out = bp.warp(image, flow)
    assert torch.allclose(out[..., 1:, :-2], image[..., :-1, 2:], atol=1e-6)
    keep = bp.inside(flow)[0]
    assert keep[1:, :-2].all() and not keep[0].any() and not keep[:, -1].any()
    both = bp.consistent(flow, -flow)[0]
    assert both[2:-2, 3:-3].all() and not bp.consistent(flow, flow).any()


def test_local_correlation_peaks_at_the_shift():
    """Features of b that are a's moved by (dy, dx) correlate best at that shift (row-major)."""
    fa = torch.randn(1, 64, 20, 20, generator=torch.Generator().manual_seed(0))
    for dy, dx in [(1, -2), (-3, 3), (0, 0)]:
        fb = torch.roll(fa, (dy, dx), (-2, -1))  # fb(x + d) = fa(x)
        cost = bp.local_correlation(fa, fb, 3)  # (1, 49, 20, 20)
        assert (cost[0, :, 5:15, 5:15].argmax(0) == (dy + 3) * 7 + (dx + 3)).all()


def test_flow_loss_prefers_the_true_shift_and_teaches_the_flow_network():
    """The photometric term is 0 for an image and itself, and lower at a pair's true flow than at
    none; second differences of an affine flow are 0. Its gradient reaches every weight of the
    flow network, and a few steps on one pair lower it."""
    g = torch.Generator().manual_seed(0)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 40, 40, generator=g), 3, 1)
    a, b = base[..., 2:34, 2:34], base[..., 2:34, 4:36]  # b(x) = a(x + 2): flow a -> b is -2
    assert bp.ssim_l1(a, a).abs().max() < 1e-6
    shift = torch.tensor([-2.0, 0.0]).view(1, 2, 1, 1).expand(1, 2, 32, 32)
    assert bp.ssim_l1(a, bp.warp(b, shift))[..., 4:-4, 4:-4].mean() < 1e-6
    assert bp.ssim_l1(a, b).mean() > 0.01
    ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    assert bp.smoothness(torch.stack([0.1 * xs + ys, -0.3 * ys])[None], a) < 1e-5
    torch.manual_seed(0)
    net = bp.FlowNet()
    pair = torch.stack([a, b], 1)  # (1, 2, 3, 32, 32)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for step in range(15):
        loss, _ = bp.flow_loss(net, pair)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.9 * losses[0], losses


def test_induced_flow_of_a_sideways_step_is_focal_times_step_over_depth():
    """A camera 0.5 to the right of view 0, all points 4 deep, focal 10 px: every pixel moves
    10 x 0.5 / 4 = 1.25 px to the left and none up or down, and stays 4 deep."""
    K = render.intrinsics(*torch.tensor([10.0, 10.0, 4.0, 3.0]).split(1))  # (1, 3, 3)
    points = lift_depth(torch.full((1, 1, 6, 8), 4.0), K[:, None], torch.eye(4)[None, None])
    c2w = torch.eye(4)[None].clone()
    c2w[0, 0, 3] = 0.5
    flow, z = bp.induced_flow(points[:, 0], K, c2w)
    assert torch.allclose(flow[:, 0], torch.tensor(-1.25)) and flow[:, 1].abs().max() < 1e-6
    assert torch.allclose(z, torch.tensor(4.0))


def two_planes(wrong=None):
    """A step of 0.5 sideways between two cameras (focal 10 px, 8 x 16 pixels) before two
    fronto-parallel planes, the left half of the image 2 deep, the right half 8: the true flows
    both ways (each pixel moves 10 x 0.5 / z px), and the context depth with one half 10 % too
    far (wrong "near" or "far"). -> flows, depth (1, 2, 8, 16), K (1, 2, 3, 3), c2w (1, 2, 4, 4)."""
    K = render.intrinsics(*torch.tensor([10.0, 10.0, 8.0, 4.0]).split(1))  # (1, 3, 3)
    K = K[:, None].expand(1, 2, 3, 3)
    c2w = torch.eye(4).repeat(1, 2, 1, 1)
    c2w[0, 1, 0, 3] = 0.5
    u = torch.arange(16.0) + 0.5
    z0 = torch.where(u < 8, 2.0, 8.0).expand(8, 16)  # view 0's columns
    z1 = torch.where(u + 2.5 < 8, 2.0, 8.0).expand(8, 16)  # the same planes seen from view 1
    flow = lambda z, sign: torch.stack([sign * 5.0 / z, torch.zeros_like(z)])[None, None]  # noqa
    flows = flow(z0, -1.0), flow(z1, 1.0)  # (1, 1, 2, 8, 16) each: 0 -> 1 and 1 -> 0
    depth = torch.stack([z0, z1])[None]  # (1, 2, 8, 16)
    if wrong:
        half = (depth < 5) if wrong == "near" else (depth > 5)
        depth = torch.where(half, 1.1 * depth, depth)
    return flows, depth, K, c2w


def test_the_log_depth_term_weighs_far_points_as_much_as_near_ones():
    """flow_per_log_depth is the flow's change per unit of log depth: 10 x 0.5 / z px for the
    sideways step (within the 1 % finite difference). A depth 10 % too far costs each pixel of the
    near plane 4 times the pixels it costs one of the far plane (their flows differ 4 times),
    and in units of log depth (--flow-depth-log true) the same: the ratio of the two halves'
    costs in pixels is 4 times their ratio in log depth (the halves keep different numbers of
    pixels, since the near one's flow takes more of them out of the image). The true depth costs
    nothing."""
    flows, depth, K, c2w = two_planes()
    points = lift_depth(depth, K, c2w)  # (1, 2, 8, 16, 3)
    induced, _ = bp.induced_flow(points.flatten(0, 1), K[:, [1, 0]].flatten(0, 1),
                                 c2w[:, [1, 0]].flatten(0, 1))
    per_log = bp.flow_per_log_depth(depth, K, c2w, [1, 0], induced)  # (2, 8, 16)
    assert torch.allclose(per_log, 5.0 / depth[0], rtol=0.01)
    loss = lambda wrong, log: bp.flow_depth_loss(flows, two_planes(wrong)[1], K, c2w,  # noqa
                                                 log_depth=log).item()
    in_pixels = loss("near", False) / loss("far", False)
    in_log_depth = loss("near", True) / loss("far", True)
    assert in_pixels / in_log_depth == pytest.approx(4.0, rel=0.05)
    assert loss(None, True) < 0.01 < loss("far", True)


def true_view0_flows(batch):
    """flow_loss's flows as the true depth and cameras imply them (true_flow): forward from view 0
    to every view v >= 1 and backward, each (B, V - 1, 2, H, W)."""
    V = batch.images.shape[1]
    return (torch.stack([true_flow(batch, 0, v) for v in range(1, V)], 1),
            torch.stack([true_flow(batch, v, 0) for v in range(1, V)], 1))


@pytest.mark.parametrize("n_context", [2, 3])
def test_flow_depth_loss_vanishes_at_the_true_depth_and_pulls_a_wrong_one_back(n_context):
    """With the true flows and cameras the induced-flow term is about 0 at the true depth; at the
    depth 1.5 times too far it is over a pixel, and at a depth halfway to a constant its gradient
    points back to the truth; it never pulls on the depth's scale as a whole, unless given a
    middle, towards which it then pulls the scale with (log ratio)^2. With 3 context views the
    third is paired with view 0, through flow_loss's backward flow."""
    ds = data.ProceduralDataset("val", kind="room", n_scenes=1)
    name, entry = next(iter(data.make_eval_index(ds, (10,), 1).items()))
    batch = data.make_batch([ds.scene(ds.find(name), entry["context"] + entry["target"])],
                            n_context)
    flows = true_view0_flows(batch)
    loss = lambda d, middle=None: bp.flow_depth_loss(flows, d, batch.K, batch.c2w,  # noqa: E731
                                                     middle)
    truth = batch.depth[:, :n_context]  # (1, Vc, H, W)
    assert loss(truth) < 0.005
    assert loss(1.5 * truth) > 1.0
    last_wrong = torch.cat([truth[:, :-1], 1.5 * truth[:, -1:]], 1)  # only the last view's
    assert loss(last_wrong) > 0.3  # its pixels are a third or a half of those the term holds
    cosine = lambda a, b: (a * b).sum() / (a.norm() * b.norm())  # noqa: E731
    for wrong in (1.5 * truth, (truth + truth.mean()) / 2):  # too far; halfway to a constant
        wrong.requires_grad_()
        loss(wrong).backward()
        assert abs(cosine(wrong.grad, wrong)) < 1e-4  # no pull on the scale as a whole
    assert cosine(wrong.grad, wrong - truth) > 0.3  # halfway: a step down goes back to the truth
    wrong = truth.clone().requires_grad_()
    held = loss(wrong, middle=2 * truth.log().mean().exp().item())  # twice its geometric mean
    held.backward()
    assert held.item() == pytest.approx(math.log(2) ** 2, abs=0.005)
    assert (wrong.grad * wrong).sum() < 0  # a step down the gradient scales the depth up


def test_warp_depth_loss_is_least_at_the_true_depth_and_pulls_only_on_its_shape():
    """With the true cameras, the inverse warp's L1 is lowest at the true depth: a constant map, a
    depth 1.5 times too far and a noisy one cost more. Its gradient never scales the depth as a
    whole (cosine with the depth 0), nor reaches the cameras. The target view given twice leaves
    it as it was, and a target whose camera looks away leaves it as with no target (the per-pixel
    minimum; pixels that no other view sees are left out)."""
    ds = data.ProceduralDataset("val", kind="room", n_scenes=2)
    scenes = [ds.scene(i, [0, 10, 5]) for i in range(2)]
    batch = data.make_batch(scenes, 2)
    truth = batch.depth[:, :2]  # (2, 2, H, W)
    loss = lambda d, images=batch.images, c2w=batch.c2w, K=batch.K: bp.warp_depth_loss(  # noqa
        images, d, K, c2w)
    noisy = truth * torch.exp(0.2 * torch.randn(truth.shape,
                                                generator=torch.Generator().manual_seed(0)))
    at_truth = loss(truth).item()
    for wrong in (torch.full_like(truth, truth.median().item()), 1.5 * truth, noisy):
        assert loss(wrong).item() > 1.3 * at_truth
    wrong = noisy.clone().requires_grad_()
    c2w = batch.c2w.clone().requires_grad_()
    loss(wrong, c2w=c2w).backward()
    cosine = (wrong.grad * wrong).sum() / (wrong.grad.norm() * wrong.norm())
    assert abs(cosine) < 1e-4 and c2w.grad is None and wrong.grad.abs().sum() > 0
    copy = [0, 1, 2, 2]  # the target twice, image and camera: the minimum of the same errors
    assert loss(truth, batch.images[:, copy], batch.c2w[:, copy], batch.K[:, copy]).item() == \
        pytest.approx(at_truth, rel=1e-5)
    two_views = loss(truth, images=batch.images[:, :2]).item()
    away = batch.c2w.clone()
    away[:, 2, :3, :3] = -away[:, 2, :3, :3] @ torch.diag(torch.tensor([1.0, -1.0, 1.0]))
    away[:, 2, :3, 3] += 100.0  # far off and facing away: it sees none of the context pixels
    assert loss(truth, c2w=away).item() == pytest.approx(two_views, rel=1e-5)


@pytest.mark.parametrize("n_context,from_depth", [(2, False), (3, False), (2, True)])
def test_flow_cameras_replace_the_camera_heads_and_keep_targets_out_of_the_context(n_context,
                                                                                   from_depth):
    """With flow_cameras the model's cameras are flow_cameras' (the Gaussians lifted with them),
    at the fixed baseline or at the scale of view 0's depth, and new target images leave every
    context output, cameras included, as it was."""
    model = make_model(context_baseline=0.5, flow_cameras=True, flow_scale_from_depth=from_depth)
    x = images(V=4)
    K = render.intrinsics(*torch.tensor([40.0, 40.0, W / 2, H / 2]).split(1)).expand(2, 4, 3, 3)
    with torch.no_grad():
        a = model(x, n_context, K)
        if from_depth:
            expected = bp.flow_cameras(model.flow, x, a.K, a.depth[:, 0])
            assert not torch.allclose(expected, bp.flow_cameras(model.flow, x, a.K))
        else:
            expected = bp.normalise_baseline(bp.flow_cameras(model.flow, x, a.K), n_context, 0.5)
        y = x.clone()
        y[:, n_context:] = torch.rand_like(y[:, n_context:])
        b = model(y, n_context, K)
    assert torch.allclose(a.c2w, expected)
    lifted = lift_depth(a.depth, a.K[:, :n_context], a.c2w[:, :n_context]).flatten(1, 3)
    assert torch.allclose(a.means, lifted)
    for name in ("depth", "means", "scales", "opacities", "sh"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(a.c2w[:, :n_context], b.c2w[:, :n_context])
    baseline = a.c2w[:, 1, :3, 3].norm(dim=-1).min()  # the scale, fixed or the depth's
    assert (a.c2w[:, n_context:] - b.c2w[:, n_context:]).abs().max() > 1e-5 * baseline  # teeth
