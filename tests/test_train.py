"""Tests of train.py: learning, the step guard, exact resume, DDP and the command line.

    python -m pytest tests/test_train.py -q

Runs use a micro model at 32 x 32 (MICRO below) so the whole file takes seconds on 2 cores.
"""
import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import data
import eval as evaluation
import nas3r
import render
import train

ROOT = Path(__file__).resolve().parent.parent
MICRO = ["--image_size", "32,32", "--enc_dim", "32", "--enc_heads", "2", "--enc_depth", "1",
         "--dec_dim", "32", "--dec_heads", "2", "--dec_depth", "2", "--dpt_hooks", "0,1,1,1",
         "--dpt_layer_dims", "8,16,32,32", "--dpt_features", "16", "--dpt_hidden", "8",
         "--batch_size", "2", "--val_every", "0", "--threads", "1"]


def micro_run(tmp_path, *extra):
    return train.parse_args(MICRO + ["--out_dir", str(tmp_path)] + list(extra))


def room_batch():
    """One procedural training room at 32 x 32: context frames 0 and 6, target frame 3."""
    scene = data.ProceduralDataset("train", kind="room", image_size=(32, 32)).scene(0, [0, 6, 3])
    return data.make_batch([scene], n_context=2)


def step_losses(cfg, model_cfg, batch, *changes):
    """train_step's loss on one batch from the same seed-1 weights, once per dict of TrainConfig
    changes: the switch-on tests compare a term's weight against the loss it adds."""
    losses = []
    for change in changes:
        torch.manual_seed(1)
        model = nas3r.NAS3R(model_cfg)
        sgd = torch.optim.SGD(model.parameters(), lr=0.0)  # the loss is taken before the step
        step_cfg = dataclasses.replace(cfg, **change)
        losses.append(train.train_step(model, sgd, batch, None, step_cfg, 0)["loss"])
    return losses


def test_tiny_preset_lowers_the_loss():
    """30 steps of the tiny preset on one batch lower its photometric loss."""
    torch.manual_seed(0)
    cfg, model_cfg = train.parse_args(["--lr", "1e-3", "--warmup_steps", "0"])
    model = nas3r.NAS3R(model_cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2))
    train_set, _, _ = train.make_datasets(cfg, model_cfg.image_size)
    batch = data.TrainStream(train_set, train.make_sampler(cfg), cfg.batch_size, 0).next(0)
    losses = [train.train_step(model, optimizer, batch, None, cfg, s)["loss"]
              for s in range(30)]
    assert losses[-1] < 0.8 * losses[0], losses


def test_procedural_runs_validate_on_the_val_split():
    """train.py validates on the "val" scenes, never on the test scenes eval.py reports."""
    cfg, model_cfg = train.parse_args([])
    train_set, val, index = train.make_datasets(cfg, (16, 16))
    assert (train_set.split, val.split) == ("train", "val") and len(index) == len(val)
    test = data.ProceduralDataset("test", image_size=(16, 16))
    assert not {val.seed(i) for i in range(len(val))} & {test.seed(i) for i in range(len(test))}


