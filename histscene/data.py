"""The public scene API for relocalisation methods: what a method may read from a built scene.

    from histscene.data import Scene
    scene = Scene.open("demo")                     # <root>/demo, root: $HISTSCENE_ROOT or ./histscene-data
    for q in scene.test:                           # the test queries (historic photos)
        rgb = q.load()                             # (H, W, 3) uint8
    scene.contemporary[0].cam_from_world           # a Pose: cam_from_world, OpenCV axes, scene ENU metres

Four image subsets, each a list of :class:`SceneImage`: ``test`` (the split's historic queries),
``historic_train`` (historic photos outside the test split: adaptation data), ``targets`` (the selected
contemporary adaptation targets) and ``contemporary`` (every contemporary frame). Every record carries its
file, size, intrinsics, ``cam_from_world`` and provenance (licence, creator, how its pose was obtained).
A test query's pose and intrinsics are the answer the evaluator scores against, so they are ``None`` unless
``Scene.open(..., reveal_test_poses=True)`` (analysis and oracle checks; a submission must not use them).

:class:`SceneDataset` is a PyTorch ``Dataset`` over any list of records; :meth:`Scene.write_predictions`
writes a predictions file the evaluator accepts (histscene.evaluation's writer and validator), refusing ids
that are not queries of the split. The neural scene is reached through :meth:`Scene.ray_cache` and
:meth:`Scene.renderer`.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from histscene.errors import HistsceneError
from histscene.geometry import Pose, pose_from_rigid3d, up_from_cameras
from histscene.layout import SceneLayout, read_json

log = logging.getLogger(__name__)

SUBSETS = ("test", "historic_train", "targets", "contemporary")
FRAME = "scene ENU (east, north, up), metres; cam_from_world, OpenCV axes (x right, y down, z forward)"
# manifest columns copied into every record's provenance
PROVENANCE_COLUMNS = (
    "source",
    "source_id",
    "url",
    "licence",
    "licence_url",
    "creator",
    "attribution",
    "title",
    "date",
    "year",
)


@dataclass(frozen=True, kw_only=True)
class Intrinsics:
    """A COLMAP camera: ``model`` name, image size (px) and ``params`` in COLMAP order."""

    model: str  # COLMAP camera model, e.g. SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL
    width: int  # px
    height: int  # px
    params: tuple[float, ...]  # COLMAP order (focal lengths and principal point in px, then distortion)
    origin: str  # where they come from: sfm, pnp, exif, prior, truth

    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole matrix (px; COLMAP's pixel convention: pixel (i, j)'s centre at (i + 0.5, j + 0.5));
        distortion parameters, if any, are not in it."""
        import pycolmap

        cam = pycolmap.Camera(model=self.model, width=self.width, height=self.height, params=list(self.params))
        return np.asarray(cam.calibration_matrix(), float)


@dataclass(frozen=True, kw_only=True)
class SceneImage:
    """One image of a scene and everything known about it."""

    image_id: str  # <source>-<source id>
    query_id: str  # "<scene>/<image id>": the key of predictions and ground truth
    role: str  # "historic" or "contemporary"
    subset: str  # one of SUBSETS
    path: Path  # the image file
    width: int  # px of the stored file
    height: int  # px
    intrinsics: Intrinsics | None  # None where unknown (unregistered, or a hidden test query)
    cam_from_world: Pose | None  # scene ENU metres, OpenCV axes; None where unknown or hidden
    provenance: dict = field(default_factory=dict)  # manifest credits + how the pose was obtained

    def load(self) -> np.ndarray:
        """The image as RGB uint8, (H, W, 3); grey files are replicated into three channels."""
        from histscene.features.base import load_image

        return load_image(self.path)


def _clean(value):
    """A manifest cell as plain JSON (NaN / NA -> None, numpy scalars -> Python)."""
    if value is None:
        return None
    if isinstance(value, np.generic):
        value = value.item()
    try:
        if value != value:  # NaN
            return None
    except (TypeError, ValueError):  # pandas NA
        return None
    return value


