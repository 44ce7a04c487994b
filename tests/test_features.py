"""Feature layer: the selection rule, classical fallbacks, the cache, and real checkpoint loading."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from histscene.build.filter_targets import cosine_distances, select_targets
from histscene.features import (
    EMBEDDERS,
    CheckpointMismatch,
    encode_cached,
    load_embedder,
    resize_short_center_crop,
)
from histscene.features.classical import ClassicalGlobalEmbedder, ClassicalPatchEncoder, GradientPyramidEmbedder
from histscene.features.truth import precision_recall, roc_auc

# --------------------------------------------------------------------------- synthetic images


def landmark_image(rng: np.random.Generator, h: int = 120, w: int = 160, grey: bool = False) -> np.ndarray:
    """A gate: sky, pillars and a lintel at a random offset/scale, plus noise."""
    img = np.full((h, w, 3), (150, 180, 220), np.float64)
    img[int(h * 0.7) :] = (110, 110, 100)
    s = rng.uniform(0.7, 1.0)
    cx = w / 2 + rng.uniform(-10, 10)
    top, bottom = int(h * (0.7 - 0.55 * s)), int(h * 0.7)
    half, pw = int(w * 0.3 * s), max(3, int(w * 0.06 * s))
    stone = (200, 190, 160)
    for x0 in (int(cx - half), int(cx + half - pw)):
        img[top:bottom, x0 : x0 + pw] = stone
    img[top : top + max(3, int(h * 0.08 * s)), int(cx - half) : int(cx + half)] = stone
    for k in range(4):  # arch mouldings: vertical structure
        x = int(cx - half + (k + 1) * 2 * half / 5)
        img[top : top + int(h * 0.15 * s), x : x + 2] = (120, 110, 90)
    img += rng.normal(0, 6, img.shape)
    if grey:
        img[:] = img.mean(axis=2, keepdims=True) * 0.8 + 20
    return np.clip(img, 0, 255).astype(np.uint8)


def distractor_image(rng: np.random.Generator, h: int = 120, w: int = 160) -> np.ndarray:
    """A road view: asphalt, perspective lane lines and a car-like blob; no gate."""
    img = np.full((h, w, 3), (90, 90, 95), np.float64)
    img[: int(h * 0.35)] = (170, 190, 215)
    yy, xx = np.mgrid[0:h, 0:w]
    for slope in (rng.uniform(0.8, 1.6), -rng.uniform(0.8, 1.6)):
        line = np.abs((xx - w / 2) - slope * (yy - h * 0.35)) < 2
        img[line & (yy > h * 0.35)] = (230, 230, 230)
    y0, x0 = int(rng.uniform(0.5, 0.7) * h), int(rng.uniform(0.1, 0.6) * w)
    img[y0 : y0 + 15, x0 : x0 + 40] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_png(path, img) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img[:, :, ::-1])


# --------------------------------------------------------------------------- the rule


def test_selection_rule_by_hand():
    historic = np.array([[1.0, 0.0], [0.0, 1.0]])  # d_cos = 1 -> threshold 1.5 at alpha 1.5
    contemporary = np.array([[-1.0, 0.0], [-1.0, -0.8], [2.0, 0.1]])
    sel = select_targets(contemporary, historic, alpha=1.5)
    assert sel.max_historic_distance == pytest.approx(1.0)
    assert sel.threshold == pytest.approx(1.5)
    # (-1, 0): 2 to e1, 1 to e2; (-1, -.8): 1 + 1/sqrt(1.64) to e1, 1 + .8/sqrt(1.64) to e2; (2, .1): 1 - 2/sqrt(4.01)
    # to e1
    assert sel.nearest_distance == pytest.approx([1.0, 1 + 0.8 / 1.64**0.5, 1 - 2 / 4.01**0.5])
    assert sel.nearest_index.tolist() == [1, 1, 0]
    assert sel.kept.tolist() == [True, False, True]
    assert select_targets(contemporary, historic, alpha=1.0).kept.tolist() == [True, False, True]
    assert select_targets(contemporary, historic, alpha=0.5).kept.tolist() == [False, False, True]


def test_selection_needs_two_historic_images():
    with pytest.raises(ValueError, match="at least 2 readable historic images.*largest pairwise"):
        select_targets(np.ones((3, 4)), np.ones((1, 4)), alpha=1.5)
    with pytest.raises(ValueError, match="alpha must be positive"):
        select_targets(np.ones((3, 4)), np.eye(4)[:2], alpha=0)


def test_cosine_distance_is_scale_invariant():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(5, 8)), rng.normal(size=(4, 8))
    np.testing.assert_allclose(cosine_distances(3 * a, 0.5 * b), cosine_distances(a, b), atol=1e-12)
    assert np.allclose(np.diag(cosine_distances(a, a)), 0, atol=1e-12)


def test_precision_recall_and_auc_by_hand():
    kept = np.array([True, True, False, False, True])
    truth = np.array([True, False, True, False, True])
    pr = precision_recall(kept, truth)
    assert (pr["tp"], pr["fp"], pr["fn"], pr["tn"]) == (2, 1, 1, 1)
    assert pr["precision"] == pytest.approx(2 / 3) and pr["recall"] == pytest.approx(2 / 3)
    # positives score 3, 1; negatives 2, 0: pairs won 3>2, 3>0, 1>0 of 4 -> 0.75
    assert roc_auc(np.array([3.0, 2.0, 1.0, 0.0]), np.array([True, False, True, False])) == pytest.approx(0.75)
    assert roc_auc(np.array([1.0, 1.0]), np.array([True, False])) == pytest.approx(0.5)
    assert roc_auc(np.array([1.0]), np.array([True])) is None


# --------------------------------------------------------------------------- classical fallbacks


def test_classical_global_separates_landmark_from_distractors():
    rng = np.random.default_rng(0)
    emb = ClassicalGlobalEmbedder()
    historic = emb.encode([landmark_image(rng, grey=True) for _ in range(6)])
    land = emb.encode([landmark_image(rng) for _ in range(10)])
    dist = emb.encode([distractor_image(rng) for _ in range(10)])
    assert historic.shape == (6, emb.dim) and np.allclose(np.linalg.norm(land, axis=1), 1, atol=1e-5)
    nearest = cosine_distances(np.concatenate([land, dist]), historic).min(axis=1)
    auc = roc_auc(-nearest, np.r_[np.ones(10, bool), np.zeros(10, bool)])
    assert auc > 0.9, auc


def test_classical_global_is_robust_to_the_historic_look():
    """Sepia toning, low contrast, gamma and mild grain move an image far less than a change of subject."""
    rng = np.random.default_rng(2)
    emb = ClassicalGlobalEmbedder()
    land = [landmark_image(rng, h=240, w=320) for _ in range(6)]
    dist = [distractor_image(rng, h=240, w=320) for _ in range(6)]
    aged = []
    for im in land:
        grey = im.astype(np.float64).mean(axis=2, keepdims=True) / 255.0
        sepia = (0.25 + 0.5 * grey**1.3) * np.array([255.0, 225.0, 180.0])  # faded, toned, gamma-shifted
        aged.append(np.clip(sepia + rng.normal(0, 3, sepia.shape), 0, 255).astype(np.uint8))
    e_land, e_aged, e_dist = emb.encode(land), emb.encode(aged), emb.encode(dist)
    same = np.diag(cosine_distances(e_land, e_aged))
    other = cosine_distances(e_land, e_dist)
    assert same.max() < np.median(other), (same, np.median(other))


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    """The real demo generator's tiny preset (24 contemporary incl. 4 distractor views, 8 historic)."""
    import dataclasses

    import pandas as pd

    from histscene.config import get_scene_config
    from histscene.features import load_image
    from histscene.layout import SceneLayout
    from histscene.sources import demo

    scene = get_scene_config("demo")
    layout = SceneLayout(tmp_path_factory.mktemp("tinydemo") / "demo")
    source = dataclasses.replace(scene.sources[0], options={"preset": "tiny", "seed": 0})
    rows = demo.ingest(scene=scene, source=source, layout=layout)
    truth = pd.read_parquet(layout.truth_cameras).set_index("image_id")["sees_landmark"]
    c, h = rows[rows["role"] == "contemporary"], rows[rows["role"] == "historic"]
    return {
        "contemporary": [load_image(layout.abs(p)) for p in c["path"]],
        "historic": [load_image(layout.abs(p)) for p in h["path"]],
        "sees_landmark": truth.loc[c["image_id"]].to_numpy(bool),
    }