def test_nan_gradient_skips_the_step(tmp_path):
    """A NaN in one gradient: the step is reported skipped and no weight or optimiser state moves."""
    cfg, model_cfg = micro_run(tmp_path)
    torch.manual_seed(0)
    model = nas3r.NAS3R(model_cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    train_set, _, _ = train.make_datasets(cfg, model_cfg.image_size)
    batch = data.TrainStream(train_set, train.make_sampler(cfg), 2, 0).next(0)
    victim = max(model.parameters(), key=lambda p: p.numel())  # certainly used and non-empty
    handle = victim.register_hook(lambda g: g.index_fill(0, torch.tensor([0]), float("nan")))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    stats = train.train_step(model, optimizer, batch, None, cfg, 10)
    assert stats["skipped"]
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert not optimizer.state  # Adam moments were never touched
    handle.remove()
    stats = train.train_step(model, optimizer, batch, None, cfg, 10)
    assert not stats["skipped"] and any(not torch.equal(before[k], v)
                                        for k, v in model.state_dict().items())


def test_large_gradient_element_skips_and_clip_bounds_the_norm():
    cfg = train.TrainConfig()
    p = torch.nn.Parameter(torch.zeros(3))
    p.grad = torch.tensor([0.0, 25.0, 0.0])  # one element above grad_skip = 20
    assert train.guard_and_clip([p], cfg)[0] is False and p.grad is None
    p.grad = torch.tensor([3.0, 4.0, 0.0])   # norm 5 -> clipped to 0.5
    ok, norm = train.guard_and_clip([p], cfg)
    assert ok and norm == pytest.approx(5.0)
    assert p.grad.norm().item() == pytest.approx(cfg.grad_clip, rel=1e-5)


def losses_of(history):
    return [(h["step"], h["loss"]) for h in history if "loss" in h]


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    """Stop at step 3 (checkpoint), resume to 6: the same losses as one run of 6 steps."""
    common = ["--max_steps", "6", "--log_every", "1", "--ckpt_every", "100", "--warmup_steps", "2"]
    train.main(MICRO + common + ["--out_dir", str(tmp_path / "a")])
    train.main(MICRO + common + ["--out_dir", str(tmp_path / "b"), "--stop_step", "3"])
    train.main(MICRO + common + ["--out_dir", str(tmp_path / "b"), "--resume", "true"])
    load = lambda run: torch.load(tmp_path / run / "ckpt.pt", weights_only=True)
    a, b = load("a"), load("b")
    assert len(losses_of(a["history"])) == 6
    assert losses_of(a["history"]) == losses_of(b["history"])  # exact, not approximate
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    """A crash while writing leaves the previous checkpoint intact and no partial file in place."""
    cfg, model_cfg = micro_run(tmp_path)
    model = nas3r.NAS3R(model_cfg)
    optimizer = torch.optim.AdamW(model.parameters())
    train_set, _, _ = train.make_datasets(cfg, model_cfg.image_size)
    stream = data.TrainStream(train_set, train.make_sampler(cfg), 2, 0)
    path = tmp_path / "ckpt.pt"
    train.save_checkpoint(path, model, optimizer, stream, 7, [], cfg, model_cfg)

    def crash(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"partial")
        raise OSError("disk full")
    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError):
        train.save_checkpoint(path, model, optimizer, stream, 8, [], cfg, model_cfg)
    assert torch.load(path, weights_only=True)["step"] == 7


def test_resume_refuses_a_missing_or_different_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="--resume"):
        train.main(MICRO + ["--out_dir", str(tmp_path), "--resume", "true", "--max_steps", "1"])
    train.main(MICRO + ["--out_dir", str(tmp_path), "--max_steps", "1"])
    with pytest.raises(ValueError, match="another model configuration"):
        train.main(MICRO + ["--out_dir", str(tmp_path), "--resume", "true", "--max_steps", "2",
                            "--dec_depth", "3"])


