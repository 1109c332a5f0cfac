"""Tests of the pretrained initialisation (train.load_pretrained): public VGGT-1B and MASt3R
weights into the "vggt" and "mast3r" architectures, here at micro widths.

No weights can be downloaded, so each test writes a small state dict in the original layout: the
module names and shape rules of the public code (facebookresearch/vggt: aggregator, DINOv2
patch_embed, camera_head, depth_head, point_head, track_head; naver/mast3r on dust3r and croco:
enc_blocks, dec_blocks, dec_blocks2, downstream_head1/2 with dpt and head_local_features), at
this model's widths. Every key must land in exactly one place, or be skipped for a reason.

    python -m pytest tests/test_pretrained.py -q
"""
import argparse
import dataclasses

import pytest
import torch
from safetensors.torch import save_file

import nas3r
import train

VGGT_MICRO = nas3r.NAS3RConfig(
    image_size=(32, 48), patch_size=8, enc_dim=32, enc_depth=1, enc_heads=2, enc_registers=2,
    enc_layerscale=1.0, enc_pos_table=3, dec_dim=32, dec_depth=2, dec_heads=2, n_registers=2,
    camera_depth=1, camera_heads=2, dpt_hooks=(0, 0, 1, 1), dpt_layer_dims=(8, 8, 16, 16),
    dpt_features=8, dpt_hidden=4, point_head=True)
MAST3R_MICRO = nas3r.NAS3RConfig(
    arch="croco", image_size=(32, 32), patch_size=8, enc_dim=32, enc_depth=1, enc_heads=2,
    dec_dim=16, dec_depth=2, dec_heads=2, n_registers=0, dec_layerscale=None, qk_norm=False,
    dpt_hooks=(0, 1, 1, 2), dpt_layer_dims=(8, 8, 16, 16), dpt_features=8, dpt_hidden=4)


