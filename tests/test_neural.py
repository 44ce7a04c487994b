"""The neural scene: TensoRF training / resume / rendering and the candidate-ray cache, on a tiny analytic scene."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from histscene.layout import SceneLayout
from histscene.neural import load_ray_cache, load_renderer, synthetic
from histscene.neural.config import PRESETS, get_preset
from histscene.neural.data import load_scene, scene_box
from histscene.neural.rays import build_ray_cache, isocell_directions, rotate_to_normals
from histscene.neural.render import build_neural_scene, load_model
from histscene.neural.train import psnr, train

W, H = 40, 30


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    layout = SceneLayout.of("syn", tmp_path_factory.mktemp("neural"))
    cams = synthetic.write_scene(layout, num_images=12, width=W, height=H, num_points=300)
    summary = build_neural_scene(layout, "tiny", progress=False)
    return layout, cams, summary


def _small(steps=12, **kw):
    return dataclasses.replace(
        get_preset("tiny"),
        steps=steps,
        checkpoint_every=5,
        eval_every=6,
        upsample_steps=(6,),
        alpha_mask_steps=(8,),
        **kw,
    )


# --------------------------------------------------------------------------- pure parts


def test_isocell_pattern_has_27_unit_directions_on_three_rings():
    p = isocell_directions()
    assert p.shape == (27, 3)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1, atol=1e-12)
    polar = np.degrees(np.arccos(p[:, 2]))
    rings = [np.unique(polar.round(1)) for polar in (polar[:3], polar[3:12], polar[12:])]
    assert [r.tolist() for r in rings] == [[9.6], [30.0], [56.4]]


@pytest.mark.parametrize("normal", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0.3, -0.8, 0.52), (0, -1, 1e-9)])
def test_rotated_pattern_stays_in_the_normals_hemisphere_and_rigid(normal):
    n = np.array([normal], float)
    n /= np.linalg.norm(n)
    p = isocell_directions()
    d = rotate_to_normals(p, n)[0]
    assert ((d @ n[0]) > 0.5).all()  # the widest ring is 56.4 deg off the normal: cos > 0.55
    np.testing.assert_allclose(d @ d.T, p @ p.T, atol=1e-12)  # a rotation preserves all angles
    np.testing.assert_allclose(d[:3].sum(0) / np.linalg.norm(d[:3].sum(0)), n[0], atol=1e-9)


def test_scene_box_is_robust_and_refuses_too_few_points():
    cfg = get_preset("tiny")
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(500, 3))
    pts[0] = (1e4, 0, 0)  # one wild outlier must not blow the box up
    lo, hi = scene_box(pts, cfg, "test")
    assert hi[0] < 2 and lo[0] > -2
    with pytest.raises(ValueError, match="min_points"):
        scene_box(pts[:5], cfg, "model.bin")


def _ring_cameras(n: int, radius: float, target, away: int = 0):
    """Centres (n, 3) on a horizontal ring at 1.7 m and unit optical axes towards ``target`` (the first
    ``away`` of them facing outwards instead, like street photos of something else)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    centres = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, 1.7)], 1)
    axes = np.asarray(target, float) - centres
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    axes[:away] *= -1
    return centres, axes


def test_landmark_box_frames_what_the_cameras_look_at():
    rng = np.random.default_rng(1)
    landmark = rng.uniform([-4, -2, 0], [4, 2, 10], size=(400, 3))  # the monument: 8 x 4 x 10 m
    facades = rng.uniform([-80, -80, 0], [80, 80, 15], size=(600, 3))  # the rest of the town
    pts = np.concatenate([landmark, facades])
    centres, axes = _ring_cameras(24, 25.0, (0, 0, 5), away=4)
    cfg = dataclasses.replace(get_preset("cpu"), box_mode="landmark")
    lo, hi = scene_box(pts, cfg, "test", centres, axes)
    # the landmark inside, the box far smaller than the town's (a few facade points near the axes may count)
    assert (lo < landmark.min(0) + 1.0).all() and (hi > landmark.max(0) - 1.0).all()
    assert (hi - lo).max() < 30
    lo_all, hi_all = scene_box(pts, dataclasses.replace(cfg, box_mode="points"), "test", centres, axes)
    assert (hi_all - lo_all).max() > 120  # the old behaviour: every point counts
    # no cameras: every point counts; an unknown mode names the field
    np.testing.assert_allclose(scene_box(pts, cfg, "test")[0], lo_all)
    with pytest.raises(ValueError, match="box_mode"):
        scene_box(pts, dataclasses.replace(cfg, box_mode="sphere"), "test")


