"""Tests for data.py: the exact ray caster, every loader's round trip, the sampler and the stream.

Run: python -m pytest tests/test_data.py -q

Each test checks against an independent reference or a property: depths against closed-form
geometry, colours against a reprojection into another view, loaders against files the test
writes itself in each format, the curriculum against its formula.
"""
import json
import math
import random
from dataclasses import replace

import imageio.v3 as iio
import numpy as np
import pytest
import torch

import data
from render import intrinsics, invert_rigid


# ----------------------------------------------------------------------------- helpers

def hand_scene(lo, hi, boxes=(), spheres=()):
    """A SceneSpec with our own geometry (textures borrowed from procedural scene 0)."""
    base = data.build_spec(0, "room", 2, data.ProceduralConfig())
    f = lambda x, shape: torch.tensor(x, dtype=torch.float32).reshape(shape)
    nb, ns = len(boxes), len(spheres)
    return replace(base, room_lo=f(lo, (3,)), room_hi=f(hi, (3,)),
                   box_centres=f([b[0] for b in boxes], (nb, 3)),
                   box_half=f([b[1] for b in boxes], (nb, 3)),
                   box_yaw=f([b[2] for b in boxes], (nb,)), box_materials=torch.arange(nb) % 6,
                   sphere_centres=f([s[0] for s in spheres], (ns, 3)),
                   sphere_radii=f([s[1] for s in spheres], (ns,)),
                   sphere_materials=torch.arange(ns) % 6)


def pose(yaw_deg, pitch_deg, position):
    """c2w (1, 4, 4) turned by yaw about y, then pitch about the camera's x."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    ry = torch.tensor([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                       [-math.sin(yaw), 0, math.cos(yaw)]])
    rx = torch.tensor([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)],
                       [0, math.sin(pitch), math.cos(pitch)]])
    c2w = torch.eye(4)
    c2w[:3, :3], c2w[:3, 3] = ry @ rx, torch.tensor(position)
    return c2w[None]


def lift(depth, K, c2w):
    """World points of every pixel (H*W, 3), written independently of data.camera_rays."""
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
    cam = (torch.linalg.inv(K) @ pix.T).T * depth.reshape(-1, 1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def project(X, K, c2w):
    """Pixel coordinates (P, 2) and z-depth (P,) of world points X (P, 3)."""
    cam = (X - c2w[:3, 3]) @ c2w[:3, :3]
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def small_scene(kind="room", size=(24, 32), frames=(0, 3, 6, 9)):
    return data.ProceduralDataset(kind=kind, image_size=size).scene(1, list(frames))


def to_uint8(images):
    return (images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)  # (V, H, W, 3)


# ----------------------------------------------------------------------------- ray caster

def test_value_noise_matches_trilinear_formula():
    """Noise = sum over the 8 cell corners of (faded) trilinear weight x lattice value."""
    lattice = torch.rand(32, 32, 32, generator=torch.Generator().manual_seed(0))
    q = torch.randn(500, 3, generator=torch.Generator().manual_seed(1)) * 40
    base = torch.floor(q)
    w = (q - base) ** 2 * (3 - 2 * (q - base))
    i = base.long()
    expected = 0
    for corner in range(8):
        d = [(corner >> a) & 1 for a in range(3)]
        weight = torch.prod(torch.stack([w[:, a] if d[a] else 1 - w[:, a] for a in range(3)]), 0)
        expected = expected + weight * lattice[(i[:, 0] + d[0]) % 32, (i[:, 1] + d[1]) % 32,
                                               (i[:, 2] + d[2]) % 32]
    assert torch.allclose(data.value_noise(q, lattice), expected, atol=1e-6)
    assert torch.allclose(data.value_noise(q + 32, lattice), data.value_noise(q, lattice),
                          atol=1e-4)                               # periodic lattice


def test_plane_depth_is_exact():
    """A wall at z = 3.7 has z-depth 3.7 everywhere; a turned camera's lifted pixels lie on it."""
    spec = hand_scene((-100, -100, -100), (100, 100, 3.7))
    K = intrinsics(*torch.tensor([40.0, 50.0, 31.0, 29.0]))
    _, depth = data.ray_cast(spec, torch.eye(4)[None], K, (48, 64))
    assert torch.allclose(depth, torch.full_like(depth, 3.7), atol=1e-5)
    c2w = pose(20, 10, [0.3, -0.2, 0.5])
    _, depth = data.ray_cast(spec, c2w, K, (48, 64))
    X = lift(depth[0], K, c2w[0])
    assert torch.allclose(X[:, 2], torch.full_like(X[:, 2], 3.7), atol=1e-4)