def block(prefix, D, heads, hidden, qk_norm=False, layerscale=True, cross=False):
    """A ViT block's keys (timm / DINOv2 / VGGT names; CroCo's decoder block with cross=True)."""
    keys = {f"{prefix}norm1.weight": (D,), f"{prefix}norm1.bias": (D,),
            f"{prefix}attn.qkv.weight": (3 * D, D), f"{prefix}attn.qkv.bias": (3 * D,),
            f"{prefix}attn.proj.weight": (D, D), f"{prefix}attn.proj.bias": (D,),
            f"{prefix}norm2.weight": (D,), f"{prefix}norm2.bias": (D,),
            f"{prefix}mlp.fc1.weight": (hidden, D), f"{prefix}mlp.fc1.bias": (hidden,),
            f"{prefix}mlp.fc2.weight": (D, hidden), f"{prefix}mlp.fc2.bias": (D,)}
    if qk_norm:
        keys |= {f"{prefix}attn.{n}_norm.{p}": (D // heads,) for n in "qk"
                 for p in ("weight", "bias")}
    if layerscale:
        keys |= {f"{prefix}ls1.gamma": (D,), f"{prefix}ls2.gamma": (D,)}
    if cross:
        keys |= {f"{prefix}cross_attn.proj{n}.{p}": (D, D) if p == "weight" else (D,)
                 for n in ("q", "k", "v", "") for p in ("weight", "bias")}
        keys |= {f"{prefix}{n}.{p}": (D,) for n in ("norm3", "norm_y") for p in ("weight", "bias")}
    return keys


def dpt(prefix, in_dims, c, out, croco=False):
    """A DPT head's keys: VGGT's DPTHead, or CroCo's DPTOutputAdapter (croco=True)."""
    d, F = c.dpt_layer_dims, c.dpt_features
    conv = lambda o, i, k: {"weight": (o, i, k, k), "bias": (o,)}  # noqa: E731
    keys = {}
    add = lambda name, shapes: keys.update({f"{prefix}{name}.{p}": s for p, s in shapes.items()})
    resize = {0: conv(d[0], d[0], 4), 1: conv(d[1], d[1], 2), 3: conv(d[3], d[3], 3)}
    for k in range(4):
        add(f"act_postprocess.{k}.0" if croco else f"projects.{k}", conv(d[k], in_dims[k], 1))
        if k in resize:
            add(f"act_postprocess.{k}.1" if croco else f"resize_layers.{k}", resize[k])
        keys[f"{prefix}scratch.layer{k + 1}_rn.weight"] = (F, d[k], 3, 3)
        if croco:  # dust3r's alias of the same four convolutions
            keys[f"{prefix}scratch.layer_rn.{k}.weight"] = (F, d[k], 3, 3)
        add(f"scratch.refinenet{k + 1}.out_conv", conv(F, F, 1))
        for unit in (1, 2) if croco or k < 3 else (2,):  # VGGT's refinenet4 has no skip unit
            for j in (1, 2):
                add(f"scratch.refinenet{k + 1}.resConfUnit{unit}.conv{j}", conv(F, F, 3))
    if croco:
        add("head.0", conv(F // 2, F, 3)), add("head.2", conv(c.dpt_hidden, F // 2, 3))
        add("head.4", conv(out, c.dpt_hidden, 1))
    else:
        keys |= {f"{prefix}norm.weight": (in_dims[0],), f"{prefix}norm.bias": (in_dims[0],)}
        add("scratch.output_conv1", conv(F // 2, F, 3))
        add("scratch.output_conv2.0", conv(c.dpt_hidden, F // 2, 3))
        add("scratch.output_conv2.2", conv(out, c.dpt_hidden, 1))
    return keys


def vggt_layout(c):
    """The VGGT-1B release's keys and shapes at the widths of config c."""
    D, E, n = c.dec_dim, c.enc_dim, c.enc_pos_table
    pe = "aggregator.patch_embed."
    keys = {pe + "cls_token": (1, 1, E), pe + "pos_embed": (1, 1 + n * n, E),
            pe + "register_tokens": (1, c.enc_registers, E), pe + "mask_token": (1, E),
            pe + "patch_embed.proj.weight": (E, 3, c.patch_size, c.patch_size),
            pe + "patch_embed.proj.bias": (E,), pe + "norm.weight": (E,), pe + "norm.bias": (E,),
            "aggregator.camera_token": (1, 2, 1, D),
            "aggregator.register_token": (1, 2, c.n_registers, D)}
    for i in range(c.enc_depth):
        keys |= block(f"{pe}blocks.{i}.", E, c.enc_heads, 4 * E)
    for i in range(c.dec_depth):
        for stack in ("frame", "global"):
            keys |= block(f"aggregator.{stack}_blocks.{i}.", D, c.dec_heads, 4 * D, qk_norm=True)
    ch = "camera_head."
    keys |= {ch + "empty_pose_tokens": (1, 1, 9), ch + "embed_pose.weight": (2 * D, 9),
             ch + "embed_pose.bias": (2 * D,), ch + "poseLN_modulation.1.weight": (6 * D, 2 * D),
             ch + "poseLN_modulation.1.bias": (6 * D,), ch + "pose_branch.fc1.weight": (D, 2 * D),
             ch + "pose_branch.fc1.bias": (D,), ch + "pose_branch.fc2.weight": (9, D),
             ch + "pose_branch.fc2.bias": (9,)}
    keys |= {f"{ch}{n}.{p}": (2 * D,) for n in ("token_norm", "trunk_norm")
             for p in ("weight", "bias")}
    for i in range(c.camera_depth):
        keys |= block(f"{ch}trunk.{i}.", 2 * D, c.camera_heads, 8 * D)
    keys |= dpt("depth_head.", [2 * D] * 4, c, 2) | dpt("point_head.", [2 * D] * 4, c, 4)
    keys |= {"track_head.tracker.fmap_norm.weight": (8,), "track_head.tracker.corr_mlp.fc1.weight":
             (8, 8)}
    return keys


def mast3r_layout(c):
    """The MASt3R ViT-L release's keys and shapes at the widths of config c."""
    E, D = c.enc_dim, c.dec_dim
    keys = {"patch_embed.proj.weight": (E, 3, c.patch_size, c.patch_size),
            "patch_embed.proj.bias": (E,), "enc_norm.weight": (E,), "enc_norm.bias": (E,),
            "decoder_embed.weight": (D, E), "decoder_embed.bias": (D,), "dec_norm.weight": (D,),
            "dec_norm.bias": (D,), "mask_token": (1, 1, D)}
    for i in range(c.enc_depth):
        keys |= block(f"enc_blocks.{i}.", E, c.enc_heads, 4 * E, layerscale=False)
    for stack in ("dec_blocks", "dec_blocks2"):
        for i in range(c.dec_depth):
            keys |= block(f"{stack}.{i}.", D, c.dec_heads, 4 * D, layerscale=False, cross=True)
    in_dims = [E if h == 0 else D for h in c.dpt_hooks]
    for head in ("downstream_head1.", "downstream_head2."):
        keys |= dpt(head + "dpt.", in_dims, c, 4, croco=True)
        keys |= {head + "head_local_features.fc1.weight": (16, E + D),
                 head + "head_local_features.fc2.weight": (8, 16)}
    return keys


def random_state(layout, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(shape, generator=g) for k, shape in layout.items()}


def load(config, state, tmp_path, name="model.pt", lines=None):
    """A model of `config` and its parameters before loading, after loading `state` from a file."""
    torch.manual_seed(0)
    model = nas3r.NAS3R(config)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    path = tmp_path / name
    save_file(state, path) if name.endswith(".safetensors") else torch.save(state, path)
    log = (lambda line: lines.append(line)) if lines is not None else (lambda line: None)
    loaded = train.load_pretrained(path, model, log)
    return model, before, loaded


def test_vggt_weights_land_once_each_and_the_gaussian_head_stays_new(tmp_path):
    state, lines = random_state(vggt_layout(VGGT_MICRO)), []
    model, before, loaded = load(VGGT_MICRO, state, tmp_path, lines=lines)
    p = dict(model.named_parameters())
    skipped = [k for k in state if k.startswith("track_head.") or k.endswith("mask_token")]
    assert len(loaded) == len(state) - len(skipped)  # every other key in its own place
    assert loaded == {n for n in p if not n.startswith("gaussian_head.") and p[n].numel()}
    assert all(torch.equal(p[n], before[n]) for n in p if n.startswith("gaussian_head."))
    pe = "aggregator.patch_embed."
    assert torch.equal(p["encoder.pos_table"], state[pe + "pos_embed"])
    assert torch.equal(p["encoder.blocks.0.ls2.gamma"], state[pe + "blocks.0.ls2.gamma"])
    assert torch.equal(p["decoder.camera_token"], state["aggregator.camera_token"][0])  # (2, 1, D)
    assert torch.equal(p["decoder.global_blocks.1.attn.k_norm.bias"],
                       state["aggregator.global_blocks.1.attn.k_norm.bias"])
    assert torch.equal(p["depth_head.fuse.0.unit.conv2.weight"],
                       state["depth_head.scratch.refinenet4.resConfUnit2.conv2.weight"])
    assert torch.equal(p["depth_head.fuse.3.skip_unit.conv1.bias"],
                       state["depth_head.scratch.refinenet1.resConfUnit1.conv1.bias"])
    assert torch.equal(p["point_head.layer_rn.2.weight"],
                       state["point_head.scratch.layer3_rn.weight"])
    # the outputs: depth is channel 0 of VGGT's [depth, confidence], the points channels 0-2
    assert torch.equal(p["depth_head.out.2.weight"],
                       state["depth_head.scratch.output_conv2.2.weight"][:1])
    assert torch.equal(p["point_head.out.2.bias"],
                       state["point_head.scratch.output_conv2.2.bias"][:3])
    # the camera: [t, xyzw, fov_h, fov_w] -> [t, wxyz, fov], the fov across the larger side (W)
    fc2 = state["camera_head.pose_branch.fc2.weight"]
    assert torch.equal(p["camera_head.mlp.fc2.weight"], fc2[[0, 1, 2, 6, 3, 4, 5, 8]])
    embed = state["camera_head.embed_pose.weight"]
    assert torch.equal(p["camera_head.embed_pose.weight"][:, 3], embed[:, 6])
    assert torch.allclose(p["camera_head.embed_pose.weight"][:, 7], embed[:, 7] + embed[:, 8])
    assert any(line.startswith("  skipped  track_head.") for line in lines)
    assert any(line.startswith("  new      gaussian_head.") for line in lines)
    assert sum("->" in line for line in lines) == len(loaded)  # one report line per key loaded


def test_a_pretrained_camera_head_decodes_what_vggt_encodes(tmp_path):
    """VGGT's head with only biases, encoding a known pose, decodes to the same camera here."""
    state = random_state(vggt_layout(VGGT_MICRO))
    state["camera_head.pose_branch.fc2.weight"].zero_()
    q = torch.nn.functional.normalize(torch.tensor([0.1, -0.2, 0.3, 0.9]), dim=0)  # xyzw
    fov = 1.1  # fov_h is VGGT's vertical one; ours spans the larger side, the width here
    state["camera_head.pose_branch.fc2.bias"] = torch.cat([torch.tensor([0.5, -1.0, 2.0]), q,
                                                           torch.tensor([0.7, fov])])
    model, _, _ = load(VGGT_MICRO, state, tmp_path)
    encoding = model.camera_head.mlp(torch.randn(1, 2, 2 * VGGT_MICRO.dec_dim))  # (1, 2, 8)
    R, t, f = model.decode_pose(encoding)
    wxyz = torch.cat([q[3:], q[:3]])
    assert torch.allclose(R[0, 0], nas3r.quat_to_rotmat(wxyz), atol=1e-6)
    assert torch.allclose(t[0, 0], torch.tensor([0.5, -1.0, 2.0])) and abs(f[0, 0] - fov) < 1e-6


def test_mast3r_weights_load_into_both_stacks_and_depth_from_z(tmp_path):
    state = random_state(mast3r_layout(MAST3R_MICRO))
    file = {"model": state, "args": argparse.Namespace(model="AsymmetricMASt3R(...)")}
    path = tmp_path / "mast3r.pth"
    torch.save(file, path)
    model = nas3r.NAS3R(MAST3R_MICRO)
    lines = []
    loaded = train.load_pretrained(path, model, lines.append)
    p = dict(model.named_parameters())
    assert loaded == {n for n in p if n.startswith(("encoder.", "decoder.", "depth_head."))
                      and p[n].numel()}
    skipped = [line for line in lines if line.startswith("  skipped")]
    assert len(loaded) + len(skipped) == len(state)
    assert sum("layer_rn." in s for s in skipped) == 8  # dust3r's aliases, both heads
    assert sum("refinenet4.resConfUnit1" in s for s in skipped) == 8  # built, never called
    assert torch.equal(p["decoder.rest.1.cross.q.weight"],
                       state["dec_blocks2.1.cross_attn.projq.weight"])
    assert torch.equal(p["decoder.first.0.cross.proj.bias"],
                       state["dec_blocks.0.cross_attn.proj.bias"])
    assert torch.equal(p["decoder.first.1.norm_memory.weight"], state["dec_blocks.1.norm_y.weight"])
    assert torch.equal(p["depth_head.rest.project.0.weight"],
                       state["downstream_head2.dpt.act_postprocess.0.0.weight"])
    assert torch.equal(p["depth_head.first.out.2.weight"],  # z: channel 2 of [x, y, z, conf]
                       state["downstream_head1.dpt.head.4.weight"][2:3])
    assert torch.equal(p["depth_head.first.fuse.1.skip_unit.conv1.weight"],
                       state["downstream_head1.dpt.scratch.refinenet3.resConfUnit1.conv1.weight"])


def test_safetensors_and_torch_files_load_the_same(tmp_path):
    state = random_state(vggt_layout(VGGT_MICRO))
    state = {k: v.to(torch.bfloat16) if "blocks.0" in k else v for k, v in state.items()}
    a, _, _ = load(VGGT_MICRO, state, tmp_path, "model.pt")
    b, _, _ = load(VGGT_MICRO, state, tmp_path, "model.safetensors")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert torch.equal(b.encoder.blocks[0].mlp.fc1.weight,
                       state["aggregator.patch_embed.blocks.0.mlp.fc1.weight"].float())


@pytest.mark.parametrize("change,message", [
    (lambda s: s.update({"aggregator.extra_token": torch.zeros(3)}), "'aggregator.extra_token'"),
    (lambda s: s.update({"camera_head.trunk_norm.weight": torch.zeros(7)}),
     r"'camera_head.trunk_norm.weight' has shape \(7,\)"),
    (lambda s: s.pop("aggregator.frame_blocks.1.mlp.fc2.bias"),
     "no weights for decoder.frame_blocks.1.mlp.fc2.bias"),
])
def test_a_checkpoint_that_cannot_map_is_refused_by_key_before_any_change(tmp_path, change,
                                                                          message):
    state = random_state(vggt_layout(VGGT_MICRO))
    change(state)
    torch.manual_seed(0)
    model = nas3r.NAS3R(VGGT_MICRO)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=message):
        train.load_pretrained(tmp_path / "bad.pt", model, lambda line: None)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())


def test_the_wrong_architecture_or_file_is_refused(tmp_path):
    torch.save(random_state(mast3r_layout(MAST3R_MICRO)), tmp_path / "mast3r.pt")
    with pytest.raises(ValueError, match="has no place in this vggt model"):
        train.load_pretrained(tmp_path / "mast3r.pt", nas3r.NAS3R(VGGT_MICRO), print)
    no_table = dataclasses.replace(VGGT_MICRO, enc_pos_table=0)  # RoPE: no table to load into
    torch.save(random_state(vggt_layout(VGGT_MICRO)), tmp_path / "vggt.pt")
    with pytest.raises(ValueError, match="'aggregator.patch_embed.(cls_token|pos_embed)'"):
        train.load_pretrained(tmp_path / "vggt.pt", nas3r.NAS3R(no_table), print)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt: not a readable weights file"):
        train.load_pretrained(tmp_path / "junk.pt", nas3r.NAS3R(VGGT_MICRO), print)
    with pytest.raises(FileNotFoundError, match="missing.pt: no such file"):
        train.load_pretrained(tmp_path / "missing.pt", nas3r.NAS3R(VGGT_MICRO), print)


def test_the_position_table_resizes_bicubically_and_passes_through_at_its_own_grid():
    torch.manual_seed(0)
    encoder = nas3r.Encoder(VGGT_MICRO)
    assert torch.equal(encoder.table(3, 3), encoder.pos_table)
    with torch.no_grad():
        encoder.pos_table[:, 1:] = 0.25  # a constant table stays constant at any grid
    assert torch.allclose(encoder.table(4, 6)[:, 1:], torch.full((1, 24, 32), 0.25), atol=1e-6)
    tokens = encoder(torch.randn(2, 3, 32, 48))
    assert tokens.shape == (2, 4 * 6, 32)


PRETRAINED_RUN = ["--preset", "tiny_camera_head", "--model", "vggt", "--image_size", "32,48",
                  "--patch_size", "8", "--correlation_radius", "0", "--context_baseline", "0",
                  "--enc_dim", "32", "--enc_depth", "1", "--enc_heads", "2",
                  "--enc_registers", "2", "--enc_pos_table", "3", "--dec_dim", "32",
                  "--dec_depth", "2", "--dec_heads", "2", "--n_registers", "2",
                  "--camera_depth", "1", "--camera_heads", "2", "--dpt_hooks", "0,0,1,1",
                  "--dpt_layer_dims", "8,8,16,16", "--dpt_features", "8", "--dpt_hidden", "4",
                  "--point_head", "true", "--sh_degree", "0", "--scale_activation", "relative",
                  "--grad_checkpoint", "false", "--bf16", "false", "--near", "0.5", "--far", "10",
                  "--batch_size", "1", "--val_every", "0", "--threads", "1", "--lpips_weight", "0",
                  "--warmup_steps", "0", "--curriculum", "none"]


def test_a_pretrained_run_trains_that_part_at_a_tenth_of_the_rate_and_resumes(tmp_path, capsys):
    config = train.parse_args(PRETRAINED_RUN)[1]
    assert config == dataclasses.replace(VGGT_MICRO, near=0.5, far=10.0)
    torch.save(random_state(vggt_layout(config)), tmp_path / "vggt.pt")
    run = PRETRAINED_RUN + ["--pretrained", str(tmp_path / "vggt.pt"), "--out_dir",
                            str(tmp_path / "run")]
    train.main(run + ["--max_steps", "3", "--stop_step", "2"])
    assert "tensors loaded" in capsys.readouterr().out
    state = torch.load(tmp_path / "run" / "ckpt.pt", weights_only=True)
    new, pretrained = state["optimizer"]["param_groups"]
    cfg = train.parse_args(run + ["--max_steps", "3"])[0]
    assert new["lr_scale"] == 1.0 and pretrained["lr_scale"] == 0.1
    assert pretrained["lr"] == pytest.approx(0.1 * new["lr"]) and new["lr"] == train.lr_at(1, cfg)
    names = [n for n, _ in nas3r.NAS3R(config).named_parameters()]
    assert len(pretrained["params"]) == sum(not n.startswith("gaussian_head.") for n in names)
    train.main(run + ["--max_steps", "3", "--resume", "true"])  # the groups rebuilt, not reloaded
    assert "tensors loaded" not in capsys.readouterr().out
    state = torch.load(tmp_path / "run" / "ckpt.pt", weights_only=True)
    assert state["step"] == 3
    assert [g["lr_scale"] for g in state["optimizer"]["param_groups"]] == [1.0, 0.1]
    with pytest.raises(SystemExit):
        train.parse_args(run + ["--init", str(tmp_path / "run" / "ckpt.pt")])