def test_ddp_two_processes_end_in_sync(tmp_path):
    """torchrun with 2 gloo processes: both ranks end with identical weights."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", "29533", str(ROOT / "train.py"), *MICRO, "--max_steps", "2",
           "--log_every", "1", "--out_dir", str(tmp_path)]
    result = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ranks in sync: True" in result.stdout, result.stdout[-3000:]
    assert "x2" in result.stdout  # the log line names the world size


@pytest.mark.parametrize("argv, message", [
    (["--lr", "fast"], "invalid float"),
    (["--learning_rate", "1e-3"], "unrecognized arguments"),
    (["--resume", "maybe"], "expected true or false"),
    (["--preset", "re10k_huge"], "invalid choice"),
    (["--sh_degree", "7"], "sh_degree"),
    (["--model", "gpt2"], "--model"),
    (["--match_weight", "0.1", "--depth_sweep", "0"], "--depth_sweep"),
    (["--distill_steps", "-1"], "--distill_steps"),
    (["--smooth_weight", "0.01", "--centres", "points"], "--smooth_weight"),
    (["--distill_render", "true"], "--distill_steps > 0"),
    (["--distill_steps", "4", "--distill_render", "true", "--depth_sweep", "8"], "depth_sweep"),
])
def test_bad_flags_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit):
        train.parse_args(argv)
    assert message in capsys.readouterr().err


def test_flags_override_only_what_is_given():
    """A flag replaces its field, "none" clears an Optional one, and the rest keep the preset's."""
    cfg, model_cfg = train.parse_args(["--lr", "1e-3", "--dec_layerscale", "none",
                                       "--enc_layerscale", "0.5", "--dpt_hooks", "0,1,1,1"])
    assert cfg.lr == 1e-3 and cfg.batch_size == train.TrainConfig().batch_size
    assert model_cfg.dec_layerscale is None and model_cfg.enc_layerscale == 0.5
    assert model_cfg.dpt_hooks == (0, 1, 1, 1)
    assert train.parse_args([])[1] == nas3r.PRESETS["tiny"]


@pytest.mark.parametrize("preset", sorted(train.PRESETS))
def test_every_preset_builds_its_config(preset):
    cfg, model_cfg = train.parse_args(["--preset", preset])
    assert isinstance(model_cfg, nas3r.NAS3RConfig) and cfg.model in nas3r.PRESETS
    assert cfg.beta1 == 0.9 and cfg.beta2 == 0.95 and cfg.weight_decay == 0.05
    assert cfg.lpips_weight == 0.05 and cfg.grad_clip == 0.5
    assert train.make_sampler(cfg).n_context == cfg.n_context
    if preset != "tiny":  # the paper's full-scale runs
        assert model_cfg == dataclasses.replace(nas3r.PRESETS[cfg.model], **train.PRESETS[preset][1])
        assert cfg.curriculum == "paper" and cfg.warmup_steps == 2000


def test_schedule_warms_up_then_decays_to_the_floor():
    cfg = train.TrainConfig(lr=1e-4, warmup_steps=2000, max_steps=10_000)
    assert train.lr_at(0, cfg) == pytest.approx(1e-4 / 2000)
    assert train.lr_at(2000, cfg) == pytest.approx(1e-4)
    assert train.lr_at(10_000, cfg) == pytest.approx(1e-6)
    mid = train.lr_at(6000, cfg)  # half-way through the cosine: (1 + 0.01) / 2 of the peak
    assert mid == pytest.approx(1e-4 * (0.01 + 0.99 * 0.5))


def test_no_curriculum_uses_the_final_gaps_from_the_start():
    cfg = train.TrainConfig(curriculum="none")
    sampler, base = train.make_sampler(cfg), data.CURRICULA["procedural"]
    assert sampler.gap_bounds(0) == (base.gap_min_end, base.gap_max_end)
    ramped = train.make_sampler(train.TrainConfig())
    assert ramped.gap_bounds(0) == (base.gap_min_start, base.gap_max_start)


def test_loss_terms_mse_lpips_and_the_ssim_stand_in():
    """loss = MSE + gamma LPIPS + w (1 - SSIM), each term switched by its weight."""
    g = torch.Generator().manual_seed(0)
    target = torch.rand(2, 1, 3, 16, 16, generator=g)  # (B, Vt, 3, H, W)
    color = torch.rand(2, 1, 16, 16, 3, generator=g)   # (B, Vt, H, W, 3), as rasterize returns
    pred = color.permute(0, 1, 4, 2, 3)
    mse = (pred - target).square().mean()
    plain = train.TrainConfig()
    loss, got_mse = train.photometric_loss(color, target, None, plain)
    assert torch.allclose(loss, mse) and torch.allclose(got_mse, mse)
    fake_lpips = lambda a, b: (a - b).abs().mean(dim=(-3, -2, -1))  # any (B, Vt) distance
    loss, _ = train.photometric_loss(color, target, fake_lpips, plain)
    assert torch.allclose(loss, mse + 0.05 * fake_lpips(pred, target).mean())
    with_ssim = train.TrainConfig(ssim_weight=0.2)
    loss, _ = train.photometric_loss(color, target, None, with_ssim)
    assert torch.allclose(loss, mse + 0.2 * (1 - evaluation.ssim(pred, target).mean()))


