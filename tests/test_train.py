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

import beyond_paper
import data
import nas3r
import render
import train

ROOT = Path(__file__).resolve().parent.parent
MICRO = ["--preset", "tiny_camera_head", "--correlation_radius", "0",
         "--correlation_symmetric", "false", "--context_baseline", "0", "--image_size", "32,32",
         "--enc_dim", "32", "--enc_heads", "2", "--enc_depth", "1",
         "--dec_dim", "32", "--dec_heads", "2", "--dec_depth", "2", "--dpt_hooks", "0,1,1,1",
         "--dpt_layer_dims", "8,16,32,32", "--dpt_features", "16", "--dpt_hidden", "8",
         "--batch_size", "2", "--val_every", "0", "--threads", "1"]


def micro_run(tmp_path, *extra):
    """(TrainConfig, NAS3RConfig) of a micro run; the tiny run's measures are off."""
    cfg, model_cfg, _ = train.parse_args(MICRO + ["--out_dir", str(tmp_path)] + list(extra))
    return cfg, model_cfg






def test_camera_head_preset_lowers_the_loss():
    """30 steps of the tiny camera-head preset on one batch lower its photometric loss."""
    torch.manual_seed(0)
    cfg, model_cfg, tiny = train.parse_args(["--preset", "tiny_camera_head", "--lr", "1e-3",
                                             "--warmup-steps", "0"])
    model = beyond_paper.build_model(model_cfg, tiny)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2))
    train_set = train.make_datasets(cfg, model_cfg.image_size)
    batch = data.TrainStream(train_set, train.make_sampler(cfg), cfg.batch_size, 0).next(0)
    losses = [train.train_step(model, optimizer, batch, None, cfg, s)["loss"]
              for s in range(30)]
    assert losses[-1] < 0.8 * losses[0], losses




def test_nan_gradient_skips_the_step(tmp_path):
    """A NaN in one gradient: the step is reported skipped and no weight or optimiser state moves."""
    cfg, model_cfg = micro_run(tmp_path)
    torch.manual_seed(0)
    model = nas3r.NAS3R(model_cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    train_set = train.make_datasets(cfg, model_cfg.image_size)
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


FLOW = ["--flow_cameras", "true", "--context_baseline", "0.5", "--known_intrinsics", "true",
        "--flow_warmup", "1", "--lr", "1e-3", "--flow_depth", "0.1", "--flow_scale_from_depth",
        "true"]  # beyond the paper: flow cameras, one step of the flow network alone


@pytest.mark.parametrize("measures", [[], FLOW], ids=["camera head", "flow cameras"])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, measures):
    """Stop at step 3 (checkpoint), resume to 6: the same losses as one run of 6 steps; with the
    flow cameras too, whose two parameter groups are clipped in a fixed order."""
    common = MICRO + measures + ["--max_steps", "6", "--log_every", "1", "--ckpt_every", "100",
                                 "--warmup_steps", "2"]
    train.main(common + ["--out_dir", str(tmp_path / "a")])
    train.main(common + ["--out_dir", str(tmp_path / "b"), "--stop_step", "3"])
    train.main(common + ["--out_dir", str(tmp_path / "b"), "--resume", "true"])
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
    train_set = train.make_datasets(cfg, model_cfg.image_size)
    stream = data.TrainStream(train_set, train.make_sampler(cfg), 2, 0)
    path = tmp_path / "ckpt.pt"
    cfgs = (cfg, model_cfg, train.PAPER)
    train.save_checkpoint(path, model, optimizer, stream, 7, [], cfgs)

    def crash(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"partial")
        raise OSError("disk full")
    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError):
        train.save_checkpoint(path, model, optimizer, stream, 8, [], cfgs)
    assert torch.load(path, weights_only=True)["step"] == 7