def _read_manifest(layout: SceneLayout, role: str):
    import pandas as pd

    path = layout.manifest(role)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: build the scene first (histscene build {layout.name})")
    return pd.read_parquet(path).set_index("image_id", drop=False)


def _credits(row) -> dict:
    return {k: _clean(row.get(k)) for k in PROVENANCE_COLUMNS if k in row}


def _contemporary(layout: SceneLayout, manifest, subset: str, ids: list[str], model) -> list[SceneImage]:
    """Contemporary records; poses and intrinsics from the ENU SfM model (image name = manifest path)."""
    by_name = {im.name: im for im in model.images.values() if im.has_pose}
    out = []
    for image_id in ids:
        if image_id not in manifest.index:
            where = layout.manifest("contemporary")
            raise HistsceneError(f"{layout.splits}: {subset} image {image_id!r} is not in {where}")
        row = manifest.loc[image_id]
        im = by_name.get(row["path"])
        pose = intr = None
        if im is not None:
            cam = model.cameras[im.camera_id]
            pose = pose_from_rigid3d(im.cam_from_world())
            intr = Intrinsics(
                model=cam.model.name,
                width=int(cam.width),
                height=int(cam.height),
                params=tuple(float(p) for p in cam.params),
                origin="sfm",
            )
        how = "SfM model (sfm/model_enu), aligned to ENU" if im is not None else "not in the SfM model: no pose"
        out.append(
            SceneImage(
                image_id=image_id,
                query_id=f"{layout.name}/{image_id}",
                role="contemporary",
                subset=subset,
                path=layout.abs(row["path"]),
                width=int(row["width"]),
                height=int(row["height"]),
                intrinsics=intr,
                cam_from_world=pose,
                provenance={**_credits(row), "pose": how},
            )
        )
    return out


def _historic_train(layout: SceneLayout, manifest, ids: list[str]) -> list[SceneImage]:
    """Historic training records; poses (registered ones only) from ``registration/historic.parquet``."""
    import pandas as pd

    reg = pd.read_parquet(layout.registration).set_index("image_id") if layout.registration.exists() else None
    out = []
    for image_id in ids:
        if image_id not in manifest.index:
            raise HistsceneError(f"{layout.splits}: train image {image_id!r} is not in {layout.manifest('historic')}")
        row = manifest.loc[image_id]
        pose = intr = None
        how: dict = {"pose": "not registered: no pose"}
        if reg is not None and image_id in reg.index and reg.loc[image_id, "status"] == "registered":
            r = reg.loc[image_id]
            if r["frame"] == "enu":
                pose = Pose.from_qt([r.qw, r.qx, r.qy, r.qz], [r.tx, r.ty, r.tz])
                intr = Intrinsics(
                    model=str(r.camera_model),
                    width=int(r.width),
                    height=int(r.height),
                    params=tuple(json.loads(r.params)),
                    origin=str(r.intrinsics_origin),
                )
            how = {
                "pose": f"registration ({r['frame']} frame)",
                "registration": json.loads(_clean(r.provenance) or "{}"),
            }
        out.append(
            SceneImage(
                image_id=image_id,
                query_id=f"{layout.name}/{image_id}",
                role="historic",
                subset="historic_train",
                path=layout.abs(row["path"]),
                width=int(row["width"]),
                height=int(row["height"]),
                intrinsics=intr,
                cam_from_world=pose,
                provenance={**_credits(row), **how},
            )
        )
    return out


