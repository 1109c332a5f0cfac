"""Tests of eval.py: metrics against independent references, pose-error invariances, the .ply
round trip, pictures, the command line's errors and an end-to-end run.

    python -m pytest tests/test_eval.py -q
"""
import dataclasses
import json
import math

import imageio.v3 as iio
import numpy as np
import pytest
import torch

import data
import eval as ev
import nas3r
import render
import train

# ----------------------------------------------------------------------------- helpers


def gaussian_kernel_2d(size=11, sigma=1.5):
    """The 2D SSIM window written out directly (outer product of normalised 1D Gaussians)."""
    x = np.arange(size) - (size - 1) / 2
    g = np.exp(-x**2 / (2 * sigma**2))
    g /= g.sum()
    return np.outer(g, g)


def ssim_reference(a, b, size=11, sigma=1.5):
    """skimage's Gaussian SSIM by direct loops: one weighted window per interior pixel, per channel,
    the map averaged over the pixels whose window fits (skimage's border crop) and channels."""
    w = gaussian_kernel_2d(size, sigma)
    c1, c2 = 0.01**2, 0.03**2
    values = []
    for x, y in zip(a, b):  # channels
        for i in range(x.shape[0] - size + 1):
            for j in range(x.shape[1] - size + 1):
                px, py = x[i : i + size, j : j + size], y[i : i + size, j : j + size]
                mx, my = (w * px).sum(), (w * py).sum()
                vx, vy = (w * px * px).sum() - mx**2, (w * py * py).sum() - my**2
                cov = (w * px * py).sum() - mx * my
                values.append((2 * mx * my + c1) * (2 * cov + c2)
                              / ((mx**2 + my**2 + c1) * (vx + vy + c2)))
    return float(np.mean(values))


def random_rotation(gen, dtype=torch.float64):
    return render.quat_to_rotmat(torch.randn(4, generator=gen, dtype=dtype))


def random_rigid(gen, n=None, dtype=torch.float64):
    shape = () if n is None else (n,)
    T = torch.eye(4, dtype=dtype).repeat(*shape, 1, 1)
    T[..., :3, :3] = render.quat_to_rotmat(torch.randn(*shape, 4, generator=gen, dtype=dtype))
    T[..., :3, 3] = torch.randn(*shape, 3, generator=gen, dtype=dtype)
    return T


def axis_angle(axis, degrees, dtype=torch.float64):
    """Rotation matrix by Rodrigues' formula, written independently of quaternions."""
    k = torch.tensor(axis, dtype=dtype)
    k = k / k.norm()
    Kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=dtype)
    a = math.radians(degrees)
    return torch.eye(3, dtype=dtype) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx


# ----------------------------------------------------------------------------- PSNR and SSIM


def test_psnr_known_cases():
    gen = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, 16, 20, generator=gen, dtype=torch.float64) * 0.8
    assert torch.isinf(ev.psnr(img, img)).all()
    # constant offset d: MSE = d^2, PSNR = -20 log10(d)
    torch.testing.assert_close(ev.psnr(img + 0.1, img), torch.full((2,), 20.0, dtype=torch.float64))
    # offset in one channel only: MSE = d^2 / 3
    one = img.clone()
    one[:, 1] += 0.1
    expected = -10 * math.log10(0.01 / 3)
    torch.testing.assert_close(ev.psnr(one, img), torch.full((2,), expected, dtype=torch.float64))
    # an image shifted by one pixel, against numpy
    shifted = torch.roll(img, 1, dims=-1)
    mse = ((shifted.numpy() - img.numpy()) ** 2).reshape(2, -1).mean(1)
    np.testing.assert_allclose(ev.psnr(shifted, img).numpy(), -10 * np.log10(mse), rtol=1e-12)


def test_ssim_identical_and_constant_images():
    gen = torch.Generator().manual_seed(1)
    img = torch.rand(3, 15, 13, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(ev.ssim(img, img), torch.tensor(1.0, dtype=torch.float64))
    # two constant images a, b: no variance, SSIM = (2ab + C1) / (a^2 + b^2 + C1) exactly
    a, b = 0.3, 0.7
    value = ev.ssim(torch.full((3, 12, 12), a, dtype=torch.float64),
                    torch.full((3, 12, 12), b, dtype=torch.float64))
    c1 = 0.01**2
    assert value.item() == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), rel=1e-12)


@pytest.mark.parametrize("case", ["offset", "shift", "one_channel", "noise"])
def test_ssim_matches_direct_loops(case):
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(3, 16, 14, generator=gen, dtype=torch.float64)
    noise = 0.1 * torch.randn(3, 16, 14, generator=gen, dtype=torch.float64)
    y = {"offset": x + 0.05, "shift": torch.roll(x, 2, dims=-2),
         "one_channel": torch.cat([x[:1] * 0.5, x[1:]]), "noise": (x + noise).clamp(0, 1)}[case]
    assert ev.ssim(x, y).item() == pytest.approx(ssim_reference(x.numpy(), y.numpy()), rel=1e-10)