def test_sphere_and_box_depths_are_exact():
    """The centre pixel of an odd-sized image sees a sphere at d - r, box faces at known depths."""
    K = intrinsics(*torch.tensor([30.0, 30.0, 16.5, 16.5]))        # pixel 16's centre: the axis
    room = ((-50, -50, -50), (50, 50, 50))
    _, depth = data.ray_cast(hand_scene(*room, spheres=[((0, 0, 5), 1.0)]), torch.eye(4)[None],
                             K, (33, 33))
    assert abs(depth[0, 16, 16].item() - 4.0) < 1e-5
    assert depth[0, 0, 0] > 40                                     # the corner misses the sphere
    box = hand_scene(*room, boxes=[((0, 0, 6), (1, 1, 0.5), 0.0)])
    _, depth = data.ray_cast(box, torch.eye(4)[None], K, (33, 33))
    assert abs(depth[0, 16, 16].item() - 5.5) < 1e-5
    turned = hand_scene(*room, boxes=[((0, 0, 6), (1, 1, 1), math.pi / 4)])  # an edge faces us
    _, depth = data.ray_cast(turned, torch.eye(4)[None], K, (33, 33))
    assert abs(depth[0, 16, 16].item() - (6 - math.sqrt(2))) < 1e-5


@pytest.mark.parametrize("kind", ["room", "turntable"])
def test_reprojected_pixels_keep_their_colour(kind):
    """A pixel lifted with GT depth and pose lands, in another view, on a pixel of its colour.

    For each lifted point a 1x1 image of view b is ray cast whose principal point puts the point
    exactly on that pixel's centre; where view b sees the same point (equal depth), the colours
    must agree. Forgetting the +0.5 pixel centre makes them disagree.
    """
    ds = data.ProceduralDataset(kind=kind, image_size=(32, 32))
    spec = ds.spec(2)
    scene = ds.scene(2, [0, 6])
    pixels = torch.randperm(32 * 32, generator=torch.Generator().manual_seed(0))[:80]
    X = lift(scene.depth[0], scene.K[0], scene.c2w[0])[pixels]     # (P, 3)

    def colours_in_b(offset):
        uv, z = project(X, scene.K[1], scene.c2w[1])
        K = scene.K[1].repeat(len(X), 1, 1)
        K[:, 0, 2] += offset - uv[:, 0]                           # the point projects to u = offset
        K[:, 1, 2] += offset - uv[:, 1]
        images, depth = data.ray_cast(spec, scene.c2w[1:2].expand(len(X), 4, 4), K, (1, 1))
        return images[:, :, 0, 0], depth[:, 0, 0], z

    colour_a = scene.images[0].reshape(3, -1).T[pixels]            # (P, 3)
    colour_b, depth_b, z = colours_in_b(0.5)
    visible = (depth_b - z).abs() < 1e-3 * z
    assert visible.sum() >= 20
    assert torch.allclose(colour_b[visible], colour_a[visible], atol=1e-4)
    colour_wrong, _, _ = colours_in_b(0.0)                         # pixel corners, not centres
    assert (colour_wrong[visible] - colour_a[visible]).abs().max() > 1e-2


def test_turntable_cameras_look_at_the_centre():
    spec = data.ProceduralDataset(kind="turntable").spec(0)
    eye, forward = spec.c2w[:, :3, 3], spec.c2w[:, :3, 2]
    to_centre = torch.nn.functional.normalize(spec.centre - eye, dim=-1)
    assert torch.allclose((forward * to_centre).sum(-1), torch.ones(len(eye)), atol=1e-6)
    assert (spec.c2w[:, 1, 1] > 0).all()                           # image down is world down
    R = spec.c2w[:, :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5)


def test_procedural_scenes_are_deterministic_and_splits_disjoint():
    a, b = data.ProceduralDataset(image_size=(16, 16)), data.ProceduralDataset(image_size=(16, 16))
    assert torch.equal(a.scene(3).images, b.scene(3).images)
    assert not torch.equal(a.scene(3, [0]).images, a.scene(4, [0]).images)
    full, part = a.scene(3), a.scene(3, [5, 1])                    # only the requested frames
    assert torch.equal(part.images, full.images[[5, 1]]) and torch.equal(part.c2w, full.c2w[[5, 1]])
    test = data.ProceduralDataset("test")
    assert a.seed(len(a) - 1) < test.seed(0) and len(test) == 30
    assert a.name(0) != test.name(0) and test.find(test.name(7)) == 7
    val = data.ProceduralDataset("val", image_size=(16, 16))
    assert test.seed(len(test) - 1) < val.seed(0) and len(val) == 30
    assert val.find("val-000000004") == 4
    with pytest.raises(KeyError):
        val.find(test.name(4))
    assert not torch.equal(val.scene(0, [0]).images,
                           data.ProceduralDataset("test", image_size=(16, 16)).scene(0, [0]).images)
    with pytest.raises(ValueError, match="split"):
        data.ProceduralDataset("valid")
    assert 30 <= a.num_frames(3) <= 60 and len(full) == a.num_frames(3)


