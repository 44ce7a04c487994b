"""validate-poses, decisions, review CLI and Table 3 on a small synthetic scene made here.

The scene: textured planes (a wall, a side wall, the ground) in ENU metres. Images are ray-cast exactly from
the planes (not with the splat renderer under test); the SfM model holds points sampled on the planes with
their texture colours and tracks in the contemporary images.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap
import pytest

from histscene.cli import main as cli_main
from histscene.geometry import Pose, look_at_cam_from_world
from histscene.layout import SceneLayout, write_parquet
from histscene.review import accepted_ids
from histscene.review import decisions as dec
from histscene.review.diagnostics import DiagnosticsConfig, edge_f1, gradient_ncc, image_diagnostics, to_grey
from histscene.review.validation import ValidateConfig, check_image, load_queries, validate_poses

W, H, F = 320, 240, 280.0  # image size (px) and focal length (px) of every synthetic camera

# (origin, axis u, axis v, extent u m, extent v m): rectangles origin + a*u + b*v, 0<=a<=eu, 0<=b<=ev
PLANES = [
    (np.array([-6.0, 12.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 12.0, 8.0),  # facade (north)
    (np.array([-6.0, 4.0, 0.0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), 8.0, 8.0),  # west wall
    (np.array([-6.0, -4.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 12.0, 16.0),  # ground
]
_PALETTE = np.random.default_rng(7).integers(30, 230, size=(64, 64, 3))


def texture(plane: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Colour (N, 3) uint8 at plane coordinates (a, b) m: 0.7 m squares of random colour."""
    i = (np.floor(a / 0.7).astype(int) + 17 * plane) % 64
    j = (np.floor(b / 0.7).astype(int) + 5 * plane) % 64
    return _PALETTE[i, j].astype(np.uint8)