def test_max_minutes_stops_with_a_checkpoint(tmp_path):
    """A wall-time limit ends the run after the step that crosses it, checkpointed for --resume."""
    train.main(MICRO + ["--out_dir", str(tmp_path), "--max_steps", "5", "--max_minutes", "1e-9",
                        "--ckpt_every", "100"])
    assert torch.load(tmp_path / "ckpt.pt", weights_only=True)["step"] == 1
    assert (tmp_path / "curves.png").stat().st_size > 0 and (tmp_path / "strip.png").is_file()


def test_per_context_renders_match_rendering_each_view_alone():
    """context_renders equals rasterize on each context view's block of Gaussians, and the
    per-context term is zero exactly where a render is alpha * target, positive otherwise."""
    torch.manual_seed(0)
    _, model_cfg = micro_run(Path("unused"))
    model = nas3r.NAS3R(model_cfg)
    images = torch.rand(2, 4, 3, 32, 32)  # 2 context + 2 target views
    out = model(images, n_context=2)
    renders = train.context_renders(out, 2, (32, 32))
    assert renders.color.shape == (2, 2, 2, 32, 32, 3)
    n = out.means.shape[1] // 2
    for b in range(2):
        for c in range(2):
            part = slice(c * n, (c + 1) * n)
            ref = render.rasterize(out.means[b:b + 1, part], out.quats[b:b + 1, part],
                                   out.scales[b:b + 1, part], out.opacities[b:b + 1, part],
                                   out.sh[b:b + 1, part], render.invert_rigid(out.c2w[b:b + 1, 2:]),
                                   out.K[b:b + 1, 2:], (32, 32))
            assert torch.allclose(renders.color[b, c], ref.color[0], atol=1e-6)
            assert torch.allclose(renders.alpha[b, c], ref.alpha[0], atol=1e-6)
    target = images[:, 2:]
    assert train.per_context_loss(renders, target) > 0
    alpha = renders.alpha.detach()
    exact = render.RenderOutput(alpha[..., None] * target.permute(0, 1, 3, 4, 2)[:, None],
                                renders.depth, alpha)
    assert train.per_context_loss(exact, target) == 0
    # the switch: train_step adds weight * the term to the plain loss of the same batch
    cfg, _ = micro_run(Path("unused"))
    batch = room_batch()
    torch.manual_seed(1)
    out = nas3r.NAS3R(model_cfg)(batch.images, n_context=2)  # the weights before any step
    term = train.per_context_loss(train.context_renders(out, 2, (32, 32)), batch.images[:, 2:])
    losses = step_losses(cfg, model_cfg, batch, {}, {"per_context_weight": 0.5})
    assert losses[1] - losses[0] == pytest.approx(0.5 * term.item(), rel=1e-4)