def test_classical_global_finds_landmark_views_on_the_demo(tiny_demo):
    """Nearest-historic similarity ranks the demo's landmark views above its distractor views."""
    labels = tiny_demo["sees_landmark"]
    assert labels.sum() >= 10 and (~labels).sum() >= 3
    aucs = {}
    for emb in (ClassicalGlobalEmbedder(), GradientPyramidEmbedder()):
        sel = select_targets(emb.encode(tiny_demo["contemporary"]), emb.encode(tiny_demo["historic"]), alpha=1.5)
        aucs[emb.name] = roc_auc(-sel.nearest_distance, labels)
    assert aucs["classical-global"] >= 0.8, aucs  # measured 0.95 (seed 0); chance is 0.5
    assert aucs["classical-global"] > aucs["classical-gradient"] + 0.15, aucs


def test_classical_patch_grid_geometry_and_locality():
    rng = np.random.default_rng(0)
    enc = ClassicalPatchEncoder()
    img = landmark_image(rng, h=300, w=400)
    tokens = enc.encode([img])
    assert tokens.shape == (1, 16, 16, enc.dim) and tokens.dtype == np.float32
    assert np.allclose(np.linalg.norm(tokens, axis=-1), 1, atol=1e-5)
    # change pixels inside crop patch (2, 3) only: near tokens change, far ones do not
    crop = resize_short_center_crop(img)
    changed = crop.copy()
    changed[28:42, 42:56] = 255 - changed[28:42, 42:56]
    a, b = enc.encode([crop, changed])  # a crop is its own crop (224 short side -> resized to 256, cropped)
    diff = np.linalg.norm(a - b, axis=-1)
    assert diff[2, 3] > 0.05
    assert diff[12:, 12:].max() < 1e-6
    assert diff[2, 3] > 10 * diff[8:, 8:].max() + 1e-9


