"""The ray-query localiser: pose recovery, the direction-sign convention, targets, a reduced-config smoke test."""

import dataclasses

import numpy as np
import pytest
import torch

from histscene.geometry import look_at_cam_from_world, rotation_angle_deg
from histscene.localise import get_preset, load_localiser, pose_from_rays, ray_target, train_localiser
from histscene.localise.encoder import positional_encoding
from histscene.localise.model import Localiser
from histscene.localise.pose import no_roll_rotation, top_rays
from histscene.localise.train import RayScorer, save_localiser
from histscene.neural import synthetic
from histscene.neural.rays import RayCache, isocell_directions, rotate_to_normals

DOWN = np.array([0.0, 0.0, -1.0])  # ENU


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a shared 2-core machine two OpenMP threads wait on each other (docs/NEURAL.md)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _camera():
    centre = np.array([12.0, -30.0, 1.6])
    target = np.array([0.0, 0.0, 6.0])
    return look_at_cam_from_world(centre, target), centre


def _rays_to(centre, origins):
    u = centre - origins
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def test_pose_recovers_a_known_centre_and_rotation_exactly():
    pose, centre = _camera()
    f = pose.optical_axis
    # 8 origins in a ring about the optical axis, 20 m in front: the mean of their rays is exactly -f
    x, y = pose.rotation[0], pose.rotation[1]
    ring = [centre + 20 * f + 3 * (np.cos(a) * x + np.sin(a) * y) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    o_good = np.array(ring)
    u_good = _rays_to(centre, o_good)
    # a heavy ray whose forward half-line points away from the camera and misses it: zeroed, then re-solved
    o_behind = np.array([[5.0, 5.0, 3.0]])
    u_behind = -_rays_to(centre + np.array([0, 0, 4.0]), o_behind)
    # low-scoring wild rays (outside the top k) and a duplicate origin with a worse score (dropped)
    rng = np.random.default_rng(0)
    o_wild = rng.normal(size=(20, 3)) * 10
    u_wild = rng.normal(size=(20, 3))
    u_wild /= np.linalg.norm(u_wild, axis=1, keepdims=True)
    o_dup, u_dup = o_good[:1], np.array([[0.0, 0.0, 1.0]])
    origins = np.concatenate([o_good, o_behind, o_wild, o_dup])
    dirs = np.concatenate([u_good, u_behind, u_wild, u_dup])
    scores = np.concatenate([np.full(8, 2.0), [5.0], np.full(20, 0.01), [1.0]])
    res = pose_from_rays(origins, dirs, scores, DOWN, k=9)
    assert res.reason is None and set(res.rays) == set(range(9))  # top 9, one per origin
    assert res.weights[np.where(res.rays == 8)[0][0]] == 0 and res.iterations >= 2  # the behind ray zeroed
    assert np.allclose(res.pose.centre, centre, atol=1e-9)
    assert rotation_angle_deg(res.pose.rotation, pose.rotation) < 1e-6  # no roll: look_at's rotation
    # without the re-solve the behind ray would have pulled the centre away
    biased = pose_from_rays(origins, dirs, scores, DOWN, k=9, max_iterations=1)
    assert np.linalg.norm(biased.pose.centre - centre) > 0.1


def test_unweighted_solution_differs_where_weights_matter():
    _, centre = _camera()
    rng = np.random.default_rng(1)
    origins = rng.uniform(-10, 10, size=(30, 3))
    dirs = _rays_to(centre, origins)
    dirs[:10] = _rays_to(centre + np.array([3.0, 0, 0]), origins[:10])  # ten rays aim 3 m beside the camera
    w = np.r_[np.full(10, 1e-3), np.ones(20)]
    res = pose_from_rays(origins, dirs, w, DOWN, k=30)
    assert np.linalg.norm(res.pose.centre - centre) < 0.05  # the weighted centre follows the heavy rays
    flat = pose_from_rays(origins, dirs, np.ones(30), DOWN, k=30)
    assert np.linalg.norm(flat.pose.centre - centre) > 0.3


def test_top_rays_one_per_origin_and_failures_are_explicit():
    o = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0.0]])
    assert list(top_rays(np.array([1.0, 3.0, 2.0]), o, 5)) == [1, 2]
    parallel = pose_from_rays(o[[0, 2]], np.array([[0, 0, 1.0], [0, 0, 1.0]]), np.ones(2), DOWN, k=2)
    assert parallel.pose is None and "parallel" in parallel.reason
    assert no_roll_rotation(np.array([0, 0, -1.0]), DOWN) is None