def test_match_term_is_lowest_at_the_true_pose_and_enters_the_loss():
    """match_loss on a procedural room's context pair under its true cameras (baseline scaled to
    0.5) is lower than with view 1 turned 4 degrees about y or its translation direction turned
    20 degrees, and its gradient reaches the pose; train_step adds weight * the term."""
    ds = data.ProceduralDataset("val", kind="room", image_size=(32, 32))
    scene = ds.scene(0, [0, 10])
    images = ((scene.images - torch.tensor(nas3r.IMAGENET_MEAN).view(3, 1, 1))
              / torch.tensor(nas3r.IMAGENET_STD).view(3, 1, 1))[None]
    c2w = (torch.linalg.inv(scene.c2w[:1]) @ scene.c2w)[None]  # (1, 2, 4, 4) relative to view 0
    c2w[..., :3, 3] *= 0.5 / c2w[0, 1, :3, 3].norm()
    planes = nas3r.sweep_planes(0.5, 10.0, 16, images)
    term = lambda c: train.match_loss(nas3r.plane_sweep_cost(images, scene.K[None], c, planes))
    turn = lambda deg: render.quat_to_rotmat(torch.tensor(
        [math.cos(math.radians(deg) / 2), 0.0, math.sin(math.radians(deg) / 2), 0.0]))
    yawed, moved = c2w.clone(), c2w.clone()
    yawed[0, 1, :3, :3] = yawed[0, 1, :3, :3] @ turn(4)
    moved[0, 1, :3, 3] = turn(20) @ moved[0, 1, :3, 3]
    best = term(c2w.requires_grad_())
    assert best < term(yawed) - 0.01 and best < term(moved) - 0.01
    best.backward()
    assert c2w.grad[0, 1].abs().max() > 0
    # the switch: train_step adds weight * the term to the plain loss of the same batch
    cfg, model_cfg = micro_run(Path("unused"), "--depth_sweep", "8")
    batch = room_batch()
    torch.manual_seed(1)
    out = nas3r.NAS3R(model_cfg)(batch.images, n_context=2)  # the weights before any step
    expected = train.match_loss(out.cost)
    losses = step_losses(cfg, model_cfg, batch, {}, {"match_weight": 0.5})
    assert losses[1] - losses[0] == pytest.approx(0.5 * expected.item(), rel=1e-4)


def distill_setup(*extra):
    cfg, model_cfg = micro_run(Path("unused"), "--distill_steps", "4", *extra)
    return cfg, model_cfg, room_batch()


def test_distill_loss_is_the_mean_squared_pose_difference():
    """distill_loss: 0 at the refined cameras, the mean over views 1.. of the squared [R | t]
    difference otherwise, and no gradient reaches the refined cameras."""
    c2w = torch.eye(4).repeat(2, 3, 1, 1)
    refined = c2w.clone()
    assert train.distill_loss(c2w, refined) == 0
    refined[0, 2, 0, 3] = 0.3  # one translation entry of one view of one scene
    refined[1, 1, :3, :3] = render.quat_to_rotmat(torch.tensor([0.0, 0.0, 0.0, 1.0]))  # 180 deg z
    rotation = ((refined[1, 1, :3, :3] - torch.eye(3)) ** 2).sum()  # 8: two diagonal 1s -> -1
    expected = (0.3 ** 2 + rotation) / (2 * 2 * 12)
    refined.requires_grad_()
    c2w.requires_grad_()
    loss = train.distill_loss(c2w, refined)
    assert loss.item() == pytest.approx(expected.item())
    loss.backward()
    assert refined.grad is None and c2w.grad.abs().sum() > 0


def test_distill_step_adds_the_term_towards_the_refined_cameras():
    """train_step with distill_steps adds weight * distill_loss(head's c2w, refine_poses of it):
    the refinement is the eval-mode one (nas3r.refine_poses on the normalised images)."""
    cfg, model_cfg, batch = distill_setup()
    torch.manual_seed(1)
    model = nas3r.NAS3R(model_cfg)
    out = model(batch.images, n_context=2)  # train mode: the head's cameras, not refined
    refined = train.refined_cameras(model, batch.images, out, 2, cfg.distill_steps)
    normed = (batch.images - model.mean) / model.std
    direct = nas3r.refine_poses(normed, out.K, out.c2w, 2, model_cfg.near, model_cfg.far, 4,
                                baseline=model_cfg.context_baseline)[0]
    assert torch.equal(refined, direct)
    assert (refined - out.c2w).abs().max() > 1e-4  # the refinement moved the cameras
    expected = train.distill_loss(out.c2w, refined).item()
    assert expected > 0
    losses = step_losses(cfg, model_cfg, batch, {"distill_steps": 0},
                         {"distill_steps": 4, "distill_weight": 0.5})
    assert losses[1] - losses[0] == pytest.approx(0.5 * expected, rel=1e-4)