@pytest.mark.parametrize("kind", ["room", "turntable"])
def test_depth_range_suits_the_model(kind):
    """Default scenes sit at depths of about 1 to 15 units (the model's near bound is 1)."""
    ds = data.ProceduralDataset(kind=kind, image_size=(12, 12))
    depth = torch.cat([ds.scene(i).depth.flatten() for i in range(6)])
    assert depth.min() > 0.9 and depth.max() < 16
    scaled = data.ProceduralDataset(kind=kind, image_size=(12, 12),
                                    config=data.ProceduralConfig(scale=2.0))
    assert torch.allclose(scaled.scene(0, [0]).depth, 2 * ds.scene(0, [0]).depth, rtol=1e-4)
    assert torch.allclose(scaled.scene(0, [0]).images, ds.scene(0, [0]).images, atol=1e-3)



def test_pure_motion_paths_only_turn_or_only_step():
    """pure_motion 1: every room path either turns on the spot (every centre at the origin) or
    steps without turning (every rotation view 0's, the centres moving); both kinds occur."""
    cfg = data.ProceduralConfig(pure_motion=1.0)
    kinds = []
    for i in range(16):
        c2w = data.ProceduralDataset(kind="room", config=cfg).spec(i).c2w  # (F, 4, 4)
        R, centres = c2w[:, :3, :3], c2w[:, :3, 3]
        turns = bool(centres.abs().max() < 1e-6)
        steps = bool((R - R[:1]).abs().max() < 1e-6 and centres[-1].norm() > 0.5)
        assert turns != steps, i
        kinds.append(turns)
    assert 0 < sum(kinds) < len(kinds)
    walks = data.ProceduralDataset(kind="room").spec(0).c2w         # the default: neither
    assert walks[:, :3, 3].abs().max() > 0.1
    assert (walks[:, :3, :3] - walks[:1, :3, :3]).abs().max() > 0.01


def test_well_posed_scenes_are_wider_and_nearer_than_walks():
    """The "well_posed" training scenes: FOV 75-100 degrees and nearer surfaces than the walks;
    both share the generator, and the walks are ProceduralConfig()'s."""
    assert data.SCENE_CONFIGS["walks"] == data.ProceduralConfig()
    wide = data.ProceduralDataset(kind="room", image_size=(16, 16),
                                  config=data.SCENE_CONFIGS["well_posed"])
    walks = data.ProceduralDataset(kind="room", image_size=(16, 16))
    assert all(75 <= math.degrees(wide.spec(i).fov) <= 100 for i in range(8))
    near = lambda ds: torch.stack([ds.scene(i, [0]).depth.median() for i in range(8)]).median()
    assert near(wide) < 0.8 * near(walks)


# ----------------------------------------------------------------------------- geometry helpers

def test_resize_crop_matches_a_render_at_the_adjusted_intrinsics():
    """The resized image is best explained by a render at its K: half-pixel shifts fit worse.

    Smooth textures keep the antialiased resize close to the point-sampled render.
    """
    cfg = data.ProceduralConfig(wall_texture=(0.15, 0.3), object_texture=(0.3, 0.6))
    ds = data.ProceduralDataset(kind="room", image_size=(64, 96), config=cfg)
    scene, spec = ds.scene(0, [0]), ds.spec(0)
    small = data.resize_crop(scene, (32, 32))                      # scale 1/2, crop 16 columns
    K = scene.K[0]
    assert torch.allclose(small.K[0], torch.tensor([[K[0, 0] / 2, 0, K[0, 2] / 2 - 8],
                                                    [0, K[1, 1] / 2, K[1, 2] / 2], [0, 0, 1]]))
    errors = {}
    for dx in (-0.5, 0.0, 0.5):
        for dy in (-0.5, 0.0, 0.5):
            shifted = small.K.clone()
            shifted[:, 0, 2] += dx
            shifted[:, 1, 2] += dy
            render, _ = data.ray_cast(spec, scene.c2w, shifted, (32, 32))
            errors[dx, dy] = (small.images - render).abs().mean().item()
    best = errors.pop((0.0, 0.0))
    assert best < 0.035 and best * 1.2 < min(errors.values())
    assert small.images.shape == (1, 3, 32, 32) and small.depth.shape == (1, 32, 32)


