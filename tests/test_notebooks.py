"""The four notebooks run top to bottom in quick mode, and print what their markdown promises.

    python -m pytest tests/test_notebooks.py -q

Each notebook is executed with nbclient in a fresh python3 kernel, from notebooks/ as its working
directory, with NAS3R_QUICK=1 (the same cells, smaller budgets: a few training steps, fewer scenes
and Adam steps); the saved notebooks are not modified. A few minutes for all four on a 2-core
CPU. Training runs write to runs/notebook_0*_quick/ (ignored by git). Besides running without an
error, each notebook's key printed result is checked: a property where one is cheap (the gradient
check passes, a masked model's context outputs do not move when the targets change), else that the
table or figure was produced.
"""
import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def execute(name, monkeypatch):
    """Run notebooks/<name> in quick mode; returns (notebook with outputs, all stdout text)."""
    monkeypatch.setenv("NAS3R_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")  # the notebooks switch to inline themselves
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()  # raises CellExecutionError, with the cell and traceback, on any error
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []) if o.get("output_type") == "stream")
    return nb, text


def n_images(nb):
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
               for o in c.get("outputs", []))


def test_every_notebook_is_tested():
    """A new notebook needs a test below; a renamed one must not silently drop out."""
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(CHECKS)


def check_gaussian_splatting(nb, text):
    assert "quick mode: True" in text
    assert re.search(r"gradcheck of colour, depth and alpha .*: True", text), text[-2000:]
    assert n_images(nb) >= 5  # ellipse, low-pass, SH, compositing, fit


def check_bundle_adjustment(nb, text):
    assert "share below 2 deg" in text and "transl. direction err" in text
    # section 4, beyond_paper.bundle_adjust from a perturbed start and from a far one
    near = re.search(r"bundle adjustment from the near start .*: rot\. error ([\d.]+) -> "
                     r"([\d.]+) deg, transl\. direction error [\d.]+ -> [\d.]+ deg "
                     r"\(medians of 2 pairs\)", text)
    assert near, text[-2000:]
    assert float(near[2]) < float(near[1])  # a few degrees of yaw are corrected
    assert "bundle adjustment from the far start" in text
    assert "match cost never above its start: True" in text  # it keeps its best iterate
    assert n_images(nb) >= 8  # render, pose (2), joint, sweep, landscape, gaps, cost slices


def check_training(nb, text):
    assert re.search(r"this run, step 3 \(\d+ scenes\)", text), text[-2000:]
    assert "pose AUC@20" in text and "depth abs-rel" in text
    # the network alone first; the test-time bundle adjustment in a column of its own, so labelled
    assert re.search(r"^metric\s+network\s+bundle adjustment\s+baseline", text, re.M), text[-2000:]
    assert "bundle adjustment: a test-time tool beyond the paper" in text
    assert re.search(r"^the network alone: PSNR [\d.]+ dB \(copy [\d.]+\)", text, re.M)
    # before and after training: the network's own yaw and depth against the truth
    for name in ("before", "after"):
        assert re.search(rf"^{name} training: median \|yaw error\| [\d.]+ deg \(the identity's "
                         rf"[\d.]+\), median depth correlation -?[\d.]+$", text, re.M), text[-2000:]
    assert n_images(nb) >= 6  # curves, render strips, depth, cameras, before / after (2)
    # the full-scale preset is configured and counted without allocating its weights
    assert re.search(r"NAS3R \(vggt\) at \(224, 224\): [\d.]+ M parameters", text), text[-2000:]


def check_variants(nb, text):
    rows = dict(re.findall(r"^(NAS3R|unmasked attention)\s+(\S+\s+\S+\s+\S+)$", text, re.M))
    assert set(rows) == {"NAS3R", "unmasked attention"}, text[-3000:]
    leak = lambda name: [float(v) for v in rows[name].split()]
    assert leak("NAS3R") == [0.0, 0.0, 0.0]  # masked: context outputs ignore the targets
    assert max(leak("unmasked attention")) > 0  # unmasked: they do not
    assert "seed-to-seed difference" in text
    # a new variant: TinyScaleNAS3R's replaced stage, and a subclass defined in the notebook
    assert "def cameras(self, camera_tokens" in text
    assert ("keeps the rule (no target reaches a context output): UnitSceneNAS3R True, "
            "UnitSceneAllViewsNAS3R False") in text, text[-2000:]
    assert n_images(nb) >= 1  # the bar plot, drawn after train.main has run


CHECKS = {
    "01_gaussian_splatting.ipynb": check_gaussian_splatting,
    "02_photometric_bundle_adjustment.ipynb": check_bundle_adjustment,
    "03_self_supervised_training.ipynb": check_training,
    "04_variants.ipynb": check_variants,
}


@pytest.mark.parametrize("name", sorted(CHECKS))
def test_notebook_runs_in_quick_mode(name, monkeypatch):
    nb, text = execute(name, monkeypatch)
    CHECKS[name](nb, text)