def raycast(pose: Pose, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Exact image (H, W, 3) uint8 of the planes (nearest hit per pixel centre; sky = light grey)."""
    jj, ii = np.mgrid[0:height, 0:width]
    d_cam = np.stack([(ii + 0.5 - K[0, 2]) / K[0, 0], (jj + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(ii, float)], -1)
    d = d_cam.reshape(-1, 3) @ pose.rotation  # world directions (R^T d)
    c = pose.centre
    best = np.full(len(d), np.inf)
    out = np.full((len(d), 3), 200, np.uint8)
    for k, (o, u, v, eu, ev) in enumerate(PLANES):
        n = np.cross(u, v)
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((o - c) @ n) / denom
        p = c + t[:, None] * d
        a, b = (p - o) @ u, (p - o) @ v
        hit = (t > 0) & (t < best) & (a >= 0) & (a <= eu) & (b >= 0) & (b <= ev)
        best[hit] = t[hit]
        out[hit] = texture(k, a[hit], b[hit])
    return out.reshape(height, width, 3)


def sample_points(spacing: float = 0.1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz, rgb = [], []
    for k, (o, u, v, eu, ev) in enumerate(PLANES):
        a, b = np.meshgrid(np.arange(0, eu, spacing), np.arange(0, ev, spacing))
        a = (a + rng.uniform(0, spacing, a.shape)).ravel()
        b = (b + rng.uniform(0, spacing, b.shape)).ravel()
        xyz.append(o + a[:, None] * u + b[:, None] * v)
        rgb.append(texture(k, a, b))
    return np.concatenate(xyz), np.concatenate(rgb)


def K_of(f=F, w=W, h=H) -> np.ndarray:
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


def _pose(centre, target) -> Pose:
    return look_at_cam_from_world(np.array(centre, float), np.array(target, float))


MODERN = {f"demo-c{i:03d}": _pose([-3 + 1.5 * i, -1.0, 1.6], [0.5 * i - 1, 12, 3.0]) for i in range(5)}
HISTORIC = {
    "demo-h000": _pose([-1.0, 0.0, 1.7], [0.0, 12, 3.5]),
    "demo-h001": _pose([1.5, -0.5, 2.0], [-0.5, 12, 2.5]),
    "demo-h002": _pose([0.0, 1.0, 1.6], [1.0, 12, 3.0]),  # its file is deleted: "image gone"
    "demo-h003": _pose([0.0, 0.0, 1.6], [0.0, -30, 40.0]),  # looks up, away from every point: "no points in view"
}


def build_scene(root: Path, name: str = "synth") -> SceneLayout:
    """Write a complete scene folder (manifests, images, ENU model, alignment, registration)."""
    layout = SceneLayout(root / name)
    xyz, rgb = sample_points()
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=W, height=H, params=[F, W / 2, H / 2], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    rng = np.random.default_rng(1)
    tracks: dict[int, list[tuple[int, int]]] = {}
    rows = {"contemporary": [], "historic": []}
    for n, (image_id, pose) in enumerate(MODERN.items(), start=1):
        img = raycast(pose, K_of(), W, H)
        path = layout.images_dir("contemporary") / f"{image_id}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        rows["contemporary"].append({"image_id": image_id, "role": "contemporary", "path": layout.rel(path)})
        cam_pts = pose.transform(xyz)
        uv = cam_pts[:, :2] / cam_pts[:, 2:3] * F + [W / 2, H / 2]
        vis = np.flatnonzero((cam_pts[:, 2] > 0.5) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H))
        vis = rng.choice(vis, min(300, len(vis)), replace=False)
        kp = uv[vis] + rng.normal(0, 0.5, (len(vis), 2))  # keypoint noise 0.5 px
        image = pycolmap.Image(name=f"{image_id}.jpg", keypoints=kp, camera_id=1, image_id=n)
        rig = pycolmap.Rigid3d(pycolmap.Rotation3d(pose.rotation), pose.translation)
        rec.add_image_with_trivial_frame(image, rig)
        for k, p in enumerate(vis):
            tracks.setdefault(int(p), []).append((n, k))
    for p in range(len(xyz)):
        tr = pycolmap.Track()
        for image_id, k in tracks.get(p, []):
            tr.add_element(image_id, k)
        rec.add_point3D(xyz[p], tr, rgb[p])
    layout.enu_model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(layout.enu_model_dir))
    reg = []
    for image_id, pose in HISTORIC.items():
        img = to_grey(raycast(pose, K_of(), W, H))
        img = (np.clip(0.3 + 0.5 * img, 0, 1) * 255).astype(np.uint8)  # washed-out grey print
        path = layout.images_dir("historic") / f"{image_id}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), img)
        rows["historic"].append({"image_id": image_id, "role": "historic", "path": layout.rel(path)})
        q = pose.qvec_wxyz
        reg.append({
            "image_id": image_id, "status": "registered", "failure_reason": None,
            "qw": q[0], "qx": q[1], "qy": q[2], "qz": q[3],
            "tx": pose.translation[0], "ty": pose.translation[1], "tz": pose.translation[2],
            "frame": "enu", "camera_model": "SIMPLE_PINHOLE", "width": W, "height": H,
            "params": json.dumps([F, W / 2, H / 2]), "focal_px": F, "intrinsics_origin": "truth",
            "num_inliers": 120, "reproj_rmse_px": 1.1, "provenance": json.dumps({"method": "synthetic"}),
        })  # fmt: skip
    nan = float("nan")
    reg.append({"image_id": "demo-h004", "status": "failed", "failure_reason": "too few inliers", "qw": nan,
                "qx": nan, "qy": nan, "qz": nan, "tx": nan, "ty": nan, "tz": nan, "frame": "enu",
                "camera_model": "SIMPLE_PINHOLE", "width": W, "height": H, "params": "[]"})  # fmt: skip
    bad = dict(reg[0], image_id="demo-h005", params=json.dumps([F]))  # one parameter for a 3-parameter model
    reg.append(bad)
    (layout.images_dir("historic") / "demo-h002.jpg").unlink()
    write_parquet(layout.registration, pd.DataFrame(reg))
    for role, r in rows.items():
        write_parquet(layout.manifest(role), pd.DataFrame(r))
    return layout


def perturbed(pose: Pose, deg: float, metres: float, seed: int = 0) -> Pose:
    """``pose`` rotated by ``deg`` about a random axis and its centre moved ``metres`` in a random direction."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r = cv2.Rodrigues(axis * np.radians(deg))[0]
    move = rng.normal(size=3)
    move /= np.linalg.norm(move)
    return Pose.from_centre(r @ pose.rotation, pose.centre + metres * move)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return build_scene(tmp_path_factory.mktemp("root"))


@pytest.fixture(scope="module")
def validated(scene):
    summary = validate_poses(scene, config=ValidateConfig(modern_sample=3))
    return scene, summary


# --------------------------------------------------------------------------- metric functions


def test_gradient_ncc_identity_and_inversion():
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.random((60, 80)).astype(np.float32), (0, 0), 2)
    mask = np.ones_like(a, bool)
    assert gradient_ncc(a, a, mask) == pytest.approx(1.0, abs=1e-6)
    # contrast inversion keeps gradient magnitudes: still 1
    assert gradient_ncc(a, 1 - a, mask) == pytest.approx(1.0, abs=1e-6)
    b = cv2.GaussianBlur(rng.random((60, 80)).astype(np.float32), (0, 0), 2)
    assert abs(gradient_ncc(a, b, mask)) < 0.3
    assert np.isnan(gradient_ncc(a, b, np.zeros_like(mask)))


