"""The pixel-space translation models (CycleGAN, CUT, UNIT, MUNIT): reduced-config smoke tests on synthetic
images (output shapes, a loss that falls on a tiny batch, seeding) and their checkpoints."""

import dataclasses

import numpy as np
import pytest
import torch

from histscene.adapt.pixel import MODELS, PixelCheckpointMismatch, get_preset, load_translator, train_translator
from histscene.errors import HistsceneError

# the term each model's reconstruction-type loss is recorded under (it starts high from a random init)
RECON = {"cyclegan": "cycle", "cut": "nce", "unit": "recon", "munit": "recon"}


def _images(n, seed, grey=False):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        yy, xx = np.mgrid[0:40, 0:48]
        base = np.stack([np.sin(xx / (3 + rng.random() * 4)), np.cos(yy / (2 + rng.random() * 3)), xx / 48 - 0.5], -1)
        im = ((base * 0.4 + 0.5) * 255).clip(0, 255).astype(np.uint8)
        if grey:
            im = np.repeat(im.mean(-1, keepdims=True).astype(np.uint8), 3, -1)
        out.append(im)
    return out


@pytest.mark.parametrize("model", MODELS)
def test_translation_model_smoke(model, tmp_path):
    torch.set_num_threads(1)
    cfg = dataclasses.replace(get_preset(model, "tiny"), steps=25, decay_from=1.0, lr=1e-3)
    hist, targ = _images(3, 0, grey=True), _images(3, 1)
    ckpt = tmp_path / f"{model}.pt"
    tr = train_translator(hist, targ, scene="synthetic", config=cfg, checkpoint=ckpt)
    out = tr.translate(hist[0])
    assert out.dtype == np.uint8 and out.shape == (32, 40, 3)  # shorter side 32 px, sides multiples of 4
    first = np.mean([r[RECON[model]] for r in tr.history[:3]])
    last = np.mean([r[RECON[model]] for r in tr.history[-3:]])
    assert last < 0.8 * first, (first, last)
    assert all(np.isfinite(r["g"]) and np.isfinite(r["d"]) for r in tr.history)
    # seeded: the same inputs give the same weights; the checkpoint gives the same translation
    again, meta = load_translator(ckpt, scene="synthetic", size=32, model=model)
    assert np.array_equal(again.translate(hist[0]), out)
    assert meta["preset"] == "tiny" and meta["size_px"] == 32 and meta["scene"] == "synthetic"


def test_training_is_seeded():
    cfg = dataclasses.replace(get_preset("cyclegan", "tiny"), steps=3)
    hist, targ = _images(2, 0), _images(2, 1)
    a = train_translator(hist, targ, scene="s", config=cfg).translate(hist[1])
    b = train_translator(hist, targ, scene="s", config=cfg).translate(hist[1])
    c = train_translator(hist, targ, scene="s", config=dataclasses.replace(cfg, seed=1)).translate(hist[1])
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_checkpoint_from_another_scene_or_resolution_is_refused(tmp_path):
    cfg = dataclasses.replace(get_preset("cut", "tiny"), steps=1)
    ckpt = tmp_path / "cut.pt"
    train_translator(_images(2, 0), _images(2, 1), scene="alpha", config=cfg, checkpoint=ckpt)
    with pytest.raises(PixelCheckpointMismatch, match="scene 'alpha'"):
        load_translator(ckpt, scene="beta", size=32)
    with pytest.raises(PixelCheckpointMismatch, match="32 px"):
        load_translator(ckpt, scene="alpha", size=128)
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(HistsceneError, match="junk.pt"):
        load_translator(tmp_path / "junk.pt", scene="alpha", size=32)


def test_too_few_images_is_an_error_before_anything_is_written(tmp_path):
    cfg = get_preset("unit", "cpu")
    with pytest.raises(HistsceneError, match="at least 8 historic-train images"):
        train_translator(_images(2, 0), _images(9, 1), scene="s", config=cfg, checkpoint=tmp_path / "u.pt")
    assert not (tmp_path / "u.pt").exists()


def test_presets_shapes():
    for model in MODELS:
        cpu, full = get_preset(model, "cpu"), get_preset(model, "full")
        assert cpu.size == 128 and cpu.res_blocks <= 4 and full.size == 256
    with pytest.raises(HistsceneError, match="unknown translation model"):
        get_preset("pix2pix", "cpu")


def test_assumed_intrinsics_keep_the_contemporary_field_of_view():
    from types import SimpleNamespace

    from baselines.pixel import assumed_intrinsics
    from histscene.data import Intrinsics

    cams = [Intrinsics(model="PINHOLE", width=640, height=480, params=(f, f, 320.0, 240.0), origin="sfm")
            for f in (400.0, 500.0, 600.0)]  # fmt: skip
    scene = SimpleNamespace(contemporary=[SimpleNamespace(intrinsics=c) for c in cams], layout=None)
    K, fov = assumed_intrinsics(scene, 320, 200)
    assert np.isclose(K[0, 0], 250.0) and np.isclose(K[1, 1], 250.0)  # the median 500 px at 640 -> 250 at 320
    assert np.allclose(K[:2, 2], [160.0, 100.0])
    assert np.isclose(fov, np.degrees(2 * np.arctan(320 / 500)))