def test_hflip_mirrors_projections():
    """In a flipped scene a lifted pixel projects to the mirror image (W - u) of where it did."""
    scene = small_scene(frames=(0, 5))
    K = scene.K.clone()
    K[:, 0, 2] += 3.0                                              # off-centre: cx must mirror too
    scene = replace(scene, K=K)
    flipped = data.hflip(scene)
    W = scene.images.shape[-1]
    X = lift(scene.depth[0], scene.K[0], scene.c2w[0])
    Xf = lift(flipped.depth[0], flipped.K[0], flipped.c2w[0])
    uv, z = project(X, scene.K[1], scene.c2w[1])
    uvf, zf = project(Xf, flipped.K[1], flipped.c2w[1])
    u_mirror = W - uv[:, 0].reshape(24, 32).flip(-1).flatten()
    assert torch.allclose(uvf[:, 0], u_mirror, atol=1e-3)
    assert torch.allclose(zf, z.reshape(24, 32).flip(-1).flatten(), atol=1e-4)
    twice = data.hflip(flipped)
    assert torch.equal(twice.images, scene.images) and torch.allclose(twice.c2w, scene.c2w)
    assert torch.allclose(torch.linalg.det(flipped.c2w[:, :3, :3]), torch.ones(2))


# ----------------------------------------------------------------------------- format round trips

def write_chunks(folder, scenes, quality=95):
    """pixelSplat layout: folder/test/000000.torch ... and index.json."""
    split = folder / "test"
    split.mkdir(parents=True)
    index = {}
    for k, scene in enumerate(scenes):
        H, W = scene.images.shape[-2:]
        K, w2c = scene.K, invert_rigid(scene.c2w)
        norm = torch.stack([K[:, 0, 0] / W, K[:, 1, 1] / H, K[:, 0, 2] / W, K[:, 1, 2] / H], -1)
        cameras = torch.cat([norm, torch.zeros(len(K), 2), w2c[:, :3].reshape(-1, 12)], -1)
        images = [torch.frombuffer(bytearray(iio.imwrite("<bytes>", im, extension=".jpg",
                                                          quality=quality)), dtype=torch.uint8)
                  for im in to_uint8(scene.images)]
        item = {"key": scene.name, "url": "", "timestamps": torch.arange(len(K)),
                "cameras": cameras, "images": images}
        torch.save([item], split / f"{k:06d}.torch")
        index[scene.name] = f"{k:06d}.torch"
    (split / "index.json").write_text(json.dumps(index))
    return split


def assert_same(loaded, scene, image_atol):
    assert torch.allclose(loaded.c2w, scene.c2w, atol=1e-5)
    assert torch.allclose(loaded.K, scene.K, atol=1e-4)
    assert (loaded.images - scene.images).abs().mean() < image_atol


def test_chunk_round_trip(tmp_path):
    scenes = [replace(small_scene(), name="a"), replace(small_scene("turntable"), name="b")]
    folder = write_chunks(tmp_path, scenes)
    ds = data.ChunkDataset(tmp_path, "test")
    assert len(ds) == 2 and ds.num_frames(ds.find("b")) == 4
    loaded = ds.scene(ds.find("b"))
    assert_same(loaded, scenes[1], 0.1)                            # JPEG: chroma subsampling
    jpeg = torch.load(folder / "000001.torch", weights_only=True)[0]["images"][2]
    decoded = iio.imread(jpeg.numpy().tobytes())                   # an independent decode
    assert torch.equal(loaded.images[2], torch.from_numpy(decoded).permute(2, 0, 1) / 255)
    part = ds.scene(ds.find("a"), [2, 0])
    assert torch.allclose(part.c2w, scenes[0].c2w[[2, 0]], atol=1e-5)
    listed = list(data.load_scenes(tmp_path, split="test"))
    assert [s.name for s in listed] == ["a", "b"]
    assert_same(listed[0], scenes[0], 0.1)
    resized = data.ChunkDataset(tmp_path, "test", image_size=(12, 12)).scene(0)
    assert resized.images.shape == (4, 3, 12, 12)


def write_png_frames(folder, scene, names):
    folder.mkdir(parents=True, exist_ok=True)
    for name, im in zip(names, to_uint8(scene.images)):
        iio.imwrite(folder / name, im)