def _analytic_cache(seed=0, num_points=300):
    """Candidate rays on the analytic scene: exact surface points and outward normals, isocell directions."""
    pts = synthetic.surface_points(num_points, seed)
    normals = synthetic.surface_normal(pts)
    pattern = isocell_directions()
    dirs = rotate_to_normals(pattern, normals).reshape(-1, 3)
    v = len(pattern)
    origins = np.repeat(pts, v, axis=0)
    colours = np.full_like(origins, 0.5)
    idx = np.repeat(np.arange(len(pts)), v)
    return RayCache(points=pts.astype(np.float32), normals=normals.astype(np.float32),
                    point_opacity=np.ones(len(pts), np.float32), origins=origins.astype(np.float32),
                    directions=dirs.astype(np.float32), colours=colours.astype(np.float32),
                    ray_opacity=np.ones(len(origins), np.float32), point_index=idx, params={})  # fmt: skip


def test_sign_convention_end_to_end_on_the_analytic_scene():
    cache = _analytic_cache()
    assert ((cache.normals[cache.point_index] * cache.directions).sum(1) > 0).all()  # u on the normal's side
    name, pose, _ = synthetic.cameras(6, 64, 48)[2]
    centre = pose.centre
    o = torch.as_tensor(cache.origins, dtype=torch.float64)
    u = torch.as_tensor(cache.directions, dtype=torch.float64)
    c = torch.as_tensor(centre[None])
    target = ray_target(c, o, u, lam=1.0, k=256)[0].numpy()
    assert np.isclose(target.sum(), 256)
    # the oracle scores (the training target) give back the camera: centre and optical axis
    res = pose_from_rays(cache.origins, cache.directions, target, DOWN, k=100)
    assert np.linalg.norm(res.pose.centre - centre) < 0.5, (name, res.pose.centre, centre)
    assert np.degrees(np.arccos(res.pose.optical_axis @ pose.optical_axis)) < 25
    # the best rays do point from their surface point towards the camera ...
    best = res.rays[res.weights > 0]
    towards = ((centre - cache.origins[best]) * cache.directions[best]).sum(1)
    assert (towards > 0).all()
    # ... and with the opposite sign the same target no longer finds it (rays then point into the solids)
    flipped = ray_target(c, o, -u, lam=1.0, k=256)[0].numpy()
    bad = pose_from_rays(cache.origins, -cache.directions, flipped, DOWN, k=100)
    assert bad.pose is None or np.linalg.norm(bad.pose.centre - centre) > 2.0


def test_target_is_the_forward_half_line_distance():
    o = torch.zeros(3, 3, dtype=torch.float64)
    u = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]], dtype=torch.float64)
    c = torch.tensor([[4.0, 0, 0]], dtype=torch.float64)
    t = ray_target(c, o, u, lam=2.0, k=3)[0]
    raw = torch.tensor([1.0, 1 - np.tanh(2.0), 1 - np.tanh(2.0)])  # delta 0, 4 (behind: to the origin), 4
    assert torch.allclose(t, 3 * raw / raw.sum())


def test_positional_encoding_width_and_values():
    x = torch.tensor([[0.5, -1.0, 2.0]])
    pe = positional_encoding(x, 8)
    assert pe.shape == (1, 51) and torch.allclose(pe[0, :3], x[0])
    assert torch.isclose(pe[0, 3 + 3 * 2], torch.sin(torch.tensor(4 * 0.5)))  # k = 2, first coordinate
    cfg = get_preset("full")
    model = Localiser(cfg, token_dim=384, centre=torch.zeros(3), half=torch.ones(3))
    assert model.rays.input_width == 141  # METHOD.md: 141-d ray encoding at the paper scale


def test_smoke_tiny_preset_shapes_loss_falls_and_checkpoint_roundtrip(tmp_path):
    cache = _analytic_cache(num_points=40)  # a tiny batch: every ray and every image in each step
    cams = synthetic.cameras(6, 64, 48)
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(len(cams), 4, 5, 12)).astype(np.float32)  # any backbone: (M, H, W, C)
    centres = np.array([p.centre for _, p, _ in cams])
    cfg = dataclasses.replace(
        get_preset("tiny"), steps=60, images_per_step=6, rays_per_step=None, lr=1e-2, lr_final_ratio=1.0, device="cpu"
    )
    trained = train_localiser(tokens, centres, cache, cfg, down=DOWN, log_every=1)
    losses = [h["loss"] for h in trained.history]
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:5])
    assert trained.model.token_dim == 12  # the width came from the tokens
    keys = trained.model.ray_keys(*(torch.as_tensor(x[:50]) for x in (cache.origins, cache.directions, cache.colours)))
    s = trained.model.scores(torch.as_tensor(tokens[:2]), keys)
    assert keys.shape == (50, cfg.width) and s.shape == (2, 50) and torch.allclose(s.sum(1), torch.tensor(20.0))
    path = tmp_path / "loc.pt"
    save_localiser(path, trained)
    again, meta = load_localiser(path, "cpu")
    a, b = RayScorer(trained, cache), RayScorer(again, cache)
    assert np.allclose(a.scores(tokens[0]), b.scores(tokens[0]), atol=1e-6) and meta["token_dim"] == 12
    res = a.localise(tokens[0])
    assert res.pose is not None or res.reason
    with pytest.raises(ValueError, match=r"expected \(B, H, W, 12\)"):
        a.scores(np.zeros((4, 5, 7), np.float32))  # a token grid from another backbone
    # same inputs, same weights
    short = dataclasses.replace(cfg, steps=3)
    once, twice = (train_localiser(tokens, centres, cache, short, down=DOWN) for _ in range(2))
    assert all(torch.equal(p, q) for p, q in zip(once.model.parameters(), twice.model.parameters(), strict=True))