def test_ground_background_has_parallax_and_keeps_the_sky():
    from histscene.neural.model import BACKGROUNDS

    cfg = dataclasses.replace(get_preset("tiny"), background="envmap_ground", ground_cells=64)
    bg = BACKGROUNDS[cfg.background](cfg)
    bg.set_ground(-1.0, [-10.0, -10.0], [10.0, 10.0])
    with torch.no_grad():  # texture: a ramp along x (logits), so the colour tells where the ray hit
        bg.texture.copy_(torch.linspace(-3, 3, 64).view(1, 1, 1, 64).expand(1, 3, 64, 64))
        bg.env.map.fill_(2.0)
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [0.0, 0.0, 1.0]]), dim=-1)
    o = torch.tensor([[-5.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    with torch.no_grad():
        c = bg(d, o)
    # the same direction from two origins: the plane z = -1 is hit at x = -4 and x = 4
    expect = torch.sigmoid(torch.tensor([-4.0, 4.0]) / 10 * 3)
    np.testing.assert_allclose(c[:2, 0].numpy(), expect.numpy(), atol=0.02)
    np.testing.assert_allclose(c[2].numpy(), torch.sigmoid(torch.tensor(2.0)).repeat(3).numpy(), atol=1e-6)
    far = bg(d[:1], torch.tensor([[30.0, 0.0, 0.0]]))  # hit outside the ground rectangle: the env map
    np.testing.assert_allclose(far.detach().numpy(), torch.sigmoid(torch.tensor(2.0)).repeat(3)[None], atol=1e-6)


def test_room_background_puts_walls_and_floor_where_the_rays_leave_it():
    from histscene.neural.model import BACKGROUNDS

    cfg = dataclasses.replace(get_preset("tiny"), background="room", ground_cells=16, wall_cells=8)
    bg = BACKGROUNDS[cfg.background](cfg)
    bg.set_ground(0.0, [-10.0, -20.0], [10.0, 20.0], top=5.0)
    with torch.no_grad():  # one flat logit per face: floor 0, walls x-min 1, x-max 2, y-min 3, y-max 4
        bg.texture.fill_(0.0)
        for k in range(4):
            bg.walls[k].fill_(k + 1.0)
        bg.env.map.fill_(-3.0)
    d = torch.nn.functional.normalize(
        torch.tensor([[0.1, 0, -1.0], [-1.0, 0, 0.05], [1.0, 0, 0.05], [0, -1.0, 0.05], [0, 1.0, 0.05], [0, 0, 1.0]]),
        dim=-1,
    )
    o = torch.tensor([[3.0, 2.0, 1.7]]).expand(len(d), 3)
    with torch.no_grad():
        c = bg(d, o)[:, 0]
    expect = torch.sigmoid(torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0, -3.0]))
    np.testing.assert_allclose(c.numpy(), expect.numpy(), atol=1e-5)
    # a ray from outside that misses the room sees the env map
    miss = bg(d[2:3], torch.tensor([[50.0, 0.0, 1.0]]))[0, 0].detach()
    assert abs(float(miss) - float(expect[-1])) < 1e-5


def test_colour_gain_scales_a_training_view_and_is_fitted_on_heldout_ones():
    from histscene.neural.model import TensoRF
    from histscene.neural.train import fit_gain

    cfg = dataclasses.replace(get_preset("tiny"), colour_gain=True)
    model = TensoRF(cfg, [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [8, 8, 8], num_images=3)
    with torch.no_grad():
        model.log_gain[1] = torch.log(torch.tensor([0.5, 0.8, 0.9]))
        model.log_gain[2] = -model.log_gain[1]  # zero-mean gains: image 1 is 0.5 / 0.8 / 0.9 x the mean
        model.background.map.fill_(0.5)  # a grey background: sigmoid -> 0.62
    o = torch.tensor([[0.0, 0.0, 5.0]]).expand(4, 3)
    d = torch.nn.functional.normalize(torch.tensor([[0.0, 0.3, -1.0]]).expand(4, 3), dim=-1)
    with torch.no_grad():
        plain = model.render_rays(o, d)["rgb"]
        gained = model.render_rays(o, d, image_idx=torch.ones(4, dtype=torch.long))["rgb"]
    np.testing.assert_allclose(gained.numpy(), (plain * torch.tensor([0.5, 0.8, 0.9])).numpy(), rtol=1e-5)
    rng = np.random.default_rng(0)
    img = rng.uniform(0.1, 0.9, size=(6, 5, 3)).astype(np.float32)
    np.testing.assert_allclose(fit_gain(img, img * np.float32([0.7, 1.0, 1.1])), img * [0.7, 1.0, 1.1], rtol=1e-5)


def test_view_snap_draws_cameras_that_photographed_the_point():
    from histscene.neural.rays import _pick_cameras

    centres, axes = _ring_cameras(12, 20.0, (0, 0, 1.7), away=6)  # half of them face away from the centre
    pts = torch.zeros(50, 3) + torch.tensor([0.0, 0.0, 1.7])
    g = torch.Generator().manual_seed(0)
    ct, at = torch.as_tensor(centres, dtype=torch.float32), torch.as_tensor(axes, dtype=torch.float32)
    pick = _pick_cameras(pts, ct, at, 30.0, g)
    assert (pick >= 6).all() and len(set(pick.tolist())) > 2  # only the facing ones, and not always the same
    anywhere = _pick_cameras(pts, ct, None, 30.0, g)
    assert (anywhere < 6).any()


def test_missing_image_is_a_clear_error(tmp_path):
    layout = SceneLayout.of("gone", tmp_path)
    synthetic.write_scene(layout, num_images=4, width=16, height=12, num_points=100)
    (layout.images_dir("contemporary") / "c002.png").unlink()
    with pytest.raises(FileNotFoundError, match="c002.png"):
        load_scene(layout, get_preset("tiny"))


def test_presets_are_distinct_and_full_is_the_paper_scale():
    assert set(PRESETS) == {"tiny", "cpu", "full"}
    full = PRESETS["full"]
    assert (full.grid_init, full.grid_final, full.density_components, full.app_components) == (128, 300, 16, 48)
    assert len({p.digest() for p in PRESETS.values()}) == 3
    with pytest.raises(ValueError, match="unknown neural preset"):
        get_preset("huge")


# --------------------------------------------------------------------------- training and rendering


def test_training_beats_a_constant_image_on_heldout_views(scene):
    layout, _, summary = scene
    assert summary["status"] == "done"
    data = load_scene(layout, get_preset("tiny"))
    const = np.mean([psnr(np.broadcast_to(v.rgb.mean((0, 1)), v.rgb.shape), v.rgb) for v in data.test])
    assert summary["heldout_psnr_db"] > const + 1.0


def test_render_at_a_training_pose_matches_the_true_depth(scene):
    layout, cams, _ = scene
    name, pose, K = cams[0]
    out = load_renderer(layout).render(pose, K, W, H)
    assert out["rgb"].shape == (H, W, 3) and out["depth"].shape == (H, W) and out["opacity"].shape == (H, W)
    assert out["rgb"].min() >= 0 and out["rgb"].max() <= 1
    _, true_depth = synthetic.render(pose, K, W, H)
    sel = (out["opacity"] > 0.5) & np.isfinite(true_depth)
    assert sel.mean() > 0.3
    rel = np.abs(out["depth"][sel] - true_depth[sel]) / true_depth[sel]
    assert np.median(rel) < 0.6  # the tiny preset is still foggy after 80 steps; benchmark/ measures accuracy


def test_rerun_skips_and_other_preset_or_scene_is_refused(scene, tmp_path):
    layout, _, _ = scene
    assert build_neural_scene(layout, "tiny", progress=False)["status"] == "skipped"
    with pytest.raises(ValueError, match="preset"):
        train(layout, _small(), progress=False)
    other = SceneLayout.of("other", tmp_path)
    synthetic.write_scene(other, num_images=6, width=16, height=12, num_points=100, seed=3)
    other.neural_dir.mkdir(parents=True)
    other.neural_checkpoint.write_bytes(layout.neural_checkpoint.read_bytes())
    with pytest.raises(ValueError, match="another scene"):
        train(other, "tiny", progress=False)


def test_interrupted_training_resumes_to_the_same_model(tmp_path):
    cfg = _small()
    a, b = SceneLayout.of("a", tmp_path), SceneLayout.of("b", tmp_path)
    for lay in (a, b):
        synthetic.write_scene(lay, num_images=6, width=16, height=12, num_points=100)
    train(a, cfg, progress=False)
    first = train(b, cfg, progress=False, stop_after=7)
    assert first["status"] == "interrupted" and b.neural_partial_checkpoint.exists()
    assert not b.neural_checkpoint.exists()
    assert train(b, cfg, progress=False)["status"] == "done"
    assert not b.neural_partial_checkpoint.exists()
    ma, _ = load_model(a, "cpu")
    mb, _ = load_model(b, "cpu")
    for (ka, va), (kb, vb) in zip(ma.state_dict().items(), mb.state_dict().items(), strict=True):
        assert ka == kb
        torch.testing.assert_close(va, vb, msg=f"parameter {ka} differs after resume")


# --------------------------------------------------------------------------- ray cache


def test_ray_cache_is_written_with_its_convention_and_in_the_hemisphere(scene):
    layout, _, _ = scene
    cache = load_ray_cache(layout)
    g = get_preset("tiny").ray_cache.num_points
    assert cache.points.shape == (g, 3) and cache.directions.shape == (g * 27, 3)
    assert "u points from the surface point" in cache.params["convention"]
    np.testing.assert_allclose(np.linalg.norm(cache.directions, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(cache.normals, axis=1), 1, atol=1e-5)
    dots = (cache.normals[cache.point_index] * cache.directions).sum(1)
    assert (dots > 0.5).all()
    np.testing.assert_array_equal(cache.origins, cache.points[cache.point_index])
    assert ((cache.colours >= 0) & (cache.colours <= 1)).all()
    # the cache says which checkpoint it was drawn from: the scene's trained model, at its last step
    _, meta = load_model(layout, "cpu")
    assert cache.params["checkpoint"] == meta and meta["step"] == get_preset("tiny").steps


def test_ray_cache_is_deterministic_from_its_seed(scene):
    layout, _, _ = scene
    model, _ = load_model(layout, "cpu")
    rc = dataclasses.replace(get_preset("tiny").ray_cache, num_points=64, rounds=4)
    c1 = build_ray_cache(model, rc, progress=False)
    c2 = build_ray_cache(model, rc, progress=False)
    c3 = build_ray_cache(model, dataclasses.replace(rc, seed=1), progress=False)
    np.testing.assert_array_equal(c1.points, c2.points)
    np.testing.assert_array_equal(c1.colours, c2.colours)
    assert not np.array_equal(c1.points, c3.points)


def test_ray_cache_points_lie_near_true_surfaces(scene):
    """On the analytic scene even the tiny preset must put most points near a true surface."""
    layout, _, _ = scene
    cache = load_ray_cache(layout)
    d = synthetic.surface_distance(cache.points.astype(float))
    extent = float(np.linalg.norm(synthetic.BOXES[1:, 1] - synthetic.BOXES[1:, 0], axis=1).max())
    assert np.mean(d < 0.1 * extent) > 0.5
    assert math.isfinite(float(np.median(d)))


# --------------------------------------------------------------------------- CLI and build stage


def test_cli_render_writes_an_image_and_depth(scene, tmp_path, capsys):
    from histscene.cli import main

    layout, cams, _ = scene
    _, pose, K = cams[1]
    q, t = pose.qvec_wxyz, pose.translation
    out = tmp_path / "view.png"
    argv = [
        "render",
        layout.name,
        "--root",
        str(layout.dir.parent),
        "--pose",
        *map(str, [*q, *t]),
        "--intrinsics",
        str(K[0, 0]),
        str(K[1, 1]),
        str(K[0, 2]),
        str(K[1, 2]),
        "--size",
        "24",
        "18",
        "-o",
        str(out),
    ]
    assert main(argv) == 0
    import cv2

    assert cv2.imread(str(out)).shape == (18, 24, 3)
    assert np.load(out.with_suffix(".depth.npy")).shape == (18, 24)
    assert main(["render", layout.name, "--root", str(layout.dir.parent), "-o", str(out)]) == 2


@pytest.mark.parametrize("verb", ["neural", "render"])
def test_cli_help(verb, capsys):
    from histscene.cli import main

    with pytest.raises(SystemExit) as exc:
        main([verb, "--help"])
    assert exc.value.code == 0
    assert "scene" in capsys.readouterr().out


def test_build_stage_reuses_a_finished_checkpoint(scene):
    from histscene.build import neural
    from histscene.config import get_scene_config

    layout, _, _ = scene
    cfg = get_scene_config("demo-tiny")
    cfg.build.neural.preset = "tiny"
    summary = neural.run(scene=cfg, layout=layout)
    assert summary["status"] == "skipped" and summary["ray_cache_rebuilt"] is False


# --------------------------------------------------------------------------- normals, regularisers


def _planar_density_model(normal: np.ndarray, sharpness: float = 8.0):
    """A TensoRF on the box [-1, 1]^3 m whose density falls across the plane n . x = 0 (solid on the -n side).

    sigma = softplus(-k n . x + shift): the VM factors hold the linear function exactly (bilinear / linear
    interpolation reproduces it), so the outward normal of every level set is exactly ``n``.
    """
    from histscene.neural.model import TensoRF

    cfg = dataclasses.replace(get_preset("tiny"), density_components=2, density_shift=0.0)
    model = TensoRF(cfg, [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [9, 11, 13], num_images=1)
    res = model.resolution
    ax = [torch.linspace(-1, 1, r) for r in res]
    with torch.no_grad():
        for p in (*model.density_plane, *model.density_line):
            p.zero_()
        # pair 0 is the XY plane times the Z line: comp 0 = -k (n_x x + n_y y) * 1, comp 1 = 1 * (-k n_z z)
        yy, xx = torch.meshgrid(ax[1], ax[0], indexing="ij")
        model.density_plane[0][0, 0] = -sharpness * (normal[0] * xx + normal[1] * yy)
        model.density_line[0][0, 0, :, 0] = 1.0
        model.density_plane[0][0, 1] = 1.0
        model.density_line[0][0, 1, :, 0] = -sharpness * normal[2] * ax[2]
    return model


@pytest.mark.parametrize("normal", [(0, 0, 1), (0.3, -0.5, 0.81), (-1, 0, 0), (0, 0.6, -0.8)])
def test_normals_point_out_of_an_analytic_solid(normal):
    from histscene.neural.rays import _normals

    n = np.array(normal, float) / np.linalg.norm(normal)
    model = _planar_density_model(n)
    pts = torch.rand(64, 3, generator=torch.Generator().manual_seed(0)) * 1.2 - 0.6
    # the density really is larger on the -n side (the test's own premise)
    assert (model.density(pts - 0.1 * torch.tensor(n, dtype=torch.float32)) > model.density(pts)).all()
    rc = get_preset("tiny").ray_cache
    got = _normals(model, pts, rc, torch.Generator().manual_seed(1)).numpy()
    ang = np.degrees(np.arccos(np.clip(got @ n, -1, 1)))
    assert ang.max() < 1.0


def _corner_density_model(sharpness: float = 8.0):
    """A TensoRF on [-1, 1]^3 m, solid where x < 0 and y < 0: sigma = softplus(-k max(x, y)), an edge on the z axis.

    The XY plane factor holds -k max(x, y) at its nodes, the Z line is 1: the faces x = 0 (y < 0) and y = 0
    (x < 0) have outward normals +x and +y, and they meet at the edge x = y = 0.
    """
    from histscene.neural.model import TensoRF

    cfg = dataclasses.replace(get_preset("tiny"), density_components=1, density_shift=0.0)
    model = TensoRF(cfg, [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [21, 21, 9], num_images=1)
    ax = [torch.linspace(-1, 1, r) for r in model.resolution]
    with torch.no_grad():
        for p in (*model.density_plane, *model.density_line):
            p.zero_()
        yy, xx = torch.meshgrid(ax[1], ax[0], indexing="ij")
        model.density_plane[0][0, 0] = -sharpness * torch.maximum(xx, yy)
        model.density_line[0][0, 0, :, 0] = 1.0
    return model


def test_normal_agreement_is_high_on_a_face_and_low_on_an_edge():
    from histscene.neural.rays import _normals

    model = _corner_density_model()
    rc = dataclasses.replace(get_preset("tiny").ray_cache, normal_jitter_voxels=1.0)
    z = torch.rand(32, generator=torch.Generator().manual_seed(0)) * 1.2 - 0.6
    face = torch.stack([torch.zeros_like(z), torch.full_like(z, -0.6), z], 1)  # on the face x = 0, far from y = 0
    edge = torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], 1)  # on the edge itself
    n_face, a_face = _normals(model, face, rc, torch.Generator().manual_seed(1), with_agreement=True)
    n_edge, a_edge = _normals(model, edge, rc, torch.Generator().manual_seed(1), with_agreement=True)
    assert torch.allclose(n_face, torch.tensor([1.0, 0.0, 0.0]).expand_as(n_face), atol=1e-3)
    assert (a_face > 0.999).all()
    # the jittered gradients split between +x and +y (8 random positions: some fall mostly on one side)
    assert a_edge.median() < 0.9 and (a_edge < 0.99).all()


def test_ray_cache_replaces_points_with_ill_defined_normals():
    from histscene.neural.rays import _normals, build_ray_cache

    model = _corner_density_model(sharpness=30.0)
    rng = np.random.default_rng(0)
    cams = np.c_[rng.uniform(0.3, 0.9, (20, 2)), rng.uniform(-0.5, 0.5, 20)]  # in the free quadrant x, y > 0
    base = dataclasses.replace(get_preset("tiny").ray_cache, num_points=200, rounds=3, snap_mode="view")
    off = build_ray_cache(model, dataclasses.replace(base, normal_min_agreement=None), progress=False, viewpoints=cams)
    on = build_ray_cache(model, dataclasses.replace(base, normal_min_agreement=0.95), progress=False, viewpoints=cams)
    assert off.params["normal_replaced_share"] is None
    assert 0 < on.params["normal_replaced_share"] < 1
    front = torch.tensor(on.points + base.normal_offset_voxels * model.voxel_m * on.normals)
    _, agree = _normals(model, front, base, torch.Generator().manual_seed(5), with_agreement=True)
    assert np.median(agree.numpy()) > 0.95 and on.params["normal_agreement_median"] >= 0.95

    # the kept points are away from the edge: their normals are one of the two faces', not a blend
    def face_error(c):
        n = c.normals.astype(float)
        return np.degrees(np.arccos(np.clip(np.maximum(n[:, 0], n[:, 1]), -1, 1)))

    assert np.median(face_error(on)) <= np.median(face_error(off))
    assert np.mean(face_error(on) > 20) < np.mean(face_error(off) > 20)


def test_opacity_regularisers_push_alphas_toward_zero_or_one():
    from histscene.neural.model import TensoRF

    alpha = torch.tensor([[0.0, 0.01, 0.3, 0.7, 0.99]], requires_grad=True)
    TensoRF.alpha_entropy(alpha).backward()
    g = alpha.grad[0]
    assert g[0] == 0  # an empty (or masked) sample is left alone
    assert (g[1:3] > 0).all() and (g[3:] < 0).all()  # descent lowers thin fog, raises near-opaque samples
    alpha.grad = None
    TensoRF.alpha_l1(alpha).backward()
    assert (alpha.grad > 0).all()


def test_view_snap_lands_on_an_analytic_surface_with_the_outward_normal():
    from histscene.neural.rays import build_ray_cache

    n = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
    model = _planar_density_model(n, sharpness=30.0)
    rng = np.random.default_rng(0)
    cams = rng.uniform(-0.8, 0.8, size=(20, 3)) * 0.5 + 0.6 * n  # viewpoints in the free half (+n side)
    rc = dataclasses.replace(get_preset("tiny").ray_cache, num_points=100, rounds=3, snap_mode="view")
    cache = build_ray_cache(model, rc, progress=False, viewpoints=cams)
    assert cache.params["snap_mode"] == "view"
    level = cache.points.astype(float) @ n
    assert np.abs(level - np.median(level)).max() < 0.1  # one level set: a surface, not scattered fog
    assert np.median(level) > -0.3  # the front of the solid (densities grow without bound into it)
    ang = np.degrees(np.arccos(np.clip(cache.normals.astype(float) @ n, -1, 1)))
    assert ang.max() < 2.0


# --------------------------------------------------------------------------- contracted space


def _contracted_model(box_min=(-4.0, -1.0, 0.0), box_max=(4.0, 1.0, 3.0), n=16):
    from histscene.neural.model import TensoRF, grid_resolution, grid_span

    cfg = dataclasses.replace(get_preset("tiny"), space="contracted", background="envmap")
    res = grid_resolution(np.array(box_min), np.array(box_max), n, grid_span(cfg))
    return TensoRF(cfg, list(box_min), list(box_max), res, num_images=1)


def test_contraction_keeps_the_box_and_maps_everything_else_inside_the_grid():
    model = _contracted_model()
    assert model.span == 2.0
    inside = torch.tensor([[-4.0, -1.0, 0.0], [4.0, 1.0, 3.0], [1.0, 0.5, 2.0]])
    box = (inside - model.box_min) / model.size_m * 2 - 1
    assert torch.allclose(model.normalise(inside), box / 2)  # the box fills the inner half of the grid
    assert torch.allclose(model.inner_to_enu(model.normalise(inside)), inside, atol=1e-5)
    far = torch.tensor([[1e6, 0.0, 1.0], [0.0, -1e6, 1.0], [0.0, 0.0, -1e6], [30.0, -30.0, 40.0]])
    u = model.normalise(far)
    assert (u.abs() < 1 + 1e-6).all() and torch.allclose(u[:3].abs().amax(-1), torch.ones(3), atol=1e-4)
    # per axis: a plane x = c outside the box is one plane of the grid (the VM factors hold it exactly)
    plane = torch.tensor([[30.0, y, z] for y in (-50.0, 0.0, 7.0) for z in (-5.0, 1.0, 60.0)])
    assert torch.allclose(model.normalise(plane)[:, 0], model.normalise(plane)[0, 0].expand(9))
    # monotone outward, and isotropic in metres: 8 m beyond the box is the same depth of the outer shell on
    # the long x side (half-width 4 m) and on the thin y side (half-width 1 m)
    xs = torch.tensor([[x, 0.0, 1.0] for x in (5.0, 10.0, 100.0, 1000.0)])
    assert (torch.diff(model.normalise(xs)[:, 0]) > 0).all()
    ux = model.normalise(torch.tensor([[4.0 + 8.0, 0.0, 1.5]]))[0, 0]
    uy = model.normalise(torch.tensor([[0.0, 1.0 + 8.0, 1.5]]))[0, 1]
    assert torch.isclose(ux, uy)


def test_contracted_marching_steps_one_grid_voxel_and_reaches_infinity():
    model = _contracted_model()
    origins = torch.tensor([[0.0, -20.0, 1.5], [30.0, 30.0, 1.0]])
    dirs = torch.nn.functional.normalize(torch.tensor([[0.1, 1.0, 0.02], [-1.0, -1.0, 0.3]]), dim=-1)
    t, dt, inner_len = model._contracted_samples(origins, dirs, 400, 0.0)
    assert (dt > 0).all() and (torch.diff(t, dim=-1) >= 0).all()
    assert (torch.diff(t, dim=-1)[t[:, 1:] < 1e6] > 0).all()  # increasing until the far clamp (1e7 m)
    u = model.normalise(origins[:, None] + t[..., None] * dirs[:, None])  # (2, 400, 3)
    res = torch.tensor(model.resolution, dtype=torch.float32)
    vox = (torch.diff(u, dim=1).abs() * (res - 1) / 2).amax(-1)  # grid voxels crossed per step
    near = vox[u[:, 1:].abs().amax(-1) < 0.9]
    # forward Euler on a curved map: within ~30 % (measured 0.43-0.63 voxels at 0.5, worst at the box faces)
    assert ((near > 0.8 * model.cfg.step_ratio) & (near < 1.35 * model.cfg.step_ratio)).all()
    assert (u[:, -1].abs().amax(-1) > 0.99).all()  # the march ends at the grid's faces: infinity
    inside = (origins[0] + t[0, :, None] * dirs[0] - model.box_min).div(model.size_m).sub(0.5).abs().amax(-1) < 0.5
    assert torch.allclose(dt[0][inside], inner_len[0].expand(int(inside.sum())), rtol=1e-4)  # metric inside


def test_contracted_training_renders_and_keeps_the_cache_in_the_box(tmp_path):
    layout = SceneLayout.of("syn", tmp_path)
    cams = synthetic.write_scene(layout, num_images=8, width=W, height=H, num_points=200)
    cfg = _small(steps=12, space="contracted", background="envmap")
    summary = build_neural_scene(layout, cfg, progress=False)
    assert summary["status"] == "done"
    model, _ = load_model(layout)
    assert model.span == 2.0 and model.resolution[0] > get_preset("tiny").grid_final  # the outer half too
    name, pose, K = cams[0]
    out = load_renderer(layout).render(pose, K, W, H)
    assert np.isfinite(out["rgb"]).all() and out["rgb"].min() >= 0 and out["rgb"].max() <= 1
    cache = load_ray_cache(layout)
    lo, hi = model.box_min.numpy(), model.box_max.numpy()
    assert ((cache.points >= lo - 1e-4) & (cache.points <= hi + 1e-4)).all()


def test_distortion_loss_matches_its_definition_and_prefers_one_compact_surface():
    from histscene.neural.model import TensoRF

    w = torch.rand(5, 16, generator=torch.Generator().manual_seed(0)) / 8
    s = (torch.arange(16) + 0.5) / 16
    brute = (w[:, :, None] * w[:, None, :] * (s[:, None] - s[None, :]).abs()).sum((1, 2)) + (w**2).sum(-1) / 48
    assert torch.isclose(TensoRF.distortion(w), brute.mean(), rtol=1e-5)
    one = torch.zeros(1, 16)
    one[0, 7] = 0.9
    two = torch.zeros(1, 16)
    two[0, 2] = two[0, 12] = 0.45  # the same opacity split between a floater and the surface
    assert TensoRF.distortion(one) < TensoRF.distortion(two)