def test_blender_round_trip_composites_alpha(tmp_path):
    scene = small_scene("turntable")
    spec = data.ProceduralDataset(kind="turntable").spec(1)
    H, W = scene.images.shape[-2:]
    rgba = np.concatenate([to_uint8(scene.images), np.full((4, H, W, 1), 255, np.uint8)], -1)
    rgba[:, :5, :, 3] = 0                                          # a transparent band on top
    (tmp_path / "train").mkdir()
    frames = []
    for k, im in enumerate(rgba):
        iio.imwrite(tmp_path / "train" / f"r_{k}.png", im)
        frames.append({"file_path": f"./train/r_{k}",                # Blender omits the suffix
                       "transform_matrix": (scene.c2w[k] @ data.GL_TO_CV).tolist()})
    (tmp_path / "transforms_train.json").write_text(json.dumps(
        {"camera_angle_x": spec.fov, "frames": frames}))
    loaded = data.load_blender(tmp_path, "train", background=(0.0, 1.0, 0.0))
    assert torch.allclose(loaded.c2w, scene.c2w, atol=1e-6)
    assert torch.allclose(loaded.K, scene.K, atol=1e-4)
    assert torch.allclose(loaded.images[:, :, 5:], scene.images[:, :, 5:], atol=0.5 / 255 + 1e-6)
    assert torch.equal(loaded.images[:, :, :5], torch.tensor([0.0, 1.0, 0.0])[:, None, None]
                       .expand(4, 3, 5, W))
    (detected,) = data.load_scenes(tmp_path / "transforms_train.json", background=(0, 1, 0))
    assert torch.equal(detected.images, loaded.images)
    # the OpenGL -> OpenCV conversion: loaded turntable cameras look at the centre
    to_centre = torch.nn.functional.normalize(-loaded.c2w[:, :3, 3], dim=-1)
    assert torch.allclose((loaded.c2w[:, :3, 2] * to_centre).sum(-1), torch.ones(4), atol=1e-5)


def test_blender_identity_camera_looks_down_minus_z(tmp_path):
    """An OpenGL camera at identity looks along world -z with world +y up on the image."""
    iio.imwrite(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "transforms_val.json").write_text(json.dumps(
        {"camera_angle_x": 1.0, "frames": [{"file_path": "a.png",
                                            "transform_matrix": np.eye(4).tolist()}]}))
    c2w = data.load_blender(tmp_path, "val").c2w[0]
    assert torch.equal(c2w[:3, 2], torch.tensor([0.0, 0.0, -1.0]))  # forward
    assert torch.equal(c2w[:3, 1], torch.tensor([0.0, -1.0, 0.0]))  # image down