def test_with_cameras_relifts_the_same_depth():
    """with_cameras(out, out.c2w) is out again; with other cameras the centres are the depth
    lifted along the new rays: their camera-frame depth is unchanged."""
    cfg, model_cfg, batch = distill_setup()
    torch.manual_seed(1)
    out = nas3r.NAS3R(model_cfg)(batch.images, n_context=2)
    same = train.with_cameras(out, out.c2w, 2)
    assert torch.allclose(same.means, out.means, atol=1e-5)
    moved = out.c2w.clone()
    moved[:, 1, :3, 3] += torch.tensor([0.2, -0.1, 0.05])
    other = train.with_cameras(out, moved, 2)
    assert (other.means - out.means).abs().max() > 0.04
    depth = nas3r.camera_depth(other.means.unflatten(1, (2, 32, 32)), moved[:, :2])
    assert torch.allclose(depth, out.depth, atol=1e-4)


@pytest.mark.parametrize("distill_render", [False, True])
def test_distill_render_renders_with_the_refined_cameras(distill_render):
    """With distill_render train_step renders the targets (and lifts the context depth) with the
    refined cameras, detached: the photometric loss then reaches the head's intrinsics and the
    depth but not its poses, which learn from distill_loss alone. Without it, the head's own."""
    cfg, model_cfg, batch = distill_setup("--distill_weight", "0",
                                          "--distill_render", str(distill_render))
    torch.manual_seed(1)
    model = nas3r.NAS3R(model_cfg)
    out = model(batch.images, n_context=2)
    refined = train.refined_cameras(model, batch.images, out, 2, cfg.distill_steps)
    loss_with = lambda o: train.photometric_loss(evaluation.render_targets(o, 2, (32, 32)).color,
                                                 batch.images[:, 2:], None, cfg)[0].item()
    moved = train.with_cameras(out, refined, 2)
    assert abs(loss_with(moved) - loss_with(out)) > 1e-4  # the two choices are told apart
    loss, = step_losses(cfg, model_cfg, batch, {})
    assert loss == pytest.approx(loss_with(moved if distill_render else out), rel=1e-5)
    # the re-lifted centres depend on the depth and K, not on the head's c2w
    to_pose, to_depth = torch.autograd.grad(moved.means.sum(), [out.c2w, out.depth],
                                            allow_unused=True)
    assert to_pose is None and to_depth.abs().max() > 0


def test_smoothness_is_scale_free_and_spared_at_image_edges():
    """smoothness_loss: 0 for a constant depth; for a depth step of inverse depths 1 and 1/2 over
    a flat image, the hand value (one jump per row, mean-normalised); the same step where the
    image has an edge costs exp(-edge) as much; scaling the depth changes nothing."""
    H, W = 4, 6
    flat = torch.full((1, 1, 3, H, W), 0.5)
    assert train.smoothness_loss(torch.full((1, 1, H, W), 2.0), flat) == 0
    depth = torch.ones(1, 1, H, W)
    depth[..., 3:] = 2.0  # inverse depth 1 | 0.5, mean 0.75
    jump = 0.5 / 0.75
    expected = jump * H / (H * (W - 1))  # one jump per row in x, none in y
    assert train.smoothness_loss(depth, flat).item() == pytest.approx(expected)
    assert train.smoothness_loss(3 * depth, flat).item() == pytest.approx(expected)
    edge = flat.clone()
    edge[..., 3:] = 0.9  # an image edge where the depth jumps
    assert train.smoothness_loss(depth, edge).item() == pytest.approx(expected * math.exp(-0.4))


def test_smooth_weight_enters_the_loss():
    cfg, model_cfg = micro_run(Path("unused"))
    batch = room_batch()
    torch.manual_seed(1)
    out = nas3r.NAS3R(model_cfg)(batch.images, n_context=2)
    term = train.smoothness_loss(out.depth, batch.images[:, :2]).item()
    assert term > 0
    losses = step_losses(cfg, model_cfg, batch, {}, {"smooth_weight": 0.5})
    assert losses[1] - losses[0] == pytest.approx(0.5 * term, rel=1e-4)