def _test_queries(layout: SceneLayout, manifest, split: str, reveal: bool) -> tuple[list[SceneImage], dict]:
    path = layout.ground_truth(split)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: build the scene first (histscene build {layout.name})")
    gt = read_json(path)
    out = []
    for qid, entry in sorted(gt["queries"].items()):
        image_id = qid.split("/", 1)[1]
        if image_id not in manifest.index:
            raise HistsceneError(f"{path}: query {qid!r} is not in {layout.manifest('historic')}")
        row = manifest.loc[image_id]
        pose = intr = None
        if reveal:
            pose = Pose.from_qt(entry["qvec_wxyz"], entry["tvec"])
            c = entry["camera"]
            intr = Intrinsics(
                model=c["model"],
                width=int(c["width"]),
                height=int(c["height"]),
                params=tuple(c["params"]),
                origin="reference",
            )
        prov = {**_credits(row), "pose": f"reference pose of {path.name}" if reveal else "hidden (the answer)"}
        out.append(
            SceneImage(
                image_id=image_id,
                query_id=qid,
                role="historic",
                subset="test",
                path=layout.abs(row["path"]),
                width=int(row["width"]),
                height=int(row["height"]),
                intrinsics=intr,
                cam_from_world=pose,
                provenance=prov,
            )
        )
    return out, gt


@dataclass(frozen=True, kw_only=True)
class Scene:
    """A built scene as a relocalisation method sees it (open with :meth:`Scene.open`)."""

    name: str  # the scene folder's name
    layout: SceneLayout  # every path of the folder
    split: str  # the query split (gt/<split>.json)
    metric: bool  # True: ENU metres (the GPS alignment passed its gate); False: model units
    test: list[SceneImage]  # the split's queries
    historic_train: list[SceneImage]  # historic photos outside the test split
    targets: list[SceneImage]  # selected contemporary adaptation targets
    contemporary: list[SceneImage]  # every contemporary frame
    frame: str = FRAME

    @classmethod
    def open(
        cls, name: str, root: str | os.PathLike | None = None, *, split: str = "test", reveal_test_poses: bool = False
    ) -> Scene:
        """Open the built scene ``<root>/<name>`` (root: ``$HISTSCENE_ROOT`` or ``./histscene-data``).

        ``reveal_test_poses``: fill the test queries' reference poses and intrinsics (for analysis only).
        Missing files are errors naming the file and the command that makes it.
        """
        from histscene.io import load_model

        layout = SceneLayout.of(name, root)
        if not layout.dir.is_dir():
            raise FileNotFoundError(f"{layout.dir}: no such scene folder (histscene build {name})")
        if not layout.splits.exists():
            raise FileNotFoundError(f"{layout.splits} is missing: build the scene first (histscene build {name})")
        splits = read_json(layout.splits)
        historic = _read_manifest(layout, "historic")
        contemporary = _read_manifest(layout, "contemporary")
        test, gt = _test_queries(layout, historic, split, reveal_test_poses)
        model = load_model(layout)
        test_ids = {q.image_id for q in test}
        return cls(
            name=layout.name,
            layout=layout,
            split=split,
            metric=bool(gt.get("metric", False)),
            test=test,
            historic_train=_historic_train(layout, historic, [i for i in splits["train"] if i not in test_ids]),
            targets=_contemporary(layout, contemporary, "targets", list(splits["targets"]), model),
            contemporary=_contemporary(layout, contemporary, "contemporary", list(contemporary.index), model),
        )

    def images(self, subset: str) -> list[SceneImage]:
        """The records of one of ``SUBSETS``."""
        if subset not in SUBSETS:
            raise HistsceneError(f"unknown subset {subset!r}; known: {', '.join(SUBSETS)}")
        return getattr(self, subset)

    def dataset(self, subset: str, *, size: tuple[int, int] | None = None) -> SceneDataset:
        """A PyTorch Dataset over one subset (see :class:`SceneDataset`)."""
        return SceneDataset(self.images(subset), size=size)

    def down_vector(self) -> np.ndarray:
        """Unit (3,) ENU: the posed contemporary cameras' mean image-down direction (-up, from their x axes)."""
        rots = np.stack([im.cam_from_world.rotation for im in self.contemporary if im.cam_from_world is not None])
        up, _ = up_from_cameras(rots)
        return -up

    def ray_cache(self):
        """The neural scene's candidate rays (:class:`histscene.neural.rays.RayCache`); an error naming the
        command to run when there is none."""
        from histscene.neural import load_ray_cache

        return load_ray_cache(self.layout)

    def renderer(self, device: str | None = None):
        """The neural scene's renderer (``.render(pose, K, width, height)``, histscene.neural)."""
        from histscene.neural import load_renderer

        return load_renderer(self.layout, device)

    def write_predictions(
        self,
        path: str | os.PathLike,
        method: str,
        poses: dict[str, Pose | None],
        *,
        metadata: dict | None = None,
        reasons: dict[str, str] | None = None,
        extras: dict[str, dict[str, float]] | None = None,
    ) -> Path:
        """Write a predictions file for this scene's split (``histscene.evaluation.write_predictions``).

        ``poses``: query id (``"<scene>/<image id>"``, :attr:`SceneImage.query_id`) -> cam_from_world Pose
        (scene ENU metres) or None for an explicit failure. Every query of the split must be present (a
        method says when it failed) and no other id may be: either is a ValueError naming the ids.
        """
        from histscene.evaluation import write_predictions

        wanted = {q.query_id for q in self.test}
        unknown = sorted(set(poses) - wanted)
        missing = sorted(wanted - set(poses))
        if unknown:
            raise HistsceneError(
                f"{path}: {len(unknown)} prediction(s) for ids that are not queries of split {self.split!r} of "
                f"{self.name}: {', '.join(unknown[:5])}"
            )
        if missing:
            raise HistsceneError(
                f"{path}: no prediction for {len(missing)} query(ies) of split {self.split!r}: "
                f"{', '.join(missing[:5])} (give None for an explicit failure)"
            )
        meta = {"scene": self.name, "split": self.split, **(metadata or {})}
        return write_predictions(path, method, poses, metadata=meta, reasons=reasons, extras=extras)