def test_ngp_round_trip_rescales_intrinsics(tmp_path):
    scene = small_scene()
    H, W = scene.images.shape[-2:]
    write_png_frames(tmp_path / "images", scene, [f"{k:04d}.png" for k in range(4)])
    K = scene.K[0]
    meta = {"fl_x": 2 * K[0, 0].item(), "fl_y": 2 * K[1, 1].item(), "cx": 2 * K[0, 2].item(),
            "cy": 2 * K[1, 2].item(), "w": 2 * W, "h": 2 * H,    # written for 2x the images
            "frames": [{"file_path": f"images/{k:04d}.png",
                        "transform_matrix": (scene.c2w[k] @ data.GL_TO_CV).tolist()}
                       for k in range(4)]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    loaded = data.load_ngp(tmp_path)
    assert_same(loaded, scene, 1 / 255)
    (detected,) = data.load_scenes(tmp_path)
    assert torch.equal(detected.K, loaded.K)


def write_llff(folder, scene, full_size):
    """poses_bounds.npy with hwf of the full-size images; columns [down, right, back]."""
    R, t = scene.c2w[:, :3, :3], scene.c2w[:, :3, 3]
    llff_R = torch.stack([R[:, :, 1], R[:, :, 0], -R[:, :, 2]], -1)
    H, W = full_size
    f = scene.K[:, 0, 0] * W / scene.images.shape[-1]
    hwf = torch.stack([torch.full_like(f, H), torch.full_like(f, W), f], -1)[..., None]
    poses = torch.cat([llff_R, t[..., None], hwf], -1)             # (N, 3, 5)
    bounds = torch.tensor([[0.5, 20.0]]).expand(len(f), 2)
    np.save(folder / "poses_bounds.npy", torch.cat([poses.reshape(-1, 15), bounds], -1).numpy())


def test_llff_round_trip_rescales_to_loaded_images(tmp_path):
    scene = small_scene()                                          # K centred, as LLFF assumes
    write_llff(tmp_path, scene, full_size=(48, 64))
    write_png_frames(tmp_path / "images_2", scene, [f"IMG_{k}.png" for k in range(4)])
    loaded = data.load_llff(tmp_path, factor=2)
    assert_same(loaded, scene, 1 / 255)
    (detected,) = data.load_scenes(tmp_path, factor=2)
    assert torch.equal(detected.c2w, loaded.c2w)
    # only images_2/ exists: it is what loads without a factor too
    assert torch.equal(data.load_llff(tmp_path).images, loaded.images)
    with pytest.raises(FileNotFoundError, match="--llff-factor 4"):
        data.load_llff(tmp_path, factor=4)


def test_llff_picks_the_smallest_copy_that_covers_the_input(tmp_path):
    """Several images_N/: the smallest copy at least as large as image_size (full 48 x 64 /
    N), else the largest copy; images/ wins whenever it exists."""
    scene = small_scene()                                          # 24 x 32 frames
    write_llff(tmp_path, scene, full_size=(96, 128))
    for n in (2, 4, 8):
        (tmp_path / f"images_{n}").mkdir()
    assert data.llff_folder(tmp_path, None, (24, 32), 96, 128).name == "images_4"
    assert data.llff_folder(tmp_path, None, (12, 16), 96, 128).name == "images_8"
    assert data.llff_folder(tmp_path, None, (90, 120), 96, 128).name == "images_2"
    assert data.llff_folder(tmp_path, 8, (90, 120), 96, 128).name == "images_8"
    (tmp_path / "images").mkdir()
    assert data.llff_folder(tmp_path, None, (24, 32), 96, 128).name == "images"


def test_llff_forward_facing_camera_looks_along_plus_z(tmp_path):
    """Hand-written LLFF pose of a camera with image-down = world +y, right = +x, back = -z."""
    pose = np.array([[0, 1, 0, 0.1, 8], [1, 0, 0, 0.2, 8], [0, 0, -1, 0.3, 10.0]])
    np.save(tmp_path / "poses_bounds.npy", np.concatenate([pose.reshape(1, 15), [[1, 9]]], 1))
    (tmp_path / "images").mkdir()
    iio.imwrite(tmp_path / "images" / "a.png", np.zeros((8, 8, 3), np.uint8))
    loaded = data.load_llff(tmp_path)
    assert torch.equal(loaded.c2w[0, :3, :3], torch.eye(3))
    assert torch.allclose(loaded.c2w[0, :3, 3], torch.tensor([0.1, 0.2, 0.3]))
    assert torch.allclose(loaded.K[0], torch.tensor([[10.0, 0, 4], [0, 10, 4], [0, 0, 1]]))


def test_image_folder_round_trip(tmp_path):
    scene = small_scene()
    write_png_frames(tmp_path, scene, ["b.png", "a.png", "c.png", "d.png"])
    (tmp_path / "notes.txt").write_text("not an image")
    loaded = data.load_image_folder(tmp_path)
    assert loaded.c2w is None and loaded.K is None
    assert torch.allclose(loaded.images[1], scene.images[0], atol=0.5 / 255 + 1e-6)  # sorted
    (detected,) = data.load_scenes(tmp_path, image_size=(12, 12))
    assert detected.images.shape == (4, 3, 12, 12)


# ----------------------------------------------------------------------------- view sampler

def test_curriculum_bounds_at_start_middle_end():
    paper = data.CURRICULA["paper"]
    assert paper.gap_bounds(0) == (10, 10)
    assert paper.gap_bounds(100_000) == (18, 50)                   # 10 + 7.5 rounds to 18
    assert paper.gap_bounds(200_000) == (25, 90)
    assert paper.gap_bounds(10 ** 7) == (25, 90)
    proc = data.CURRICULA["procedural"]
    assert proc.gap_bounds(0) == (4, 6) and proc.gap_bounds(proc.ramp_steps) == (8, 16)


def test_sampled_views_follow_the_rules():
    rng = random.Random(0)
    sampler = data.ViewSampler(n_context=3, n_target=2)
    for step in (0, 5_000, 20_000):
        lo, hi = sampler.gap_bounds(step)
        for _ in range(50):
            context, target = sampler.sample(60, step, rng)
            gap = context[-1] - context[0]
            assert lo <= gap <= hi and context == sorted(context) and len(set(context)) == 3
            assert all(context[0] < t < context[-1] for t in target)
            assert not set(target) & set(context) and len(set(target)) == 2
    fixed = data.ViewSampler(fixed_gap=10, n_target=3)
    for _ in range(5):
        context, target = fixed.sample(40, 0, rng)
        assert context[1] - context[0] == 10 and len(target) == 3
    context, _ = fixed.sample(7, 0, rng)                           # clamped to the scene
    assert context == [0, 6]
    with pytest.raises(ValueError, match="too short"):
        fixed.sample(4, 0, rng)
    inclusive = data.ViewSampler(n_target=1, target_inclusive=True)
    hits = [inclusive.sample(30, 0, rng) for _ in range(200)]
    assert any(t[0] in c for c, t in hits)                         # targets may be outer frames


# ----------------------------------------------------------------------------- training stream

class FlakySource(data.ProceduralDataset):
    """Scenes whose index is a multiple of 3 fail to load, as a corrupt file would."""

    def scene(self, i, frames=None):
        if i % 3 == 0:
            raise ValueError(f"scene {i}: corrupt")
        return super().scene(i, frames)


def test_train_stream_is_deterministic_and_splits_ranks():
    source = data.ProceduralDataset(image_size=(16, 16))
    sampler = data.ViewSampler(n_target=2)
    a = data.TrainStream(source, sampler, batch_size=2, seed=1).next(7)
    b = data.TrainStream(source, sampler, batch_size=2, seed=1).next(7)
    assert torch.equal(a.images, b.images) and a.names == b.names and a.frames == b.frames
    assert a.images.shape == (2, 4, 3, 16, 16) and a.depth.shape == (2, 4, 16, 16)
    assert torch.allclose(a.c2w[:, 0], torch.eye(4).expand(2, 4, 4), atol=1e-6)
    ranks = [data.TrainStream(source, sampler, 2, 1, rank=r, world_size=2).next(7) for r in (0, 1)]
    for r, batch in enumerate(ranks):
        assert all(source.find(n) % 2 == r for n in batch.names)
    assert data.TrainStream(source, sampler, 2, 2).next(7).names != a.names


def test_train_stream_skips_and_counts_bad_scenes():
    stream = data.TrainStream(FlakySource(n_scenes=30, image_size=(8, 8)), data.ViewSampler(),
                              batch_size=4, seed=0)
    with pytest.warns(UserWarning, match="skipping scene"):
        for step in range(3):
            batch = stream.next(step)
            assert all(FlakySource.find(stream.source, n) % 3 for n in batch.names)
    assert stream.n_skipped > 0
    state = stream.state_dict()
    resumed = data.TrainStream(stream.source, data.ViewSampler(), 4, 0)
    resumed.load_state_dict(state)
    assert resumed.n_skipped == stream.n_skipped
    broken = data.TrainStream(FlakySource(n_scenes=3), data.ViewSampler(), 1, 0, world_size=3)
    with pytest.raises(RuntimeError, match="draws failed"), pytest.warns(UserWarning):
        broken.next(0)                                             # rank 0 only sees scene 0


def test_scene_list_feeds_stream_and_index():
    """Loaded scenes (any format) train and evaluate through SceneList like procedural ones."""
    scenes = [replace(small_scene(frames=range(12)), name=n) for n in ("p", "q")]
    source = data.SceneList(scenes)
    batch = data.TrainStream(source, data.ViewSampler(), 2, 0, flip_prob=0.0).next(0)
    k = source.find(batch.names[0])
    assert torch.equal(batch.images[0], scenes[k].images[batch.frames[0]])
    index = data.make_eval_index(source, gaps=(6,), n_targets=2)
    assert set(index) == {"p", "q"} and all(e["gap"] == 6 for e in index.values())


def test_flip_prob_one_mirrors_every_scene():
    source = data.ProceduralDataset(image_size=(8, 8))
    plain = data.TrainStream(source, data.ViewSampler(), 2, 3, flip_prob=0.0).next(0)
    flipped = data.TrainStream(source, data.ViewSampler(), 2, 3, flip_prob=1.0).next(0)
    assert torch.equal(flipped.images, plain.images.flip(-1))
    assert torch.allclose(flipped.K[..., 0, 2], 8 - plain.K[..., 0, 2])


# ----------------------------------------------------------------------------- evaluation index

def test_eval_index_round_trip(tmp_path):
    test = data.ProceduralDataset("test", n_scenes=6, n_frames=(30, 40))
    index = data.make_eval_index(test, gaps=(5, 10, 15), n_targets=3)
    assert index == data.make_eval_index(test, gaps=(5, 10, 15), n_targets=3)
    assert [e["gap"] for e in index.values()] == [5, 10, 15, 5, 10, 15]
    for e in index.values():
        assert e["context"][1] - e["context"][0] == e["gap"] and len(e["target"]) == 3
        assert all(e["context"][0] < t < e["context"][1] for t in e["target"])
    data.save_index(index, tmp_path / "index.json")
    assert data.load_index(tmp_path / "index.json") == index
    short = data.ProceduralDataset("test", n_scenes=2, n_frames=4)
    assert list(data.make_eval_index(short).values()) == [None, None]
    (tmp_path / "bad.json").write_text(json.dumps({"x": {"context": [1], "target": [2]}}))
    with pytest.raises(ValueError, match="entry 'x'"):
        data.load_index(tmp_path / "bad.json")


# ----------------------------------------------------------------------------- bad input

def test_missing_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="transforms_train.json"):
        data.load_blender(tmp_path)
    (tmp_path / "transforms_train.json").write_text(json.dumps(
        {"camera_angle_x": 1.0, "frames": [{"file_path": "./train/r_0",
                                            "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(FileNotFoundError, match="r_0.png"):
        data.load_blender(tmp_path)
    with pytest.raises(FileNotFoundError, match="index.json"):
        (tmp_path / "c" / "train").mkdir(parents=True)
        data.ChunkDataset(tmp_path / "c")
    with pytest.raises(FileNotFoundError, match="poses_bounds.npy"):
        data.load_llff(tmp_path)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        data.load_scenes(tmp_path / "nowhere")


def test_corrupt_jpeg_names_chunk_and_frame(tmp_path):
    scene = replace(small_scene(frames=(0, 1)), name="k")
    folder = write_chunks(tmp_path, [scene])
    chunk = torch.load(folder / "000000.torch", weights_only=True)
    chunk[0]["images"][1] = chunk[0]["images"][1][:40]             # truncated JPEG
    torch.save(chunk, folder / "000000.torch")
    ds = data.ChunkDataset(tmp_path, "test")
    assert ds.scene(0, [0]).images.shape[0] == 1                   # the good frame still loads
    with pytest.raises(ValueError, match=r"000000.torch: scene 'k' frame 1: cannot decode JPEG"):
        ds.scene(0)
    stream = data.TrainStream(ds, data.ViewSampler(n_context=2, n_target=0, gap_min_start=1,
                                                   gap_min_end=1, gap_max_start=1,
                                                   gap_max_end=1), 1, 0, max_skips=3)
    with pytest.raises(RuntimeError), pytest.warns(UserWarning, match="frame 1"):
        stream.next(0)
    assert stream.n_skipped == 3


class NotATensor:
    pass


def test_wrong_camera_shapes_and_unsafe_chunks(tmp_path):
    folder = write_chunks(tmp_path, [replace(small_scene(frames=(0, 1)), name="k")])
    chunk = torch.load(folder / "000000.torch", weights_only=True)
    chunk[0]["cameras"] = chunk[0]["cameras"][:, :17]
    torch.save(chunk, folder / "000000.torch")
    with pytest.raises(ValueError, match=r"cameras must be \(N, 18\), got \(2, 17\)"):
        data.ChunkDataset(tmp_path, "test").scene(0)
    torch.save([{"key": NotATensor()}], folder / "000000.torch")   # would need pickle code
    with pytest.raises(ValueError, match="cannot read chunk"):
        data.ChunkDataset(tmp_path, "test").scene(0)
    np.save(tmp_path / "poses_bounds.npy", np.zeros((3, 16)))
    with pytest.raises(ValueError, match=r"\(N, 17\)"):
        data.load_llff(tmp_path)
    iio.imwrite(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "transforms_train.json").write_text(json.dumps(
        {"camera_angle_x": 1.0, "frames": [{"file_path": "a.png",
                                            "transform_matrix": np.eye(3).tolist()}]}))
    with pytest.raises(ValueError, match="frame 0: transform_matrix must be 4x4 or 3x4"):
        data.load_blender(tmp_path)
    with pytest.raises(ValueError, match=r"c2w must be \(2, 4, 4\)"):
        data.Scene(torch.zeros(2, 3, 4, 4), torch.zeros(2, 3, 4), torch.zeros(2, 3, 3))


def test_unknown_format_is_refused(tmp_path):
    (tmp_path / "readme.txt").write_text("hello")
    with pytest.raises(ValueError, match="unknown dataset format"):
        data.load_scenes(tmp_path)
    with pytest.raises(ValueError, match="unknown dataset file"):
        data.load_scenes(tmp_path / "readme.txt")