def test_edge_f1_hand_computed():
    q = np.zeros((20, 20), bool)
    q[10, 2:12] = True  # 10 query edge pixels
    r = np.zeros((20, 20), bool)
    r[11, 2:7] = True  # 5 render pixels 1 px away: matched
    r[18, 2:7] = True  # 5 render pixels 8 px away: not matched
    out = edge_f1(q, r, np.ones((20, 20), bool), tolerance_px=1.5)
    assert out["precision"] == pytest.approx(0.5)
    # query pixels at columns 2..6 have a render pixel within 1 px; column 7 is at sqrt(2) <= 1.5 as well
    assert out["recall"] == pytest.approx(0.6)
    assert out["f1"] == pytest.approx(2 * 0.5 * 0.6 / 1.1)


# --------------------------------------------------------------------------- renderer and diagnostics


def test_sparse_render_matches_the_raycast_at_the_true_pose():
    from histscene.render.sparse import SparseRenderer

    xyz, rgb = sample_points()
    pose = HISTORIC["demo-h000"]
    out = SparseRenderer(xyz, rgb).render(pose, K_of(), W, H)
    assert out["rgb"].shape == (H, W, 3) and out["depth"].shape == (H, W)
    truth = raycast(pose, K_of(), W, H).astype(np.float32) / 255
    covered = out["opacity"] >= 0.5
    assert covered.mean() > 0.8
    # away from colour edges the splat colour is the plane's colour
    err = np.abs(out["rgb"] - truth).mean(-1)[covered]
    assert np.median(err) < 0.02
    # depth of the facade centre pixel: distance along the optical axis to y = 12
    d = out["depth"][H // 2, W // 2]
    assert 11.0 < d < 13.5


def test_diagnostics_prefer_the_true_pose(scene):
    from histscene.render.sparse import SparseRenderer

    rec = pycolmap.Reconstruction(str(scene.enu_model_dir))
    queries, _ = load_queries(scene, rec, ValidateConfig(modern_sample=0))
    q = next(q for q in queries if q.image_id == "demo-h000")
    xyz, rgb = sample_points()
    renderer = SparseRenderer(xyz, rgb)
    image = cv2.cvtColor(cv2.imread(str(q.path)), cv2.COLOR_BGR2RGB)
    cfg = ValidateConfig()
    true_row = check_image(q, image, renderer, xyz, cfg)
    q.pose = perturbed(q.pose, 5.0, 1.0)
    bad_row = check_image(q, image, renderer, xyz, cfg)
    for m in ("grad_ncc", "edge_f1"):
        assert true_row[m] > bad_row[m] + 0.1, (m, true_row[m], bad_row[m])
    assert true_row["edge_f1"] > 0.5


def test_image_diagnostics_nan_without_coverage():
    g = np.zeros((40, 50), np.float32)
    out = image_diagnostics(g, g, np.zeros_like(g), DiagnosticsConfig())
    assert out["render_coverage"] == 0 and np.isnan(out["edge_f1"]) and np.isnan(out["grad_ncc"])


# --------------------------------------------------------------------------- the stage


def test_validate_poses_outputs(validated):
    layout, summary = validated
    t = pd.read_parquet(layout.validation)
    assert summary["renderer"] == "sparse" and set(t["renderer"]) == {"sparse"}
    assert summary["contemporary"] == 3 and summary["historic"] == 5  # failed registration not included
    st = dict(zip(t["image_id"], t["status"], strict=True))
    assert st["demo-h000"] == st["demo-h001"] == "ok"
    assert st["demo-h002"] == "missing_image" and st["demo-h003"] == "no_points_in_view"
    msg = t.set_index("image_id").loc["demo-h002", "message"]
    assert "demo-h002" in msg and "missing" in msg
    assert st["demo-h005"] == "bad_entry"
    msg = t.set_index("image_id").loc["demo-h005", "message"]
    assert "historic.parquet" in msg and "demo-h005" in msg and "params" in msg
    ok = t[t["status"] == "ok"]
    # modern images have tracks: the error is measured against their SfM keypoints (0.5 px noise)
    modern = t[t["role"] == "contemporary"]
    assert (modern["reproj_source"] == "sfm_track").all() and (modern["reproj_error_px"] < 1.5).all()
    assert (ok["num_points_in_view"] > 500).all()
    for p in list(ok["overlay_points"]) + list(ok["overlay_compare"]):
        img = cv2.imread(str(layout.abs(p)))
        assert img is not None and img.shape[0] > 100
    compare = cv2.imread(str(layout.abs(ok["overlay_compare"].iloc[0])))
    assert compare.shape[1] > 3 * compare.shape[0]  # three panels side by side
    assert layout.review_page.exists() and "demo-h000" in layout.review_page.read_text()
    doc = dec.load(layout)
    assert doc["decisions"]["demo-h002"]["decision"] == "reject"
    assert doc["decisions"]["demo-h000"]["by"] == "prescreen"
    assert doc["decisions"]["demo-h000"]["decision"] == "accept"


def test_rerun_reuses_rows_and_person_decisions_win(validated):
    layout, _ = validated
    before = pd.read_parquet(layout.validation)
    assert cli_main(["review", layout.name, "--root", str(layout.dir.parent), "--reject", "demo-h000"]) == 0
    summary = validate_poses(layout, config=ValidateConfig(modern_sample=3))
    assert summary["reused"] == summary["images"] - 2  # the image whose file is gone, the bad entry: tried again
    after = pd.read_parquet(layout.validation)
    pd.testing.assert_frame_equal(before, after)
    d = dec.load(layout)["decisions"]["demo-h000"]
    assert d["decision"] == "reject" and d["by"] == "person"  # the pre-screen did not overwrite it
    assert "demo-h000" not in accepted_ids(layout)


def test_review_cli_and_bad_decisions(validated, capsys):
    layout, _ = validated
    root = str(layout.dir.parent)
    assert cli_main(["review", layout.name, "--root", root, "--accept", "demo-h001", "demo-h000"]) == 0
    assert accepted_ids(layout) == ["demo-h000", "demo-h001"]
    assert accepted_ids(layout, require_person=True) == ["demo-h000", "demo-h001"]
    good = layout.decisions.read_text()
    # unknown id: clear message, nothing changed
    assert cli_main(["review", layout.name, "--root", root, "--accept", "demo-h999"]) == 2
    assert "demo-h999" in capsys.readouterr().err
    assert layout.decisions.read_text() == good
    # a file edited by hand into an invalid state is kept as it is and every writer refuses
    broken = good.replace('"accept"', '"maybe"', 1)
    layout.decisions.write_text(broken)
    assert cli_main(["review", layout.name, "--root", root, "--reject", "demo-h001"]) == 2
    assert "maybe" in capsys.readouterr().err
    assert layout.decisions.read_text() == broken
    with pytest.raises(ValueError, match="decision"):
        accepted_ids(layout)
    summary = validate_poses(layout, config=ValidateConfig(modern_sample=3))
    assert "decisions_error" in summary and layout.decisions.read_text() == broken
    layout.decisions.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        accepted_ids(layout)
    layout.decisions.write_text(good)


def test_import_downloaded_decisions(validated, tmp_path):
    layout, _ = validated
    doc = dec.apply_person(dec.load(layout), {"demo-h001": "reject"}, at="2030-01-01T00:00:00Z")
    path = tmp_path / "decisions.json"
    path.write_text(json.dumps(doc))
    assert cli_main(["review", layout.name, "--root", str(layout.dir.parent), "--import", str(path)]) == 0
    assert dec.load(layout)["decisions"]["demo-h001"] == {"decision": "reject", "by": "person",
                                                          "at": "2030-01-01T00:00:00Z"}  # fmt: skip


def test_accepted_ids_none_without_file(tmp_path):
    assert accepted_ids(SceneLayout(tmp_path / "nothing")) is None


def test_table3(validated, capsys):
    layout, _ = validated
    assert cli_main(["table3", layout.name, "--root", str(layout.dir.parent)]) == 0
    out = capsys.readouterr().out
    assert "| synth |" in out and r"\multicolumn{2}{c}{Gradient NCC}" in out
    t = pd.read_parquet(layout.validation)
    mean = t[t["role"] == "historic"]["edge_f1"].mean()
    assert f"{mean:.3f}" in out
    from histscene.review.table3 import table3_rows

    acc = accepted_ids(layout)
    (row,) = table3_rows([layout], historic="accepted")
    hist = t[(t["role"] == "historic") & t["image_id"].isin(acc)]
    assert row["n_historic"] == hist["edge_f1"].notna().sum()
    assert row["grad_ncc_historic"] == pytest.approx(hist["grad_ncc"].mean())
    assert row["n_contemporary"] == 3


def test_neural_renderer_used_when_checkpoint_exists(validated, monkeypatch, caplog):
    from histscene.render import select_renderer

    layout, _ = validated
    layout.neural_checkpoint.parent.mkdir(parents=True, exist_ok=True)
    layout.neural_checkpoint.write_bytes(b"not a checkpoint")
    try:
        with caplog.at_level("WARNING"):
            r = select_renderer(layout)  # histscene.neural cannot load it: falls back with a message
        assert r.name == "sparse" and "falling back" in caplog.text
    finally:
        layout.neural_checkpoint.unlink()


@pytest.mark.parametrize("verb", ["validate-poses", "review", "table3"])
def test_help(verb, capsys):
    with pytest.raises(SystemExit) as e:
        cli_main([verb, "--help"])
    assert e.value.code == 0 and verb in capsys.readouterr().out


def test_server_refuses_unknown_ids_and_keeps_the_file(validated):
    import threading
    import urllib.error
    import urllib.request

    from histscene.review.server import make_server

    layout, _ = validated
    server = make_server(layout, port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        before = layout.decisions.read_text()

        def post(body: dict) -> tuple[int, dict]:
            req = urllib.request.Request(f"{url}/api/decisions", json.dumps(body).encode(), method="POST")
            try:
                with urllib.request.urlopen(req, timeout=10) as resp:
                    return resp.status, json.loads(resp.read())
            except urllib.error.HTTPError as err:
                return err.code, json.loads(err.read())

        code, body = post({"decisions": {"demo-h999": "accept"}})
        assert code == 400 and "demo-h999" in body["error"]
        code, body = post({"decisions": {"demo-h001": "perhaps"}})
        assert code == 400
        assert layout.decisions.read_text() == before
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"{url}/overlays/..%2Fdiagnostics.parquet", timeout=10)
        assert e.value.code == 404
        code, body = post({"decisions": {"demo-h001": "reject"}})
        assert code == 200 and body["decisions"]["decisions"]["demo-h001"]["by"] == "person"
        assert dec.load(layout)["decisions"]["demo-h001"]["decision"] == "reject"
        page = urllib.request.urlopen(url + "/", timeout=10).read().decode()
        assert '"demo-h001"' in page and "histscene-decisions/1" in page
    finally:
        server.shutdown()
        server.server_close()


def test_a_loadable_neural_renderer_is_used_and_recorded(validated, monkeypatch):
    """The adapter around histscene.neural.load_renderer: picked when a checkpoint exists, named in every row."""
    import histscene.neural
    from histscene.render.sparse import SparseRenderer

    layout, _ = validated
    xyz, rgb = sample_points()

    class Backend:  # stands in for the TensoRF: same call, same output keys
        def __init__(self):
            self.inner = SparseRenderer(xyz, rgb)

        def render(self, pose, K, width, height):
            out = self.inner.render(pose, K, width, height)
            return {"rgb": out["rgb"], "depth": out["depth"], "opacity": out["opacity"]}

    monkeypatch.setattr(histscene.neural, "load_renderer", lambda lay: Backend(), raising=False)
    layout.neural_checkpoint.parent.mkdir(parents=True, exist_ok=True)
    layout.neural_checkpoint.write_bytes(b"checkpoint")
    try:
        summary = validate_poses(layout, config=ValidateConfig(modern_sample=3))
        t = pd.read_parquet(layout.validation)
        assert summary["renderer"] == "neural" and set(t["renderer"]) == {"neural"}
        assert summary["reused"] == 0  # a different renderer recomputes every row
    finally:
        layout.neural_checkpoint.unlink()
    validate_poses(layout, config=ValidateConfig(modern_sample=3))  # back to sparse for the other tests


def test_a_replaced_or_truncated_image_is_checked_again(tmp_path):
    """The reuse key holds the image's bytes; a truncated file is refused with its name, not scored."""
    layout = build_scene(tmp_path)
    first = validate_poses(layout, config=ValidateConfig(modern_sample=3))
    before = pd.read_parquet(layout.validation).set_index("image_id")
    assert before.loc["demo-h001", "status"] == "ok"
    path = layout.images_dir("historic") / "demo-h000.jpg"
    cv2.imwrite(str(path), cv2.imread(str(path))[:, ::-1])  # another photo, same size: mirrored
    jpeg = layout.images_dir("historic") / "demo-h001.jpg"
    data = jpeg.read_bytes()
    jpeg.write_bytes(data[: len(data) // 2])
    summary = validate_poses(layout, config=ValidateConfig(modern_sample=3))
    assert summary["reused"] == first["images"] - 4  # the two changed files, the missing one, the bad entry
    after = pd.read_parquet(layout.validation).set_index("image_id")
    assert after.loc["demo-h000", "key"] != before.loc["demo-h000", "key"]
    assert after.loc["demo-h000", "grad_ncc"] < before.loc["demo-h000", "grad_ncc"] - 0.1  # no longer the true view
    assert after.loc["demo-h001", "status"] == "unreadable"
    assert str(jpeg) in after.loc["demo-h001", "message"] and "truncated" in after.loc["demo-h001", "message"]
    assert summary["not_checkable"]["demo-h001"] == "unreadable"


def test_a_misspelt_scene_is_named(tmp_path, capsys):
    assert cli_main(["validate-poses", "synht", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "scene 'synht' does not exist" in err and "ENU model" not in err
    assert cli_main(["review", "synht", "--root", str(tmp_path)]) == 2
    assert "scene 'synht' does not exist" in capsys.readouterr().err