def test_offline_fallback_is_visible(tmp_path, caplog):
    with caplog.at_level(logging.WARNING):
        loaded = load_embedder("clip", options={"offline": True, "cache_dir": str(tmp_path)})
    assert loaded.fallback and loaded.name == "classical-global" and loaded.requested == "clip"
    info = loaded.info()
    assert info["embedder_used"] == "classical-global" and info["fallback"] is True
    assert "not cached" in info["fallback_reason"] and "fallback" in caplog.text
    patch = load_embedder("dinov2", options={"offline": True, "cache_dir": str(tmp_path)})
    assert patch.fallback and patch.name == "classical-patch"
    with pytest.raises(Exception, match="not cached"):
        load_embedder("clip", options={"offline": True, "cache_dir": str(tmp_path)}, allow_fallback=False)
    with pytest.raises(ValueError, match="patch embedder"):
        load_embedder("dinov2", kind="global")
    assert {e.kind for e in EMBEDDERS.values()} == {"global", "patch"}


# --------------------------------------------------------------------------- cache


class CountingEmbedder(ClassicalGlobalEmbedder):
    """The real classical embedder, counting how many images it encodes."""

    def __init__(self):
        super().__init__(long_side=64)
        self.calls = 0

    def encode(self, images):
        self.calls += len(images)
        return super().encode(images)


def test_cache_encodes_each_image_once_and_skips_unreadable(tmp_path, caplog):
    rng = np.random.default_rng(0)
    items = []
    for k in range(3):
        write_png(tmp_path / "img" / f"a{k}.png", landmark_image(rng))
        items.append((f"demo-a{k}", tmp_path / "img" / f"a{k}.png", None))
    (tmp_path / "img" / "bad.png").write_bytes(b"not an image")
    items += [("demo-bad", tmp_path / "img" / "bad.png", None), ("demo-gone", tmp_path / "img" / "gone.png", None)]
    emb = CountingEmbedder()
    with caplog.at_level(logging.WARNING):
        feats, bad = encode_cached(emb, items, cache_root=tmp_path / "cache", progress=False)
    assert sorted(feats) == ["demo-a0", "demo-a1", "demo-a2"] and sorted(bad) == ["demo-bad", "demo-gone"]
    assert "cannot be decoded" in bad["demo-bad"] and "skipping demo-bad" in caplog.text
    assert emb.calls == 3
    again, _ = encode_cached(emb, items, cache_root=tmp_path / "cache", progress=False)
    assert emb.calls == 3  # all from the cache
    for k in feats:
        np.testing.assert_array_equal(again[k], feats[k])
    write_png(tmp_path / "img" / "a1.png", distractor_image(rng))  # new content -> re-encoded
    changed, _ = encode_cached(emb, items, cache_root=tmp_path / "cache", progress=False)
    assert emb.calls == 4 and not np.allclose(changed["demo-a1"], feats["demo-a1"])
    encode_cached(emb, items, cache_root=tmp_path / "cache", progress=False, overwrite=True)
    assert emb.calls == 7
    other = CountingEmbedder()
    other.radii = (1,)  # different parameters -> a different cache folder
    other.dim = other.points + 2 + other._layout.dim
    encode_cached(other, items, cache_root=tmp_path / "cache", progress=False)
    assert other.calls == 3 and len([p for p in (tmp_path / "cache").iterdir() if p.is_dir()]) == 2
    assert not list((tmp_path / "cache").rglob(".*"))  # no temporary files left