def test_resume_refuses_a_missing_or_different_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="--resume"):
        train.main(MICRO + ["--out_dir", str(tmp_path), "--resume", "true", "--max_steps", "1"])
    train.main(MICRO + ["--out_dir", str(tmp_path), "--max_steps", "1"])
    with pytest.raises(ValueError, match="another model configuration"):
        train.main(MICRO + ["--out_dir", str(tmp_path), "--resume", "true", "--max_steps", "2",
                            "--dec_depth", "3"])
    # a checkpoint written before a measure existed resumes with that measure at its default
    state = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    del state["tiny_scale_config"]["flow_scale_from_depth"]
    torch.save(state, tmp_path / "ckpt.pt")
    train.main(MICRO + ["--out_dir", str(tmp_path), "--resume", "true", "--max_steps", "2"])
    assert torch.load(tmp_path / "ckpt.pt", weights_only=True)["step"] == 2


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
    (["--learning-rate", "1e-3"], "unrecognized arguments"),
    (["--resume", "maybe"], "expected true or false"),
    (["--preset", "re10k_huge"], "invalid choice"),
    (["--sh-degree", "7"], "sh_degree"),
    (["--model", "gpt2"], "--model"),
    (["--max-steps", "0"], "--max-steps: expected > 0"),
    (["--max-steps", "-5"], "--max-steps: expected > 0"),
    (["--batch-size", "0"], "--batch-size: expected > 0"),
    (["--n-context", "0"], "--n-context: expected >= 1"),
    (["--n-target", "0"], "--n-target: expected > 0"),
    (["--lr=-1e-3"], "--lr: expected > 0"),
    (["--image-size", "20,20"], "patch size"),
    (["--correlation-radius", "-2"], "correlation_radius"),
    (["--n-context", "1"], "--context-baseline"),
    (["--oracle", "poses"], "--oracle"),
    (["--preset", "tiny_camera_head", "--flow-warmup", "100"], "--flow-warmup"),
    (["--flow-cameras", "false"], "flow_scale_from_depth: needs flow_cameras"),
    (["--preset", "tiny_camera_head", "--flow-depth", "0.1"], "--flow-depth"),
    (["--flow-depth", "0", "--flow-depth-log", "true"], "--flow-depth-log"),
    (["--flow-depth=-1"], "--flow-depth: expected >= 0"),
    (["--init", "a.pt", "--resume", "true"], "--init"),
])
def test_bad_flags_are_refused_in_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        train.parse_args(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and err.count("\n") == 1, err


def test_both_flag_spellings_and_help_from_the_field_comments(capsys):
    """--max-steps and --max_steps set one field; --help shows each field's comment, grouped."""
    assert train.parse_args(["--max-steps", "7"])[0].max_steps == 7
    assert train.parse_args(["--max_steps", "7"])[0].max_steps == 7
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "optimiser steps; also the end of the cosine schedule (default 1000)" in text
    assert "beyond the paper (beyond_paper.TinyScaleConfig" in text
    assert "--n-context" in text and "model (nas3r.NAS3RConfig)" in text


def test_flags_override_only_what_is_given():
    """A flag replaces its field, "none" clears an Optional one, and the rest keep the preset's."""
    cfg, model_cfg, tiny = train.parse_args(["--lr", "1e-3", "--dec-layerscale", "none",
                                             "--enc_layerscale", "0.5", "--dpt-hooks", "0,1,1,1"])
    assert cfg.lr == 1e-3 and cfg.batch_size == train.TrainConfig().batch_size
    assert model_cfg.dec_layerscale is None and model_cfg.enc_layerscale == 0.5
    assert model_cfg.dpt_hooks == (0, 1, 1, 1) and tiny == train.FLOW_MEASURES
    assert train.parse_args([])[1] == dataclasses.replace(nas3r.PRESETS["tiny"],
                                                          known_intrinsics=True)
    # --correlation-radius 0 takes the symmetric cost volume with it, unless that is given too
    plain = train.parse_args(["--preset", "tiny_camera_head", "--correlation-radius", "0",
                              "--context-baseline", "0"])[2]
    assert plain == beyond_paper.TinyScaleConfig() and not plain.active
    with pytest.raises(SystemExit):
        train.parse_args(["--correlation-radius", "0", "--correlation-symmetric", "true"])


@pytest.mark.parametrize("preset", sorted(train.PRESETS))
def test_every_preset_builds_its_config(preset):
    cfg, model_cfg, tiny = train.parse_args(["--preset", preset])
    assert isinstance(model_cfg, nas3r.NAS3RConfig) and cfg.model in nas3r.PRESETS
    assert cfg.beta1 == 0.9 and cfg.beta2 == 0.95 and cfg.weight_decay == 0.05
    assert cfg.lpips_weight == 0.05 and cfg.grad_clip == 0.5
    assert train.make_sampler(cfg).n_context == cfg.n_context
    if preset.startswith("tiny"):  # 64 px, the measures of the tiny scale
        assert model_cfg.image_size == (64, 64) and tiny.correlation_radius == 8
        assert tiny.flow_cameras == model_cfg.known_intrinsics == (cfg.flow_depth > 0)
    else:  # the paper's full-scale runs: nothing beyond the paper
        assert model_cfg == dataclasses.replace(nas3r.PRESETS[cfg.model], **train.PRESETS[preset][1])
        assert cfg.curriculum == "paper" and cfg.warmup_steps == 2000 and not tiny.active


def test_schedule_warms_up_then_decays_to_the_floor():
    cfg = train.TrainConfig(lr=1e-4, warmup_steps=2000, max_steps=10_000)
    assert train.lr_at(0, cfg) == pytest.approx(1e-4 / 2000)
    assert train.lr_at(2000, cfg) == pytest.approx(1e-4)
    assert train.lr_at(10_000, cfg) == pytest.approx(1e-6)
    mid = train.lr_at(6000, cfg)  # half-way through the cosine: (1 + 0.01) / 2 of the peak
    assert mid == pytest.approx(1e-4 * (0.01 + 0.99 * 0.5))


def test_time_left_counts_the_warm_up_apart_from_the_joint_steps():
    """A run of 9,000 steps at 400 ms per step, 5,000 of them a flow warm-up: at step 1,000 the
    log says when the warm-up ends (4,000 steps: 26 min 40 s), not a time to the end at the
    warm-up's pace; after it, the time to the end at the pace of the steps then."""
    assert train.time_left(1000, 9000, 400.0, flow_warmup=5000) == "warm-up ends in 26m40s"
    assert train.time_left(5000, 9000, 400.0, flow_warmup=5000) == "warm-up ends in 0m00s"
    assert train.time_left(6000, 9000, 1500.0, flow_warmup=5000) == "eta 1h15m"
    assert train.time_left(6000, 9000, 1500.0) == "eta 1h15m"
    assert train.time_left(9000, 9000, 1500.0) == "eta 0m00s"


def test_no_curriculum_uses_the_final_gaps_from_the_start():
    cfg = train.TrainConfig(curriculum="none")
    sampler, base = train.make_sampler(cfg), data.CURRICULA["procedural"]
    assert sampler.gap_bounds(0) == (base.gap_min_end, base.gap_max_end)
    ramped = train.make_sampler(train.TrainConfig())
    assert ramped.gap_bounds(0) == (base.gap_min_start, base.gap_max_start)


def test_loss_is_mse_plus_gamma_lpips():
    """Eq. 4-5: loss = MSE + gamma LPIPS, the MSE alone without an LPIPS module."""
    g = torch.Generator().manual_seed(0)
    target = torch.rand(2, 1, 3, 16, 16, generator=g)  # (B, Vt, 3, H, W)
    color = torch.rand(2, 1, 16, 16, 3, generator=g)   # (B, Vt, H, W, 3), as rasterize returns
    pred = color.permute(0, 1, 4, 2, 3)
    mse = (pred - target).square().mean()
    plain = train.TrainConfig()
    loss, got_mse = train.photometric_loss(color, target, None, plain)
    assert torch.allclose(loss, mse) and torch.allclose(got_mse, mse)
    fake_lpips = lambda a, b: (a - b).abs().mean(dim=(-3, -2, -1))  # noqa: E731 any distance
    loss, _ = train.photometric_loss(color, target, fake_lpips, plain)
    assert torch.allclose(loss, mse + 0.05 * fake_lpips(pred, target).mean())


def test_render_targets_renders_the_context_gaussians_with_the_target_cameras():
    """render_targets equals render.rasterize called with the inverted target cameras."""
    cfg, model_cfg = micro_run(Path("/nonexistent"))
    torch.manual_seed(0)
    model = nas3r.NAS3R(model_cfg)
    x = torch.rand(1, 3, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        out = model(x, 2)
        got = train.render_targets(out, 2, (32, 32))
        ref = render.rasterize(out.means, out.quats, out.scales, out.opacities, out.sh,
                               torch.linalg.inv(out.c2w[:, 2:]), out.K[:, 2:], (32, 32))
    assert torch.allclose(got.color, ref.color, atol=1e-5) and got.color.shape == (1, 1, 32, 32, 3)


def test_missing_lpips_weights_train_on_mse_and_the_checkpoint_says_so(tmp_path, capsys,
                                                                        monkeypatch):
    """Without LPIPS weights: one loud warning naming the flags, and lpips_weight 0 recorded."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "no_weights"))
    train.main(MICRO + ["--out_dir", str(tmp_path), "--max_steps", "1"])
    out = capsys.readouterr().out
    assert out.count("WARNING: LPIPS unavailable") == 1 and "--lpips-vgg" in out
    ckpt = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert ckpt["train_config"]["lpips_weight"] == 0.0


def test_max_minutes_stops_with_a_checkpoint(tmp_path):
    """A wall-time limit ends the run after the step that crosses it, checkpointed for --resume."""
    train.main(MICRO + ["--out_dir", str(tmp_path), "--max_steps", "5", "--max_minutes", "1e-9",
                        "--ckpt_every", "100"])
    assert torch.load(tmp_path / "ckpt.pt", weights_only=True)["step"] == 1
    assert (tmp_path / "curves.png").stat().st_size > 0 and (tmp_path / "strip.png").is_file()
























# ----------------------------------------------------------------------------- supervised fine-tuning

def truth_as_output(batch):
    """A NAS3ROutput that is the ground truth itself: true cameras, depth and lifted points."""
    n = batch.n_context
    means = nas3r.lift_depth(batch.depth[:, :n], batch.K[:, :n], batch.c2w[:, :n])
    B, N = means.shape[0], means[0].numel() // 3
    return nas3r.NAS3ROutput(c2w=batch.c2w.clone(), K=batch.K, depth=batch.depth[:, :n],
                             means=means.flatten(1, 3), quats=torch.zeros(B, N, 4),
                             scales=torch.ones(B, N, 3), opacities=torch.ones(B, N),
                             sh=torch.zeros(B, N, 1, 3))


def room_batch():
    """Two procedural training rooms at 32 x 32: context frames 0 and 6, target frame 3."""
    rooms = data.ProceduralDataset("train", kind="room", image_size=(32, 32))
    return data.make_batch([rooms.scene(i, [0, 6, 3]) for i in range(2)], n_context=2)


def test_supervised_loss_is_zero_at_the_truth_and_blind_to_the_scale():
    """The point-map, rotation and translation terms: 0 for the truth, unchanged when the whole
    prediction (depths, points, translations) is scaled, positive for a wrong pose or depth."""
    batch = room_batch()
    truth = truth_as_output(batch)
    assert all(term.item() < 1e-5 for term in train.supervised_loss(truth, batch))
    scaled = dataclasses.replace(truth, means=3.0 * truth.means, depth=3.0 * truth.depth,
                                 c2w=truth.c2w.clone())
    scaled.c2w[..., :3, 3] *= 3.0
    assert all(term.item() < 1e-5 for term in train.supervised_loss(scaled, batch))
    turned = dataclasses.replace(truth, c2w=truth.c2w.clone())
    turned.c2w[:, 1:, :3, :3] = turned.c2w[:, 1:, :3, :3] @ render.quat_to_rotmat(
        torch.tensor([math.cos(0.05), 0.0, math.sin(0.05), 0.0]))  # 0.1 rad about y
    points, rotation, translation = train.supervised_loss(turned, batch)
    assert rotation.item() == pytest.approx(0.1, rel=1e-3) and points.item() < 1e-5
    bumpy = dataclasses.replace(truth, means=truth.means * (1 + 0.2 * torch.rand_like(truth.means)))
    assert train.supervised_loss(bumpy, batch)[0].item() > 0.01


def test_supervised_steps_lower_the_pose_and_depth_terms(tmp_path):
    """30 supervised steps on one batch lower its point-map and pose terms."""
    cfg, model_cfg = micro_run(tmp_path, "--supervised", "true", "--lr", "1e-3",
                               "--warmup-steps", "0")
    torch.manual_seed(0)
    model = nas3r.NAS3R(model_cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    batch = room_batch()
    terms = lambda: [t.item() for t in train.supervised_loss(model(batch.images, 2), batch)]
    with torch.no_grad():
        before = terms()
    for step in range(30):
        train.train_step(model, optimizer, batch, None, cfg, step)
    with torch.no_grad():
        after = terms()
    assert after[0] < 0.8 * before[0] and after[1] + after[2] < before[1] + before[2], (before,
                                                                                         after)


def test_init_starts_from_a_checkpoint_of_the_same_model(tmp_path):
    """--init loads the weights of a run of the same model, where a measure without weights
    (here the context baseline) may differ; another depth is refused."""
    train.main(MICRO + ["--out_dir", str(tmp_path / "a"), "--max_steps", "2"])
    train.main(MICRO + ["--out_dir", str(tmp_path / "b"), "--max_steps", "1", "--lr", "1e-12",
                        "--init", str(tmp_path / "a" / "ckpt.pt"), "--supervised", "true",
                        "--context_baseline", "0.5"])
    a = torch.load(tmp_path / "a" / "ckpt.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "ckpt.pt", weights_only=True)["model"]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)  # a negligible step from a
    with pytest.raises(ValueError, match="another model configuration"):
        train.main(MICRO + ["--out_dir", str(tmp_path / "c"), "--max_steps", "1",
                            "--init", str(tmp_path / "a" / "ckpt.pt"), "--dec_depth", "3"])


def test_train_scenes_picks_the_generator(tmp_path):
    """--train-scenes well_posed trains on data.SCENE_CONFIGS["well_posed"], the default on the
    walks of the test rooms (ProceduralConfig()); another name is refused by name."""
    cfg, _ = micro_run(tmp_path)
    well_posed = train.make_datasets(dataclasses.replace(cfg, train_scenes="well_posed"), (32, 32))
    assert well_posed.config == data.SCENE_CONFIGS["well_posed"]
    assert train.make_datasets(cfg, (32, 32)).config == data.ProceduralConfig()
    with pytest.raises(ValueError, match="--train-scenes"):
        dataclasses.replace(cfg, train_scenes="rooms")


def test_five_context_views_train(tmp_path):
    """--n-context 5: each sample has 5 context views (first and last the gap apart, the others
    between) and a target; the steps run and the checkpoint records the views."""
    train.main(MICRO + ["--out_dir", str(tmp_path), "--max_steps", "2", "--n_context", "5"])
    ckpt = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert ckpt["train_config"]["n_context"] == 5 and ckpt["step"] == 2
    assert all(math.isfinite(loss) for _, loss in losses_of(ckpt["history"]))


def test_oracle_runs_say_so_and_record_it(tmp_path, capsys):
    """--oracle cameras trains with the true cameras (beyond_paper.with_truth): the log says it
    is a diagnostic, the checkpoint records it."""
    train.main(MICRO + ["--out_dir", str(tmp_path), "--max_steps", "1", "--oracle", "cameras"])
    assert "DIAGNOSTIC: the cameras come from the ground truth" in capsys.readouterr().out
    assert torch.load(tmp_path / "ckpt.pt", weights_only=True)["train_config"]["oracle"] == \
        "cameras"


def model_and_stream(argv):
    """(TrainConfig, a fresh model (seed 0), its AdamW, the training stream) of a command line."""
    cfg, model_cfg, tiny = train.parse_args(argv)
    torch.manual_seed(0)
    model = beyond_paper.build_model(model_cfg, tiny)
    optimizer = torch.optim.AdamW(train.optimizer_groups(model, cfg), lr=cfg.lr)
    stream = data.TrainStream(train.make_datasets(cfg, model_cfg.image_size),
                              train.make_sampler(cfg), cfg.batch_size, 0)
    return cfg, model, optimizer, stream


def test_flow_cameras_train_the_flow_network_alone_then_beside_the_rest(tmp_path):
    """--flow-cameras true --flow-warmup 1: the first step moves the flow network's weights and
    nothing else, the second the depth and Gaussian heads too; the camera head, whose cameras
    the flow's replace, never. The flow loss and, after the warm-up, the depth's induced-flow
    term (--flow-depth, its scale held with --flow-scale-from-depth) are logged, and validation
    runs on the checkpoint."""
    argv = MICRO + FLOW + ["--out_dir", str(tmp_path), "--warmup_steps", "0"]
    cfg, model, optimizer, stream = model_and_stream(argv)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    moved = lambda prefix: any(not torch.equal(before[n], p) for n, p in  # noqa: E731
                               model.named_parameters() if n.startswith(prefix))
    first = train.train_step(model, optimizer, stream.next(0), None, cfg, 0)
    assert moved("flow.") and not moved("depth_head.") and not moved("gaussian_head.")
    assert math.isnan(first["psnr"]) and first["flow_loss"] == pytest.approx(first["loss"])
    second = train.train_step(model, optimizer, stream.next(1), None, cfg, 1)
    assert moved("depth_head.") and moved("gaussian_head.") and not moved("camera_head.")
    assert math.isfinite(second["psnr"]) and "flow_depth_loss" not in first
    assert second["loss"] > second["flow_loss"] + 0.1 * second["flow_depth_loss"] > 0
    train.main(argv + ["--max_steps", "2", "--log_every", "1", "--val_every", "2",
                       "--val_scenes", "1"])
    history = torch.load(tmp_path / "ckpt.pt", weights_only=True)["history"]
    assert [h["flow_loss"] > 0 for h in history if "loss" in h] == [True, True]
    assert ["flow_depth_loss" in h for h in history if "loss" in h] == [False, True]
    assert [h["val"]["auc@20"] is not None for h in history if "val" in h] == [True]


@pytest.mark.parametrize("log_depth", [False, True])
def test_flow_depth_log_reaches_the_induced_flow_term(tmp_path, monkeypatch, log_depth):
    """--flow-depth-log true hands log_depth=True to beyond_paper.flow_depth_loss, whose value is
    then the step's flow_depth_loss; without it, False."""
    seen = []
    term = beyond_paper.flow_depth_loss
    monkeypatch.setattr(beyond_paper, "flow_depth_loss",
                        lambda *a: seen.append(a[-1]) or term(*a))
    argv = MICRO + FLOW + ["--out_dir", str(tmp_path), "--flow_depth_log", str(log_depth).lower()]
    cfg, model, optimizer, stream = model_and_stream(argv)
    stats = train.train_step(model, optimizer, stream.next(1), None, cfg, 1)  # after the warm-up
    assert seen == [log_depth] and math.isfinite(stats["flow_depth_loss"])


def test_warp_depth_adds_the_inverse_warp_term_after_the_flow_warm_up(tmp_path):
    """--warp-depth W adds W x beyond_paper.warp_depth_loss to the joint steps' loss, logged as
    warp_depth_loss; the flow network's warm-up step has none; W 0 (the default) adds nothing."""
    argv = MICRO + FLOW + ["--out_dir", str(tmp_path), "--warp_depth", "5"]
    cfg, model, optimizer, stream = model_and_stream(argv)
    first = train.train_step(model, optimizer, stream.next(0), None, cfg, 0)
    second = train.train_step(model, optimizer, stream.next(1), None, cfg, 1)
    assert "warp_depth_loss" not in first and second["warp_depth_loss"] > 0
    assert second["loss"] == pytest.approx(second["flow_loss"] + 0.1 * second["flow_depth_loss"]
                                           + 5 * second["warp_depth_loss"]
                                           + (10 ** (-second["psnr"] / 10)), rel=1e-4)
    cfg, model, optimizer, stream = model_and_stream(MICRO + FLOW + ["--out_dir", str(tmp_path)])
    assert "warp_depth_loss" not in train.train_step(model, optimizer, stream.next(1), None, cfg, 1)
    with pytest.raises(ValueError, match="--warp-depth"):
        train.TrainConfig(warp_depth=-1.0)


def test_the_shipped_checkpoint_is_the_long_preset():
    """assets/tiny.pt is `python train.py --preset tiny_long` to its end: its recorded model,
    measures and training fields are the preset's, apart from bookkeeping (where it wrote, how
    often it reported, its threads) and the LPIPS weight, which a machine without the LPIPS
    files records as 0 (train.py says so at start). It records every field TrainConfig has."""
    ckpt = torch.load(ROOT / "assets" / "tiny.pt", weights_only=True)
    cfg, model_cfg, tiny = train.parse_args(["--preset", "tiny_long"])
    skip = {"out_dir", "resume", "threads", "log_every", "val_every", "ckpt_every", "device",
            "lpips_weight"}
    fields_of = lambda config: {k: v for k, v in config.items() if k not in skip}  # noqa: E731
    assert set(ckpt["train_config"]) == set(dataclasses.asdict(cfg))
    assert fields_of(ckpt["train_config"]) == fields_of(dataclasses.asdict(cfg))
    assert ckpt["model_config"] == dataclasses.asdict(model_cfg)
    assert ckpt["tiny_scale_config"] == dataclasses.asdict(tiny) and ckpt["step"] == cfg.max_steps
