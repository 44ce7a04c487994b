"""The embedding-space CycleGAN: shapes, a falling loss, seeding, checkpoints and their checks, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from histscene.adapt import (
    AdaptCheckpointMismatch,
    adapt_tokens,
    get_preset,
    load_checkpoint,
    train_token_cyclegan,
)
from histscene.adapt.token_cyclegan import make_discriminator, make_generator


def _domains(n_h=6, n_m=6, shape=(8, 8, 12), seed=0):
    """Two synthetic token domains: the "historic" one is the modern one scaled, shifted and blurred per channel."""
    rng = np.random.default_rng(seed)
    m = rng.standard_normal((n_m, *shape)).astype(np.float32)
    base = rng.standard_normal((n_h, *shape)).astype(np.float32)
    h = 0.5 * base + 1.5 + 0.3 * np.roll(base, 1, axis=-1)
    return h.astype(np.float32), m


def _cfg(**kw):
    return dataclasses.replace(get_preset("tiny"), **kw)


def test_networks_keep_the_grid_shape():
    import torch

    g = make_generator(12, width=8, levels=2)
    d = make_discriminator(12, width=8, layers=2)
    x = torch.randn(3, 12, 16, 16)
    assert g(x).shape == (3, 12, 16, 16)
    torch.testing.assert_close(g(x), x)  # the zero-initialised output layer: identity at the start
    assert d(x).shape == (3, 1, 4, 4)


def test_training_on_a_tiny_batch_lowers_the_generator_loss_and_adapts_shapes():
    h, m = _domains()
    model = train_token_cyclegan(h, m, scene="synthetic", backbone="xfeat", config=_cfg(steps=30, log_every=5))
    first, last = model.history[0], model.history[-1]
    assert last["loss_g"] < first["loss_g"]
    assert model.step == 30 and model.grid_shape == (8, 8, 12)
    out = adapt_tokens(model, h[:3])
    assert out.shape == (3, 8, 8, 12) and out.dtype == np.float32 and np.isfinite(out).all()
    # translated historic grids move towards the modern domain's statistics (mean 0, the historic mean is 1.5)
    assert abs(out.mean() - m.mean()) < abs(h.mean() - m.mean())


def test_same_seed_same_model_other_seed_other_model():
    h, m = _domains()
    a = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=4, log_every=1))
    b = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=4, log_every=1))
    c = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=4, log_every=1, seed=1))
    assert [r["loss_g"] for r in a.history] == [r["loss_g"] for r in b.history]
    np.testing.assert_array_equal(adapt_tokens(a, h), adapt_tokens(b, h))
    assert not np.array_equal(adapt_tokens(a, h), adapt_tokens(c, h))


def test_instance_noise_is_seeded_decays_to_zero_and_changes_training():
    import torch

    from histscene.adapt.token_cyclegan import _instance_noise

    cfg = _cfg(steps=10, disc_noise=0.5)
    x = torch.zeros(2, 12, 8, 8)
    first, again = _instance_noise(cfg, 0)(x), _instance_noise(cfg, 0)(x)
    torch.testing.assert_close(first, again)  # seeded by (seed, step)
    assert 0.4 < float(first.std()) < 0.6  # the configured std at step 0
    assert 0.2 < float(_instance_noise(cfg, 5)(x).std()) < 0.3  # half-way: half of it
    assert torch.equal(_instance_noise(cfg, 10)(x), x) and torch.equal(_instance_noise(_cfg(steps=10), 0)(x), x)
    h, m = _domains()
    plain = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=4, log_every=1))
    noisy = [train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=4, log_every=1, disc_noise=1.0))
             for _ in range(2)]  # fmt: skip
    assert [r["loss_d"] for r in noisy[0].history] == [r["loss_d"] for r in noisy[1].history]
    assert [r["loss_d"] for r in noisy[0].history] != [r["loss_d"] for r in plain.history]


def test_r1_penalty_softens_the_discriminators_repeats_and_leaves_the_digest_alone_when_off():
    from histscene.adapt.token_cyclegan import config_digest, trained_fields

    h, m = _domains()
    plain = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=6, log_every=1))
    r1 = [train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=6, log_every=1, r1_gamma=10.0))
          for _ in range(2)]  # fmt: skip
    assert [r["loss_d"] for r in r1[0].history] == [r["loss_d"] for r in r1[1].history]
    # the penalty is part of the discriminators' loss: from the first step on it is larger than without it
    assert r1[0].history[0]["loss_d"] > plain.history[0]["loss_d"]
    assert "r1_gamma" not in trained_fields(_cfg()) and "r1_gamma" in trained_fields(_cfg(r1_gamma=1.0))
    assert config_digest(_cfg()) != config_digest(_cfg(r1_gamma=1.0))


def test_checkpoint_round_trip_records_scene_backbone_and_shape(tmp_path):
    h, m = _domains()
    path = tmp_path / "cyclegan.pt"
    model = train_token_cyclegan(
        h, m, scene="demo", backbone="xfeat", config=_cfg(steps=6, save_every=3), checkpoint=path,
        backbone_description={"embedder": "xfeat", "weights": {"sha256": "abc"}},
    )  # fmt: skip
    loaded, states = load_checkpoint(path, scene="demo", backbone="xfeat", grid_shape=(8, 8, 12))
    assert loaded.step == 6 and set(states) == {"g", "d"}
    assert loaded.backbone_description["weights"]["sha256"] == "abc"
    np.testing.assert_allclose(adapt_tokens(loaded, h), adapt_tokens(model, h), atol=1e-6)
    with pytest.raises(AdaptCheckpointMismatch, match="scene 'demo', not 'montbenon'"):
        load_checkpoint(path, scene="montbenon")
    with pytest.raises(AdaptCheckpointMismatch, match="backbone 'xfeat', not 'dinov2'"):
        load_checkpoint(path, backbone="dinov2")
    with pytest.raises(AdaptCheckpointMismatch, match=r"grid shape \(H, W, C\) \(8, 8, 12\), not \(16, 16, 384\)"):
        load_checkpoint(path, grid_shape=(16, 16, 384))
    with pytest.raises(AdaptCheckpointMismatch, match="backbone 'xfeat', not 'aliked'"):
        adapt_tokens(loaded, h, backbone="aliked")
    with pytest.raises(AdaptCheckpointMismatch, match="grid shape"):
        adapt_tokens(loaded, np.zeros((1, 8, 8, 64), np.float32))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(AdaptCheckpointMismatch, match="junk.pt: not a readable token CycleGAN checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


def test_an_interrupted_run_resumes_to_the_same_model(tmp_path):
    h, m = _domains()
    cfg = _cfg(steps=8, log_every=1)
    whole = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=cfg)
    path = tmp_path / "run.pt"
    part = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=cfg, checkpoint=path, until=4)
    assert part.step == 4 and load_checkpoint(path)[0].step == 4
    with pytest.raises(AdaptCheckpointMismatch, match="another config"):
        train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=_cfg(steps=9), checkpoint=path)
    resumed = train_token_cyclegan(h, m, scene="s", backbone="xfeat", config=cfg, checkpoint=path)
    assert resumed.step == 8
    assert [r["loss_g"] for r in resumed.history] == pytest.approx([r["loss_g"] for r in whole.history], rel=1e-5)
    np.testing.assert_allclose(adapt_tokens(resumed, h), adapt_tokens(whole, h), atol=1e-5)


def test_too_few_historic_images_say_how_many_are_needed():
    h, m = _domains(n_h=3, n_m=20, shape=(16, 16, 8))
    with pytest.raises(ValueError, match="needs at least 8 historic training images .*got 3"):
        train_token_cyclegan(h, m, scene="demo", backbone="xfeat", config=get_preset("cpu"))
    with pytest.raises(ValueError, match="needs at least 2 selected contemporary targets .*got 1"):
        train_token_cyclegan(h, m[:1], scene="demo", backbone="xfeat", config=get_preset("tiny"))
    with pytest.raises(ValueError, match="one shape"):
        train_token_cyclegan(h, m[..., :4], scene="demo", backbone="xfeat", config=get_preset("tiny"))
    with pytest.raises(ValueError, match="not divisible"):
        train_token_cyclegan(h[:, :6, :6], m[:, :6, :6], scene="demo", backbone="xfeat", config=_cfg(levels=2))


def test_presets_are_typed_and_distinct():
    tiny, cpu, full = (get_preset(n) for n in ("tiny", "cpu", "full"))
    assert tiny.steps < cpu.steps < full.steps
    assert cpu.lambda_cycle == 10.0 and cpu.lambda_identity == 5.0 and cpu.betas == (0.5, 0.999)
    with pytest.raises(ValueError, match="unknown token CycleGAN preset"):
        get_preset("huge")