class SceneDataset(torch.utils.data.Dataset):
    """A PyTorch map-style Dataset over scene records (any subset, or a mix).

    Item ``i`` is a dict: ``image`` (3, H, W) float32 in [0, 1]; ``K`` (3, 3) float64 pinhole matrix in px of
    the returned image; ``cam_from_world`` (4, 4) float64 (scene ENU metres, OpenCV axes); ``image_id``,
    ``query_id`` (str); ``index`` (int). Unknown ``K`` / ``cam_from_world`` are all-NaN so that the default
    collate still stacks them. ``size=(W, H)`` resizes every image (INTER_AREA) and scales ``K`` to match; without
    it, batch only images of one size.
    """

    def __init__(self, images: list[SceneImage], *, size: tuple[int, int] | None = None):
        self.images = list(images)
        self.size = size

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict:
        import cv2

        rec = self.images[i]
        rgb = rec.load()
        h0, w0 = rgb.shape[:2]
        K = rec.intrinsics.K.copy() if rec.intrinsics is not None else np.full((3, 3), np.nan)
        if rec.intrinsics is not None and (rec.intrinsics.width, rec.intrinsics.height) != (w0, h0):
            K[:2] *= np.array([[w0 / rec.intrinsics.width], [h0 / rec.intrinsics.height]])
        if self.size is not None and tuple(self.size) != (w0, h0):
            w, h = self.size
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            K[:2] *= np.array([[w / w0], [h / h0]])
        pose = rec.cam_from_world.matrix() if rec.cam_from_world is not None else np.full((4, 4), np.nan)
        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float() / 255.0,
            "K": torch.from_numpy(K),
            "cam_from_world": torch.from_numpy(pose),
            "image_id": rec.image_id,
            "query_id": rec.query_id,
            "index": i,
        }