def test_cross_context_term_renders_each_context_view_into_the_other():
    """cross_context_loss with two context views is, by hand, view 1's Gaussians rasterised
    alone into camera 0 against image 0 and view 0's into camera 1 against image 1 (where they
    cover them), never a view against itself; train_step adds weight * the term."""
    torch.manual_seed(0)
    cfg, model_cfg = micro_run(Path("unused"))
    model = nas3r.NAS3R(model_cfg)
    images = torch.rand(2, 3, 3, 32, 32)  # 2 context + 1 target view
    out = model(images, n_context=2)
    n = out.means.shape[1] // 2
    errors, coverage = [], []
    for source, camera in ((1, 0), (0, 1)):
        part = slice(source * n, (source + 1) * n)
        r = render.rasterize(out.means[:, part], out.quats[:, part], out.scales[:, part],
                             out.opacities[:, part], out.sh[:, part],
                             render.invert_rigid(out.c2w[:, camera:camera + 1]),
                             out.K[:, camera:camera + 1], (32, 32))
        alpha = r.alpha[..., None]  # (B, 1, H, W, 1)
        errors.append((r.color - alpha * images[:, camera:camera + 1].permute(0, 1, 3, 4, 2)) ** 2)
        coverage.append(alpha)
    expected = torch.cat(errors, 1).mean() / torch.cat(coverage, 1).mean()
    term = train.cross_context_loss(out, images[:, :2], 2)
    assert term.item() == pytest.approx(expected.item(), rel=1e-5)
    swapped = images[:, :2].flip(1)  # each view now scored against the other's image
    assert abs(train.cross_context_loss(out, swapped, 2).item() - term.item()) > 1e-4
    batch = room_batch()
    torch.manual_seed(1)
    out = nas3r.NAS3R(model_cfg)(batch.images, n_context=2)
    term = train.cross_context_loss(out, batch.images[:, :2], 2).item()
    losses = step_losses(cfg, model_cfg, batch, {}, {"cross_context_weight": 0.5})
    assert losses[1] - losses[0] == pytest.approx(0.5 * term, rel=1e-4)


def test_multiscale_mse_matches_block_means():
    """multiscale_mse is the sum of the MSEs of 2 x 2 and 4 x 4 block means (reshape, not
    avg_pool2d); stripes one pixel wide and their negative differ at full resolution but not
    once pooled; loss_scales enters the loss and is refused below 1."""
    torch.manual_seed(0)
    pred, target = torch.rand(2, 1, 3, 8, 8), torch.rand(2, 1, 3, 8, 8)
    blocks = lambda x, k: x.unflatten(-1, (8 // k, k)).unflatten(-3, (8 // k, k)).mean((-1, -3))
    expected = sum(((blocks(pred, k) - blocks(target, k)) ** 2).mean() for k in (2, 4))
    assert train.multiscale_mse(pred, target, 3).item() == pytest.approx(expected.item())
    assert train.multiscale_mse(pred, target, 1) == 0
    stripes = (torch.arange(8) % 2).float().expand(1, 1, 3, 8, 8)
    assert torch.nn.functional.mse_loss(stripes, 1 - stripes) == 1  # apart at full resolution
    assert train.multiscale_mse(stripes, 1 - stripes, 3).item() == pytest.approx(0.0)
    cfg, _ = micro_run(Path("unused"))
    color = pred.permute(0, 1, 3, 4, 2)  # (B, Vt, H, W, 3), as the renderer returns it
    plain = train.photometric_loss(color, target, None, cfg)[0]
    scaled = train.photometric_loss(color, target, None,
                                    dataclasses.replace(cfg, loss_scales=3))[0]
    assert (scaled - plain).item() == pytest.approx(expected.item())
    with pytest.raises(SystemExit):
        micro_run(Path("unused"), "--loss_scales", "0")