def test_ssim_batches_like_single_images():
    gen = torch.Generator().manual_seed(3)
    x, y = torch.rand(2, 2, 3, 12, 12, generator=gen), torch.rand(2, 2, 3, 12, 12, generator=gen)
    batched = ev.ssim(x, y)
    assert batched.shape == (2, 2)
    torch.testing.assert_close(batched[1, 0], ev.ssim(x[1, 0], y[1, 0]))


def test_image_metrics_reject_bad_shapes():
    with pytest.raises(ValueError, match="same shape|one shape"):
        ev.psnr(torch.zeros(3, 8, 8), torch.zeros(3, 8, 9))
    with pytest.raises(ValueError, match=">= 11"):
        ev.ssim(torch.zeros(3, 10, 10), torch.zeros(3, 10, 10))


# ----------------------------------------------------------------------------- LPIPS


@pytest.fixture(scope="module")
def lpips_files(tmp_path_factory):
    """Random weights written in torchvision's VGG16 format and in the lpips package's format."""
    folder = tmp_path_factory.mktemp("lpips")
    torch.manual_seed(0)
    features = train.vgg16_features()
    vgg = {f"features.{k}": v for k, v in features.state_dict().items()}
    vgg["classifier.0.weight"] = torch.zeros(4, 4)  # torchvision files carry the classifier too
    lin = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1)
           for i, c in enumerate(train.LPIPS_CHANNELS)}
    torch.save(vgg, folder / train.VGG16_FILE)
    torch.save(lin, folder / "vgg.pth")
    return folder


def test_lpips_loads_both_formats_and_behaves_like_a_distance(lpips_files):
    lp = train.LPIPS.load(lpips_files / train.VGG16_FILE, lpips_files / "vgg.pth")
    assert lp is not None and not any(p.requires_grad for p in lp.parameters())
    gen = torch.Generator().manual_seed(4)
    x, y = torch.rand(2, 3, 3, 16, 16, generator=gen), torch.rand(2, 3, 3, 16, 16, generator=gen)
    d, d_swapped, d_same = lp(torch.stack([x, y, x]), torch.stack([y, x, x]))  # (2, 3) each
    assert d.shape == (2, 3) and torch.isfinite(d).all() and (d > 0).all()
    torch.testing.assert_close(d_swapped, d)
    torch.testing.assert_close(d_same, torch.zeros(2, 3))
    # a folder holding both files loads the same weights
    from_folder = train.LPIPS.load(lpips_files).state_dict()
    assert all(torch.equal(v, from_folder[k]) for k, v in lp.state_dict().items())


def test_lpips_first_tap_matches_direct_computation(lpips_files):
    """With only the first lin layer non-zero, LPIPS is the spatial mean of w . (unit f(x) - unit
    f(y))^2 at relu1_2, f written out here with two convolutions on the LPIPS-scaled input."""
    lp = train.LPIPS.load(lpips_files)
    for lin in lp.lins[1:]:
        lin.weight.zero_()
    gen = torch.Generator().manual_seed(5)
    x, y = torch.rand(1, 3, 20, 24, generator=gen), torch.rand(1, 3, 20, 24, generator=gen)
    conv0, conv2 = lp.features[0], lp.features[2]
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def unit_relu1_2(img):
        f = torch.relu(conv2(torch.relu(conv0(((2 * img - 1) - shift) / scale))))
        return f / (f.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)

    diff = (unit_relu1_2(x) - unit_relu1_2(y)) ** 2  # (1, 64, H, W)
    expected = (diff * lp.lins[0].weight).sum(1).mean()
    torch.testing.assert_close(lp(x, y)[0], expected, rtol=1e-5, atol=1e-7)


def test_lpips_gradient_is_finite_on_black_images(lpips_files):
    lp = train.LPIPS.load(lpips_files)
    x = torch.zeros(1, 3, 16, 16, requires_grad=True)
    y = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(6))
    lp(x, y).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_lpips_weights_from_torch_home_or_unavailable(lpips_files, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    vgg, lin, reason = train.find_lpips_weights()
    if lin is None:  # no installed lpips package either: both reported missing
        assert train.LPIPS.load() is None and "VGG16" in reason and "lin" in reason
        assert str(tmp_path) in reason
    checkpoints = tmp_path / "hub" / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / train.VGG16_FILE).write_bytes((lpips_files / train.VGG16_FILE).read_bytes())
    (checkpoints / train.LPIPS_LIN_FILE).write_bytes((lpips_files / "vgg.pth").read_bytes())
    vgg, lin, reason = train.find_lpips_weights()
    assert reason == "" and vgg == checkpoints / train.VGG16_FILE
    assert isinstance(train.LPIPS.load(), train.LPIPS)
    with pytest.raises(FileNotFoundError, match="--lpips-lin"):
        train.find_lpips_weights(lin_path=tmp_path / "absent.pth")


# ----------------------------------------------------------------------------- pose metrics


def test_rotation_and_translation_errors_of_known_poses():
    R = axis_angle([1, 2, 3], 17.0)
    assert ev.rotation_error(R, torch.eye(3, dtype=R.dtype)).item() == pytest.approx(17.0, abs=1e-9)
    t = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0, 0, 0]])
    t_gt = torch.tensor([[-2.0, 0, 0], [0, 3.0, 0], [1.0, 1.0, 0], [1.0, 0, 0]])
    # opposite sign folds to 0; perpendicular 90; 45 degrees; zero translation scores 90
    np.testing.assert_allclose(ev.translation_error(t, t_gt).numpy(), [0, 90, 45, 90], atol=1e-9)