def test_training_threads_are_the_preset_s_whatever_the_caller_set():
    """With cpu_threads set, the weights are the same under any caller's thread count (without it, 1 and 2
    threads give weights up to 5e-3 apart after 20 steps on this machine), and the caller's count comes back."""
    cache = _analytic_cache(num_points=300)
    cams = synthetic.cameras(12, 64, 48)
    tokens = np.random.default_rng(0).normal(size=(len(cams), 16, 16, 64)).astype(np.float32)
    centres = np.array([p.centre for _, p, _ in cams])
    cfg = dataclasses.replace(get_preset("cpu"), steps=10, images_per_step=8, device="cpu")
    assert get_preset("cpu").cpu_threads == 1 and get_preset("tiny").cpu_threads == 1
    before = torch.get_num_threads()

    def weights(caller_threads, config):
        torch.set_num_threads(caller_threads)
        try:
            trained = train_localiser(tokens, centres, cache, config, down=DOWN)
            assert torch.get_num_threads() == caller_threads
        finally:
            torch.set_num_threads(before)
        return torch.cat([p.detach().flatten() for p in trained.model.parameters()])

    assert torch.equal(weights(1, cfg), weights(2, cfg))
    free = dataclasses.replace(cfg, cpu_threads=None)  # torch's default: the caller's count decides
    assert cfg.digest() == free.digest()  # a runtime setting: existing checkpoints keep their digest


def test_layout_query_context_sees_the_whole_image_and_roundtrips(tmp_path):
    from histscene.errors import HistsceneError

    cache = _analytic_cache(num_points=40)
    cams = synthetic.cameras(6, 64, 48)
    rng = np.random.default_rng(1)
    tokens = rng.normal(size=(len(cams), 4, 4, 12)).astype(np.float32)
    centres = np.array([p.centre for _, p, _ in cams])
    base = dataclasses.replace(get_preset("tiny"), steps=60, images_per_step=6, rays_per_step=None, lr=1e-2,
                               lr_final_ratio=1.0, device="cpu")  # fmt: skip
    cfg = dataclasses.replace(base, query_context="layout", context_grid=2)
    # the option changes the weights' digest; "none" keeps the digest checkpoints had before the option existed
    # (the cpu preset's, as recorded in checkpoints trained then)
    assert cfg.digest() != base.digest() and get_preset("cpu").digest() == "506d7a320047"
    trained = train_localiser(tokens, centres, cache, cfg, down=DOWN, log_every=1)
    losses = [h["loss"] for h in trained.history]
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:5])
    # below the loss of a scorer that ignores the image (every ray K / N), logged beside the loss
    assert np.mean(losses[-10:]) < 0.5 * np.mean([h["uniform_loss"] for h in trained.history[-10:]])
    # a change in one corner token moves the query of the opposite corner (plain queries are per-token)
    t = torch.as_tensor(tokens[:1])
    changed = t.clone()
    changed[0, 0, 0] += 5.0
    with torch.no_grad():
        q0, q1 = trained.model.queries(t)[0, -1], trained.model.queries(changed)[0, -1]
        plain = Localiser(base, token_dim=12, centre=torch.zeros(3), half=torch.ones(3))
        p0, p1 = plain.queries(t)[0, -1], plain.queries(changed)[0, -1]
    assert not torch.allclose(q0, q1) and torch.allclose(p0, p1)
    path = tmp_path / "loc.pt"
    save_localiser(path, trained)
    again, _ = load_localiser(path, "cpu")
    assert again.cfg.query_context == "layout"
    assert np.allclose(
        RayScorer(trained, cache).scores(tokens[0]), RayScorer(again, cache).scores(tokens[0]), atol=1e-6
    )
    with pytest.raises(HistsceneError, match="query_context 'global'; known: none, layout"):
        dataclasses.replace(base, query_context="global")
