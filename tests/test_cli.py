"""The commands as a user runs them: bad input ends in one line on stderr and a non-zero exit.

    python -m pytest tests/test_cli.py -q      (about a minute: each case starts python)

Every case runs train.py, eval.py or bench.py in a subprocess, as typed at a shell, and checks
that stderr is exactly one line naming the argument or file and what is wrong (no traceback),
and the exit code: 2 for a refused argument, 1 for a file that cannot be used.
"""
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import nas3r

ROOT = Path(__file__).resolve().parent.parent


def run(*argv, cwd=ROOT):
    return subprocess.run([sys.executable, *map(str, argv)], cwd=cwd, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})


def one_line_error(result, code, *words):
    lines = result.stderr.strip().splitlines()
    assert result.returncode == code, (result.returncode, result.stderr[-2000:])
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert all(w in lines[0] for w in words), lines[0]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    config = dataclasses.replace(nas3r.PRESETS["tiny"], image_size=(32, 32))
    path = tmp_path_factory.mktemp("run") / "ckpt.pt"
    torch.save({"model": nas3r.NAS3R(config).state_dict(),
                "model_config": dataclasses.asdict(config), "tiny_scale_config": {},
                "train_config": {"scene_kind": "room", "data": "procedural"}, "step": 0}, path)
    return path


@pytest.mark.parametrize("argv, words", [
    (["--max-steps", "0"], ["--max-steps", "expected > 0", "got 0"]),
    (["--max_steps", "-5"], ["--max-steps", "expected > 0", "got -5"]),
    (["--batch-size", "0"], ["--batch-size", "expected > 0"]),
    (["--n-context", "0"], ["--n-context", "expected >= 1"]),
    (["--lr=-1"], ["--lr", "expected > 0"]),
    (["--image-size", "60,60"], ["--image-size", "patch size 8"]),
    (["--warmup-steps", "ten"], ["--warmup-steps", "invalid int"]),
])
def test_train_refuses_values_that_cannot_work(argv, words, tmp_path):
    result = run(ROOT / "train.py", *argv, "--out-dir", tmp_path)
    one_line_error(result, 2, *words)
    assert not (tmp_path / "ckpt.pt").exists()


def test_train_resume_without_a_checkpoint(tmp_path):
    one_line_error(run(ROOT / "train.py", "--resume", "true", "--out-dir", tmp_path), 1,
                   "--resume", "no checkpoint file")


def test_eval_bad_checkpoints(checkpoint, tmp_path):
    one_line_error(run(ROOT / "eval.py", "--ckpt", tmp_path / "none.pt"), 1, "--ckpt",
                   "no checkpoint file")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(checkpoint.read_bytes()[:5000])
    one_line_error(run(ROOT / "eval.py", "--ckpt", truncated), 1, "--ckpt", "truncated.pt",
                   "not a readable checkpoint")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    one_line_error(run(ROOT / "eval.py", "--ckpt", foreign), 1, "not a train.py checkpoint")


def test_eval_bad_photo_folders(checkpoint, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(run(ROOT / "eval.py", "--ckpt", checkpoint, "--images", empty), 1,
                   "empty", "no images")
    one = tmp_path / "one"
    one.mkdir()
    import imageio.v3 as iio
    import numpy as np
    iio.imwrite(one / "a.png", np.zeros((40, 40, 3), np.uint8))
    one_line_error(run(ROOT / "eval.py", "--ckpt", checkpoint, "--images", one), 1,
                   "--images", "at least 2 images, found 1")
    (one / "x.png").write_text("not an image")
    one_line_error(run(ROOT / "eval.py", "--ckpt", checkpoint, "--images", one), 1,
                   "x.png", "not a readable image file")


def test_eval_and_bench_refuse_bad_arguments(checkpoint, tmp_path):
    one_line_error(run(ROOT / "eval.py", "--ckpt", checkpoint, "--n-scenes", "0"), 2,
                   "--n-scenes", "expected >= 1")
    one_line_error(run(ROOT / "eval.py", "--ckpt", checkpoint, "--fov", "180"), 2,
                   "--fov", "expected degrees in (0, 180)")
    one_line_error(run(ROOT / "eval.py", "--ckpt", checkpoint, "--data", tmp_path / "nowhere"),
                   1, "--data", "no such folder")
    one_line_error(run(ROOT / "bench.py", "--only", "teleport"), 2, "--only", "invalid choice")


def test_debug_shows_the_traceback(tmp_path):
    result = run(ROOT / "eval.py", "--ckpt", tmp_path / "none.pt", "--debug")
    assert result.returncode == 1 and "Traceback" in result.stderr