# --------------------------------------------------------------------------- real checkpoints


@pytest.fixture(scope="module")
def tiny_clip_configs(tmp_path_factory):
    import open_clip

    folder = tmp_path_factory.mktemp("clipcfg")
    text = {"context_length": 16, "vocab_size": 500, "width": 32, "heads": 2, "layers": 1}
    for name, width in (("hs-test-tiny-clip", 64), ("hs-test-tiny-clip-wide", 128)):
        cfg = {"embed_dim": 32, "vision_cfg": {"image_size": 64, "layers": 2, "width": width, "patch_size": 16},
               "text_cfg": text}  # fmt: skip
        (folder / f"{name}.json").write_text(json.dumps(cfg))
        open_clip.add_model_config(folder / f"{name}.json")
    return "hs-test-tiny-clip", "hs-test-tiny-clip-wide"


def test_clip_loads_a_local_checkpoint(tmp_path, tiny_clip_configs, monkeypatch):
    import open_clip
    import torch

    name, wide = tiny_clip_configs
    torch.manual_seed(3)
    model, _, preprocess = open_clip.create_model_and_transforms(name, pretrained=None)
    ckpt = tmp_path / "tiny_clip.pt"
    torch.save(model.state_dict(), ckpt)
    monkeypatch.setenv("HISTSCENE_CLIP_CHECKPOINT", str(ckpt))
    loaded = load_embedder("clip", options={"model_name": name})
    assert not loaded.fallback and loaded.name == "clip"
    rng = np.random.default_rng(0)
    images = [landmark_image(rng), distractor_image(rng)]
    out = loaded.embedder.encode(images)
    assert out.shape == (2, 32) and np.allclose(np.linalg.norm(out, axis=1), 1, atol=1e-5)
    from PIL import Image

    with torch.no_grad():
        ref = model.eval().encode_image(torch.stack([preprocess(Image.fromarray(i)) for i in images])).numpy()
    np.testing.assert_allclose(out, ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-5)
    assert "tiny_clip.pt" in loaded.info()["description"]["weights"]
    with pytest.raises(CheckpointMismatch, match=r"width 64.*does not fit open_clip hs-test-tiny-clip-wide.*128"):
        load_embedder("clip", options={"model_name": wide})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_embedder("clip", options={"model_name": name, "checkpoint": str(tmp_path / "missing.pt")})


def test_dinov2_loads_a_local_checkpoint(tmp_path):
    import timm
    import torch

    torch.manual_seed(5)
    ref = timm.create_model("vit_small_patch14_dinov2", pretrained=False, img_size=224, num_classes=0).eval()
    ckpt = tmp_path / "dinov2_vits14.pth"
    torch.save(ref.state_dict(), ckpt)
    loaded = load_embedder("dinov2", options={"checkpoint": str(ckpt)})
    assert not loaded.fallback and loaded.embedder.dim == 384
    rng = np.random.default_rng(0)
    img = landmark_image(rng, h=300, w=400)
    tokens = loaded.embedder.encode([img])
    assert tokens.shape == (1, 16, 16, 384)
    crop = resize_short_center_crop(img)
    x = torch.from_numpy(crop).permute(2, 0, 1)[None].float() / 255
    x = (x - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(
        1, 3, 1, 1
    )
    with torch.no_grad():
        expect = ref.forward_features(x)[:, ref.num_prefix_tokens :].reshape(1, 16, 16, 384).numpy()
    np.testing.assert_allclose(tokens, expect, atol=1e-4)
    wrong = tmp_path / "vit_tiny.pth"
    torch.save(timm.create_model("vit_tiny_patch16_224", pretrained=False).state_dict(), wrong)
    with pytest.raises(
        CheckpointMismatch, match=r"embed dim 192.*patch 16 px.*vit_small_patch14_dinov2.*embed dim 384"
    ):
        load_embedder("dinov2", options={"checkpoint": str(wrong)})