def test_pose_auc_closed_forms():
    assert ev.pose_auc(torch.zeros(7)) == pytest.approx([100, 100, 100])
    # half the errors zero, half beyond every threshold: recall 0.5 throughout
    assert ev.pose_auc([0, 0, 50, 90]) == pytest.approx([50, 50, 50])
    # all N errors equal to c < T: area (T - c + c / (2N)) / T
    N, c = 4, 3.0
    expected = [(T - c + c / (2 * N)) / T * 100 for T in (5, 10, 20)]
    assert ev.pose_auc([c] * N) == pytest.approx(expected)
    # errors uniform on a grid, T i / N for i = 1..N: a straight ramp that stops before T
    N, T = 10, 20.0
    ramp = (T * (N - 1) / N) * ((N - 1) / N) / 2 + (T / N) * ((N - 1) / N)
    grid = [T * i / N for i in range(1, N + 1)]
    assert ev.pose_auc(grid, thresholds=(T,)) == pytest.approx([ramp / T * 100])
    assert ev.pose_auc([float("nan"), 0.0]) == pytest.approx([50, 50, 50])  # NaN is a failure


def scale_translations(c2w, s):
    scaled = c2w.clone()
    scaled[..., :3, 3] *= s
    return scaled


def test_pose_errors_are_invariant_to_scale_and_rigid_transforms():
    gen = torch.Generator().manual_seed(7)
    gt, pred = random_rigid(gen, 3), random_rigid(gen, 3)  # (V, 4, 4), unrelated trajectories
    base = ev.pose_errors(pred, gt)
    assert base["rot"].item() > 1 and base["trans"].item() > 1
    G, H = random_rigid(gen), random_rigid(gen)  # a rigid transform of each whole trajectory
    changed = [(scale_translations(pred, 3.7), gt), (pred, scale_translations(gt, 0.2)),
               (G @ pred, H @ gt)]
    for p, g in changed:
        other = ev.pose_errors(p, g)
        for key in ("rot", "trans", "pose"):
            torch.testing.assert_close(other[key], base[key])
    assert ev.pose_errors(G @ gt, gt)["pose"].item() < 1e-5


def test_pose_prior_direction():
    c2w = torch.eye(4, dtype=torch.float64).repeat(3, 2, 1, 1)  # (S, 2, 4, 4)
    c2w[:, 1, :3, 3] = torch.tensor([[0, 0, 2.0], [0, 0, 5.0], [1.0, 0, 1.0]])
    expected = torch.tensor([math.sqrt(0.5), 0, 2 + math.sqrt(0.5)], dtype=torch.float64)
    torch.testing.assert_close(ev.mean_translation_direction(c2w), expected / expected.norm())
    prior = ev.prior_c2w(expected / expected.norm(), c2w)
    assert prior.shape == (2, 4, 4) and torch.equal(prior[0], torch.eye(4, dtype=torch.float64))


# ----------------------------------------------------------------------------- depth metrics


def test_depth_metrics_median_scaling():
    gen = torch.Generator().manual_seed(8)
    gt = 1 + 4 * torch.rand(2, 9, 11, generator=gen, dtype=torch.float64)
    abs_rel, tau = ev.depth_metrics(3.7 * gt, gt)
    torch.testing.assert_close(abs_rel, torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(tau, torch.full((2,), 100.0, dtype=torch.float64))
    # invalid ground truth (0, inf) is ignored whatever the prediction there
    bad = gt.clone()
    bad[:, 0, :] = 0
    bad[:, 1, 0] = float("inf")
    pred = 2 * gt
    pred[:, 0], pred[:, 1, 0] = 1e6, 1e6
    abs_rel, tau = ev.depth_metrics(pred, bad)
    assert abs_rel.abs().max() < 1e-12 and (tau == 100).all()


def test_depth_metrics_against_numpy():
    gen = torch.Generator().manual_seed(9)
    gt = 1 + 4 * torch.rand(9, 11, generator=gen, dtype=torch.float64)
    pred = gt * (1 + 0.6 * torch.rand(9, 11, generator=gen, dtype=torch.float64))
    g, p = gt.numpy().ravel(), pred.numpy().ravel()
    p = p * np.sort(g)[(len(g) - 1) // 2] / np.sort(p)[(len(p) - 1) // 2]  # lower median, as torch
    abs_rel, tau = ev.depth_metrics(pred, gt)
    assert abs_rel.item() == pytest.approx(np.mean(np.abs(p - g) / g), rel=1e-12)
    assert tau.item() == pytest.approx(100 * np.mean(np.maximum(p / g, g / p) < 1.25), rel=1e-12)
    # the constant baseline: any constant becomes median(gt)
    const, _ = ev.depth_metrics(torch.full_like(gt, 7.0), gt)
    m = np.sort(g)[(len(g) - 1) // 2]
    assert const.item() == pytest.approx(np.mean(np.abs(m - g) / g), rel=1e-12)


# ----------------------------------------------------------------------------- cameras


def test_rotmat_to_quat_round_trip_including_half_turns():
    gen = torch.Generator().manual_seed(10)
    q = torch.randn(64, 4, generator=gen, dtype=torch.float64)
    # half turns, where the trace-based formula alone would divide by zero
    q[:4] = torch.tensor([[0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0], [0, 1.0, 1.0, 0]])
    R = render.quat_to_rotmat(q)
    torch.testing.assert_close(render.quat_to_rotmat(ev.rotmat_to_quat(R)), R)


def test_interpolated_path_visits_the_cameras_and_is_smooth():
    gen = torch.Generator().manual_seed(11)
    c2w = random_rigid(gen, 2)
    path = ev.interpolate_cameras(c2w, 20)  # there (u = 0.5) and back
    assert path.shape == (20, 4, 4)
    torch.testing.assert_close(path[0], c2w[0])
    torch.testing.assert_close(path[10], c2w[1])
    R = path[:, :3, :3]
    eye = torch.eye(3, dtype=R.dtype).expand(20, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye)
    step = ev.rotation_error(R[1:], R[:-1])  # no jumps between frames
    total = ev.rotation_error(c2w[0, :3, :3], c2w[1, :3, :3])
    assert step.max() <= total / 4


def test_align_trajectory_puts_first_cameras_together_at_the_right_scale():
    gen = torch.Generator().manual_seed(12)
    gt = random_rigid(gen, 3)
    pred = random_rigid(gen) @ gt.clone()
    pred[:, :3, 3] *= 0.3  # a similarity of the truth
    aligned = ev.align_trajectory(pred, gt)
    torch.testing.assert_close(aligned[0], gt[0])
    lengths = [(c[:, :3, 3] - c[:1, :3, 3]).norm(dim=-1).sum() for c in (aligned, gt)]
    torch.testing.assert_close(lengths[0], lengths[1])


# ----------------------------------------------------------------------------- exports


def random_gaussians(gen, N=50, M=16):
    return dict(means=torch.randn(N, 3, generator=gen),
                quats=torch.nn.functional.normalize(torch.randn(N, 4, generator=gen), dim=-1),
                scales=torch.rand(N, 3, generator=gen) * 0.1 + 1e-3,
                opacities=torch.rand(N, generator=gen) * 0.98 + 0.01,
                sh=torch.randn(N, M, 3, generator=gen))


def test_ply_round_trip_and_layout(tmp_path):
    gen = torch.Generator().manual_seed(13)
    g = random_gaussians(gen)
    path = tmp_path / "g.ply"
    ev.write_ply(path, **g)
    back = ev.read_ply(path)
    for key in g:
        torch.testing.assert_close(back[key], g[key], rtol=1e-5, atol=1e-6)
    # the raw layout, parsed independently: header, then 62 float32 per vertex
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n")
    lines = head.decode().splitlines()
    names = [line.split()[2] for line in lines if line.startswith("property float")]
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 50"]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:54] == [f"f_rest_{i}" for i in range(45)]
    assert names[54:] == ["opacity", "scale_0", "scale_1", "scale_2",
                          "rot_0", "rot_1", "rot_2", "rot_3"]
    table = np.frombuffer(body, dtype="<f4").reshape(50, 62)
    sh = g["sh"].numpy()
    np.testing.assert_allclose(table[:, 9], sh[:, 1, 0])  # f_rest_0: red, band 1
    np.testing.assert_allclose(table[:, 9 + 15], sh[:, 1, 1])  # f_rest_15: green starts
    o = g["opacities"].numpy()
    np.testing.assert_allclose(table[:, 54], np.log(o / (1 - o)), rtol=1e-5)
    np.testing.assert_allclose(table[:, 55:58], np.log(g["scales"].numpy()), rtol=1e-6)


def test_ply_drops_sh_bands_above_degree_3_and_keeps_degree_0(tmp_path):
    g = random_gaussians(torch.Generator().manual_seed(14), N=5, M=25)  # degree 4
    ev.write_ply(tmp_path / "g.ply", **g)
    back = ev.read_ply(tmp_path / "g.ply")
    torch.testing.assert_close(back["sh"], g["sh"][:, :16])
    ev.write_ply(tmp_path / "g0.ply", **{**g, "sh": g["sh"][:, :1]})  # no f_rest at all
    torch.testing.assert_close(ev.read_ply(tmp_path / "g0.ply")["sh"], g["sh"][:, :1])
    with pytest.raises(ValueError, match="quats"):
        ev.write_ply(tmp_path / "bad.ply", **{**g, "quats": g["quats"][:, :3]})


def test_transforms_json_is_opengl(tmp_path):
    gen = torch.Generator().manual_seed(15)
    c2w = random_rigid(gen, 2)
    f, c = torch.tensor([50.0, 60.0]), torch.tensor([32.0, 32.0])
    K = render.intrinsics(f, f, c, torch.tensor([24.0, 24.0]))  # (2, 3, 3)
    ev.write_transforms(tmp_path / "t.json", c2w, K, (48, 64))
    meta = json.loads((tmp_path / "t.json").read_text())
    gl = torch.tensor([f["transform_matrix"] for f in meta["frames"]], dtype=torch.float64)
    torch.testing.assert_close(gl[:, :3, 0], c2w[:, :3, 0])  # x right in both
    torch.testing.assert_close(gl[:, :3, 1:3], -c2w[:, :3, 1:3])  # y up, z backward
    torch.testing.assert_close(gl[:, :3, 3], c2w[:, :3, 3])
    assert (meta["w"], meta["h"], meta["fl_x"], meta["cx"]) == (64, 48, 50.0, 32.0)


# ----------------------------------------------------------------------------- pictures


def test_pictures_are_written(tmp_path):
    gen = torch.Generator().manual_seed(16)
    pred, target = torch.rand(2, 3, 32, 32, generator=gen), torch.rand(2, 3, 32, 32, generator=gen)
    strip = ev.error_strip(pred, target)
    assert strip.dtype == np.uint8 and strip.shape[0] >= 2 * 32
    assert strip.shape[1] == 3 * strip.shape[0] // 2  # 3 columns, 2 rows of square images
    iio.imwrite(tmp_path / "strip.png", strip)
    gt = 1 + torch.rand(2, 32, 32, generator=gen)
    ev.depth_figure(2 * gt, gt, pred, tmp_path / "depth.png")
    c2w = random_rigid(gen, 3, dtype=torch.float32)
    K = torch.tensor([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]]).expand(3, 3, 3)
    gt_c2w = random_rigid(gen, 3, dtype=torch.float32)
    ev.camera_figure(c2w, K, (32, 32), gt_c2w, tmp_path / "cams.png")
    ev.camera_figure(c2w, K, (32, 32), path=tmp_path / "cams_pred.png")
    for name in ("strip.png", "depth.png", "cams.png", "cams_pred.png"):
        image = iio.imread(tmp_path / name)
        assert image.shape[0] > 32 and image.std() > 0, name


def small_output(gen, N=200):
    """A NAS3ROutput of N Gaussians in front of two distinct cameras (32 x 32 pixels)."""
    c2w = torch.eye(4).repeat(1, 2, 1, 1)  # (1, 2, 4, 4)
    c2w[0, 1, :3, :3] = render.quat_to_rotmat(torch.tensor([0.99, 0.0, 0.1, 0.0]))
    c2w[0, 1, :3, 3] = torch.tensor([0.5, 0.0, 0.0])
    K = torch.tensor([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]]).expand(1, 2, 3, 3)
    return nas3r.NAS3ROutput(
        c2w=c2w, K=K, depth=torch.ones(1, 2, 32, 32),
        means=torch.randn(1, N, 3, generator=gen) * 0.5 + torch.tensor([0.0, 0.0, 3.0]),
        quats=torch.randn(1, N, 4, generator=gen), scales=torch.full((1, N, 3), 0.1),
        opacities=torch.full((1, N), 0.8), sh=torch.randn(1, N, 1, 3, generator=gen))


def test_flythrough_gif_has_moving_frames(tmp_path):
    ev.save_flythrough(tmp_path / "fly.gif", small_output(torch.Generator().manual_seed(17)), 2,
                       (32, 32), n_frames=6)
    frames = iio.imread(tmp_path / "fly.gif")
    assert frames.shape[0] == 6 and frames.std() > 0
    assert np.abs(frames[0].astype(float) - frames[3]).mean() > 1  # the camera moved


# ----------------------------------------------------------------------------- evaluate and the CLI


def test_bins_come_from_gaps_or_overlaps():
    assert ev.bin_label({"context": [3, 9], "target": [5]}) == "gap 6"
    assert ev.bin_label({"context": [0, 9], "target": [2], "gap": 4}) == "gap 4"
    labels = [ev.bin_label({"context": [0, 1], "target": [], "overlap": o})
              for o in (0.1, 0.3, 0.7, "large")]
    assert labels == ["overlap small", "overlap medium", "overlap large", "overlap large"]
    assert sorted(["gap 10", "gap 5", "gap 15"], key=ev._bin_key) == ["gap 5", "gap 10", "gap 15"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A randomly initialised tiny model at 32 x 32, saved like train.py saves it."""
    torch.manual_seed(0)
    config = dataclasses.replace(nas3r.PRESETS["tiny"], image_size=(32, 32))
    model = nas3r.NAS3R(config)
    path = tmp_path_factory.mktemp("run") / "ckpt.pt"
    torch.save({"model": model.state_dict(), "model_config": dataclasses.asdict(config),
                "tiny_scale_config": {}, "step": 0,
                "train_config": {"scene_kind": "room", "data": "procedural"}}, path)
    return path


def angle_deg(cos):
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def test_evaluate_numbers_against_direct_computation(checkpoint):
    """Every number of evaluate() for two scenes (run as one batch) recomputed here in numpy
    from the scenes and from the model's outputs of one scene at a time; the train mode comes
    back afterwards."""
    model, _ = ev.load_checkpoint(checkpoint, torch.device("cpu"))
    model.train()
    test = data.ProceduralDataset("test", kind="room", image_size=(32, 32), n_scenes=2)
    index = data.make_eval_index(test, gaps=(4, 6), n_targets=1)
    prior = torch.tensor([0.0, 0.6, 0.8])
    m = ev.evaluate(model, test, index, pose_prior=prior, batch_size=2)
    assert model.training and m["n_scenes"] == 2 and set(m["bins"]) == {"gap 4", "gap 6"}
    assert [r["name"] for r in m["scenes"]] == list(index)
    for (name, entry), record in zip(index.items(), m["scenes"]):
        assert record["frames"] == entry["context"] + entry["target"]
        scene = test.scene(test.find(name), entry["context"] + entry["target"])
        images, gt = scene.images.numpy(), scene.c2w.double().numpy()
        nc = len(entry["context"])
        # baseline NVS: the nearer context frame, copied
        near = min(range(nc), key=lambda c: abs(entry["context"][c] - entry["target"][0]))
        mse = np.mean((images[near] - images[nc]) ** 2)
        assert record["baseline"]["psnr"][0] == pytest.approx(-10 * np.log10(mse), rel=1e-5)
        # the relative GT pose of the last context view, and the prior's errors against it
        rel = np.linalg.inv(gt[0]) @ gt[nc - 1]
        R, t = rel[:3, :3], rel[:3, 3]
        rot = angle_deg((np.trace(R) - 1) / 2)
        e = angle_deg(float(prior.double().numpy() @ t / np.linalg.norm(t)))
        assert record["baseline"]["rot"] == pytest.approx(rot, abs=1e-4)  # float32 batch
        assert record["baseline"]["trans"] == pytest.approx(min(e, 180 - e), abs=1e-4)
        # the model's own pose and depth, from a forward pass here
        with torch.no_grad():
            out = model.eval()(scene.images[None], n_context=nc)
        model.train()
        pred = out.c2w[0].double().numpy()
        rel_pred = np.linalg.inv(pred[0]) @ pred[nc - 1]
        rot_model = angle_deg((np.trace(rel_pred[:3, :3].T @ R) - 1) / 2)
        assert record["network"]["rot"] == pytest.approx(rot_model, abs=1e-3)
        d, g = out.depth[0, 0].double().numpy().ravel(), scene.depth[0].double().numpy().ravel()
        d = d * np.sort(g)[(g.size - 1) // 2] / np.sort(d)[(d.size - 1) // 2]
        assert record["network"]["abs_rel"][0] == pytest.approx(np.mean(np.abs(d - g) / g), rel=1e-4)
        m_g = np.sort(g)[(g.size - 1) // 2]
        const = np.mean(np.abs(m_g - g) / g)
        assert record["baseline"]["abs_rel"][0] == pytest.approx(const, rel=1e-6)
    pose = [r["network"]["pose"] for r in m["scenes"]]
    assert m["network"]["auc@20"] == pytest.approx(ev.pose_auc(pose)[2])
    assert m["network"]["lpips"] is None and any("LPIPS unavailable" in n for n in m["notes"])


def test_cli_evaluates_procedural_scenes(checkpoint, tmp_path, capsys):
    out = tmp_path / "eval"
    ev.main(["--ckpt", str(checkpoint), "--out", str(out), "--n-scenes", "2", "--gaps", "4",
             "--n-targets", "1", "--prior-scenes", "6", "--n-figures", "1", "--gif-frames", "4"])
    printed = capsys.readouterr().out
    assert "PSNR (dB)" in printed and "nearest context image" in printed and "LPIPS" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_scenes"] == 2 and metrics["baseline"]["auc@20"] is not None
    assert math.isfinite(metrics["network"]["psnr"]) and len(metrics["pose_prior_direction"]) == 3
    scene_dir = out / "test-000000000"
    for name in ("strip.png", "depth.png", "cameras.png", "flythrough.gif", "gaussians.ply",
                 "transforms.json"):
        assert (scene_dir / name).stat().st_size > 0, name
    assert ev.read_ply(scene_dir / "gaussians.ply")["means"].shape == (2 * 32 * 32, 3)


def test_cli_val_split_and_the_bundle_adjustment_measure(checkpoint, tmp_path, capsys):
    """--split val evaluates the validation scenes; --bundle-adjust-steps adds the test-time
    measure as its own column beside the network's, which it leaves as it was (the same numbers
    as without it), moves the cameras, and names in the notes; a procedural split other than
    test / val is refused."""
    args = ["--ckpt", str(checkpoint), "--n-scenes", "2", "--gaps", "4", "--n-targets", "1",
            "--prior-scenes", "6", "--n-figures", "0", "--split", "val"]
    ev.main(args + ["--out", str(tmp_path / "plain")])
    ev.main(args + ["--bundle-adjust-steps", "4", "--out", str(tmp_path / "ba")])
    printed = capsys.readouterr().out
    plain, ba = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("plain", "ba"))
    assert [r["name"] for r in plain["scenes"]] == ["val-000000000", "val-000000001"]
    assert plain["measures"] == {} and set(ba["measures"]) == {"bundle adjustment"}
    assert ba["network"] == plain["network"] and ba["baseline"] == plain["baseline"]
    assert all(r["measures"]["bundle adjustment"]["rot"] != r["network"]["rot"]
               for r in ba["scenes"])
    assert any("bundle adjustment: a test-time tool" in n for n in ba["notes"])
    header = [line for line in printed.splitlines() if line.startswith("metric")][-1]
    assert header.split()[:3] == ["metric", "network", "bundle"]  # the network comes first
    with pytest.raises(ValueError, match="--split"):
        ev.main(args[:-2] + ["--split", "train", "--out", str(tmp_path / "x")])



def test_pair_pose_errors_score_every_pair_of_views():
    """Three views with only view 1 turned by 7 degrees: pairs (0, 1) and (1, 2) are 7 degrees
    off, (0, 2) exact; each pair equals pose_errors of those two views."""
    gen = torch.Generator().manual_seed(3)
    gt = random_rigid(gen, 3)  # (3, 4, 4)
    pred = gt.clone()
    turn = torch.eye(4, dtype=gt.dtype)
    turn[:3, :3] = axis_angle([0.0, 1.0, 0.0], 7.0)
    pred[1] = pred[1] @ turn
    errors = ev.pair_pose_errors(pred, gt)
    assert errors.shape == (3,)
    assert errors[0].item() == pytest.approx(7.0, abs=1e-6)
    assert errors[1].item() == pytest.approx(0.0, abs=1e-5)
    assert errors[2].item() == pytest.approx(7.0, abs=1e-6)
    assert errors[2] == ev.pose_errors(pred[[1, 2]], gt[[1, 2]])["pose"]


def test_many_view_index_and_all_pairs_auc(checkpoint, tmp_path, capsys):
    """--n-context 4: every entry has 4 sorted context frames, the outer two the gap apart, the
    targets strictly between and no frame twice; the table adds the AUC over all 6 pairs per
    scene, computed from the scenes' pair errors; two views print no such row; --n-context 11
    and --n-context with --index are refused by name."""
    test = data.ProceduralDataset("test", kind="room", image_size=(32, 32), n_scenes=3)
    index = data.make_eval_index(test, gaps=(8,), n_targets=2, n_context=4)
    for entry in index.values():
        frames = entry["context"] + entry["target"]
        assert len(entry["context"]) == 4 and entry["context"] == sorted(entry["context"])
        assert entry["context"][-1] - entry["context"][0] == 8 == entry["gap"]
        assert len(set(frames)) == 6
        assert all(entry["context"][0] < t < entry["context"][-1] for t in entry["target"])
    args = ["--ckpt", str(checkpoint), "--n-scenes", "3", "--gaps", "8", "--n-targets", "1",
            "--prior-scenes", "6", "--n-figures", "0"]
    ev.main(args + ["--n-context", "4", "--out", str(tmp_path / "four")])
    assert "pose AUC@20, all pairs" in capsys.readouterr().out
    m = json.loads((tmp_path / "four" / "metrics.json").read_text())
    pairs = [e for r in m["scenes"] for e in r["network"]["pair_pose"]]
    assert len(pairs) == 3 * 6 and len(m["scenes"][0]["frames"]) == 5
    assert m["network"]["pairs_auc@20"] == pytest.approx(ev.pose_auc(pairs)[2])
    assert m["baseline"]["pairs_auc@20"] is not None
    ev.main(args + ["--out", str(tmp_path / "two")])
    assert "pose AUC@20, all pairs" not in capsys.readouterr().out
    for bad, message in ((["--n-context", "11"], "--n-context: expected 2 to 10"),
                         (["--n-context", "3", "--index", "x.json"], "--n-context: the --index")):
        with pytest.raises(SystemExit):
            ev.main(args + bad)
        assert message in capsys.readouterr().err



def test_nas3r_i_end_to_end(tmp_path, capsys):
    """NAS3R-I: train.py --known-intrinsics true trains with the data's K, eval.py evaluates with
    it; the output focal is the given one, a different K changes the depth, and a folder of
    photos (no intrinsics) is refused by name without --fov and reconstructed with it, with the
    focal of that field of view (32 px / (2 tan 30 degrees) at 60)."""
    micro = ["--preset", "tiny_camera_head", "--correlation-radius", "0", "--context-baseline",
             "0", "--image-size", "32,32", "--enc-dim", "32", "--enc-heads", "2", "--enc-depth",
             "1", "--dec-dim", "32", "--dec-heads", "2", "--dpt-hooks", "0,1,1,1",
             "--batch-size", "2", "--val-every", "0", "--threads", "1"]
    run = tmp_path / "run"
    train.main(micro + ["--out-dir", str(run), "--max-steps", "2", "--known-intrinsics", "true"])
    ev.main(["--ckpt", str(run / "ckpt.pt"), "--n-scenes", "2", "--gaps", "4", "--n-targets", "1",
             "--prior-scenes", "6", "--n-figures", "0", "--out", str(tmp_path / "eval")])
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert math.isfinite(metrics["network"]["psnr"]) and metrics["n_scenes"] == 2
    model, _ = ev.load_checkpoint(run / "ckpt.pt", torch.device("cpu"))
    assert model.config.known_intrinsics
    rooms = data.ProceduralDataset("test", kind="room", image_size=(32, 32))
    batch = data.make_batch([rooms.scene(0, [0, 4, 2])], 2)
    with torch.no_grad():
        out, _ = ev.run_model(model, batch.images, 2, batch.K)
        wide_K = batch.K * torch.tensor([0.7, 0.7, 1.0])[:, None]  # a wider field of view
        wider, _ = ev.run_model(model, batch.images, 2, wide_K)
    assert torch.equal(out.K, batch.K) and (out.depth - wider.depth).abs().max() > 0
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(2):
        iio.imwrite(photos / f"{i}.png", (batch.images[0, i].permute(1, 2, 0) * 255).byte().numpy())
    with pytest.raises(ValueError, match="pass --fov DEGREES"):
        ev.main(["--ckpt", str(run / "ckpt.pt"), "--images", str(photos), "--out",
                 str(tmp_path / "mine")])
    ev.main(["--ckpt", str(run / "ckpt.pt"), "--images", str(photos), "--out",
             str(tmp_path / "mine"), "--fov", "60", "--gif-frames", "2"])
    frames = json.loads((tmp_path / "mine" / "transforms.json").read_text())["frames"]
    assert [f["fl_x"] for f in frames] == pytest.approx([16 / math.tan(math.radians(30))] * 2)


def test_each_evaluation_writes_a_folder_of_its_own(checkpoint, tmp_path, capsys):
    """Without --out an evaluation writes RUN/eval/<what was evaluated>, and a second run into
    the same folder is refused unless --overwrite true."""
    run = tmp_path / "run"
    run.mkdir()
    ckpt = run / "ckpt.pt"
    ckpt.write_bytes(checkpoint.read_bytes())
    args = ["--ckpt", str(ckpt), "--n-scenes", "1", "--gaps", "4", "--n-targets", "1",
            "--prior-scenes", "4", "--n-figures", "0"]
    ev.main(args)
    ev.main(args + ["--bundle-adjust-steps", "2"])
    assert (run / "eval" / "procedural-test" / "metrics.json").is_file()
    assert (run / "eval" / "procedural-test-ba2" / "metrics.json").is_file()
    with pytest.raises(FileExistsError, match="--overwrite true"):
        ev.main(args)
    ev.main(args + ["--overwrite", "true"])


def test_cli_on_an_exported_instant_ngp_scene(checkpoint, tmp_path, capsys):
    """write_transforms' file read back by data.py's own instant-ngp loader gives the cameras
    again, and the CLI evaluates such a folder (no training split: prior from its scenes)."""
    scene = data.ProceduralDataset("test", image_size=(32, 32), n_scenes=1).scene(0, range(6))
    folder = tmp_path / "ngp"
    folder.mkdir()
    files = [f"{v:03d}.png" for v in range(6)]
    for name, image in zip(files, scene.images):
        iio.imwrite(folder / name, (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    ev.write_transforms(folder / "transforms.json", scene.c2w, scene.K, (32, 32), files)
    loaded = data.load_ngp(folder)
    torch.testing.assert_close(loaded.c2w, scene.c2w, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(loaded.K, scene.K)
    ev.main(["--ckpt", str(checkpoint), "--data", str(folder), "--gaps", "4", "--n-targets", "1",
             "--n-figures", "0", "--out", str(tmp_path / "eval")])
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["n_scenes"] == 1 and metrics["network"]["abs_rel"] is None  # no depth here
    assert any("pose prior from the evaluation scenes" in n for n in metrics["notes"])
    assert "depth abs-rel" not in capsys.readouterr().out


def test_cli_reconstructs_your_own_photos(checkpoint, tmp_path):
    scene = data.ProceduralDataset("test", image_size=(48, 40), n_scenes=1).scene(0, [0, 3])
    photos = tmp_path / "photos"
    photos.mkdir()
    iio.imwrite(photos / "a.png", (scene.images[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8))
    with pytest.raises(ValueError, match="at least 2 images, found 1"):
        ev.main(["--ckpt", str(checkpoint), "--images", str(photos), "--out", str(tmp_path / "o")])
    iio.imwrite(photos / "b.png", (scene.images[1].permute(1, 2, 0).numpy() * 255).astype(np.uint8))
    out = tmp_path / "result"
    ev.main(["--ckpt", str(checkpoint), "--images", str(photos), "--out", str(out),
             "--gif-frames", "4"])
    for name in ("gaussians.ply", "cameras.png", "depth.png", "flythrough.gif", "transforms.json"):
        assert (out / name).stat().st_size > 0, name
    frames = json.loads((out / "transforms.json").read_text())["frames"]
    assert [f["file_path"] for f in frames] == ["a.png", "b.png"]
    with pytest.raises(ValueError, match="--fov: this checkpoint predicts its own intrinsics"):
        ev.main(["--ckpt", str(checkpoint), "--images", str(photos), "--out", str(out),
                 "--overwrite", "true", "--fov", "60"])


def test_missing_inputs_are_clear_errors(checkpoint, tmp_path):
    with pytest.raises(FileNotFoundError, match="--ckpt"):
        ev.main(["--ckpt", str(tmp_path / "none.pt")])
    with pytest.raises(FileNotFoundError, match="--data"):
        ev.main(["--ckpt", str(checkpoint), "--data", str(tmp_path / "nowhere")])
