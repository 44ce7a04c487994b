"""The scene folder: the one place that knows every artefact's path.

A scene folder lives at ``<root>/<scene name>/``. ``root`` comes from ``--root``, else the environment
variable ``HISTSCENE_ROOT``, else ``./histscene-data``. See docs/CONTRACTS.md for every file's format.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from histscene.errors import HistsceneError

ROOT_ENV = "HISTSCENE_ROOT"
_UMASK = os.umask(0o022)
os.umask(_UMASK)
DEFAULT_ROOT = "histscene-data"
ROLES = ("contemporary", "historic")


def resolve_root(root: str | os.PathLike | None = None) -> Path:
    """The parent folder of all scene folders."""
    if root is not None:
        return Path(root)
    return Path(os.environ.get(ROOT_ENV, DEFAULT_ROOT))


@dataclass(frozen=True)
class SceneLayout:
    """Every path of one scene folder. Stages read and write only through these properties."""

    dir: Path

    @classmethod
    def of(cls, name: str, root: str | os.PathLike | None = None) -> SceneLayout:
        return cls(resolve_root(root) / name)

    @property
    def name(self) -> str:
        return self.dir.name

    def require(self) -> SceneLayout:
        """This layout, after checking that its scene folder exists (HistsceneError naming it otherwise)."""
        if not self.dir.is_dir():
            raise HistsceneError(
                f"scene {self.name!r} does not exist: no scene folder {self.dir} (check the name and --root, or "
                f"build it first: histscene build {self.name})"
            )
        return self

    # --- configuration and bookkeeping
    @property
    def config(self) -> Path:
        """The resolved scene config (TOML) the folder was built with."""
        return self.dir / "config.toml"

    @property
    def stages_dir(self) -> Path:
        return self.dir / "stages"

    def stage_marker(self, stage: str) -> Path:
        """JSON written when a stage completes: its config digest, time taken, summary."""
        return self.stages_dir / f"{stage}.done.json"

    @property
    def log(self) -> Path:
        """Text: histscene's and COLMAP's log lines of every `histscene build` (appended; -v prints them instead)."""
        return self.dir / "build.log"

    # --- ingest
    def manifest(self, role: str) -> Path:
        """Parquet, one row per image of that role (columns: docs/CONTRACTS.md#manifests)."""
        return self.dir / "manifests" / f"{role}.parquet"

    def images_dir(self, role: str) -> Path:
        return self.dir / "images" / role

    @property
    def ingest_report(self) -> Path:
        """Images that were rejected at ingest, with reasons (JSON)."""
        return self.dir / "manifests" / "rejected.json"

    def raw_manifest(self, source: str) -> Path:
        """Parquet: one remote source's own manifest rows (same columns), before the ingest stage merges them."""
        return self.dir / "manifests" / "raw" / f"{source}.parquet"

    def raw_rejected(self, source: str) -> Path:
        """JSON: the candidates of one remote source that its filters or the downloader rejected, with reasons."""
        return self.dir / "manifests" / "raw" / f"{source}.rejected.json"

    def download_ledger(self, source: str) -> Path:
        """JSON lines: one per finished download (sha256, bytes, pixel size), so a rerun resumes."""
        return self.dir / "manifests" / "raw" / f"{source}.downloads.jsonl"

    @property
    def dataset_card(self) -> Path:
        """Markdown: counts, licences and the attribution of every image."""
        return self.dir / "DATASET_CARD.md"

    # --- demo ground truth (the builder's stages never read it; only the audit does)
    @property
    def truth_dir(self) -> Path:
        return self.dir / "demo_truth"

    @property
    def truth_cameras(self) -> Path:
        """Parquet: every demo image's exact pose, intrinsics and landmark visibility."""
        return self.truth_dir / "cameras.parquet"

    @property
    def truth_scene(self) -> Path:
        """JSON: the demo's geometry (primitives) so checks can measure distances to true surfaces."""
        return self.truth_dir / "scene.json"

    # --- reconstruct
    @property
    def sfm_dir(self) -> Path:
        return self.dir / "sfm"

    @property
    def database(self) -> Path:
        return self.sfm_dir / "database.db"

    @property
    def pairs(self) -> Path:
        return self.sfm_dir / "pairs.txt"

    @property
    def model_dir(self) -> Path:
        """The largest SfM model in its own (arbitrary) frame, COLMAP binary."""
        return self.sfm_dir / "model"

    @property
    def learned_database(self) -> Path:
        """COLMAP database of the contemporary frames' learned features and matches (reconstruct features)."""
        return self.sfm_dir / "learned.db"

    @property
    def learned_features(self) -> Path:
        """Cached ALIKED features of the contemporary frames, one .npz per image (reconstruct / register)."""
        return self.sfm_dir / "learned_features"

    @property
    def reconstruct_report(self) -> Path:
        return self.sfm_dir / "reconstruct.json"

    # --- align
    @property
    def enu_model_dir(self) -> Path:
        """The same model transformed into the scene ENU frame (metres), COLMAP binary."""
        return self.sfm_dir / "model_enu"

    @property
    def alignment(self) -> Path:
        """JSON: ``enu_from_model`` Sim3, residuals (m), inlier count, quality gate, ``metric`` flag."""
        return self.dir / "alignment.json"

    # --- register
    @property
    def registration(self) -> Path:
        """Parquet: per historic image status, cam_from_world (ENU), intrinsics, matches, inliers, RMSE."""
        return self.dir / "registration" / "historic.parquet"

    @property
    def registration_work(self) -> Path:
        """Per-image partial results so an interrupted registration resumes."""
        return self.dir / "registration" / "work"

    @property
    def registration_report(self) -> Path:
        return self.dir / "registration" / "report.json"

    @property
    def registration_joint(self) -> Path:
        """JSON: joint registration (sub-models of the historic photos, what was attached and why not)."""
        return self.dir / "registration" / "joint.json"

    # --- validate-poses and review
    @property
    def validation_dir(self) -> Path:
        return self.dir / "validation"

    @property
    def validation(self) -> Path:
        """Parquet: per image diagnostics (gradient NCC, Edge F1, grey SSIM, reprojection counts)."""
        return self.validation_dir / "diagnostics.parquet"

    @property
    def overlays_dir(self) -> Path:
        return self.validation_dir / "overlays"

    @property
    def review_page(self) -> Path:
        return self.validation_dir / "review.html"

    @property
    def decisions(self) -> Path:
        """JSON: accept / reject per historic image id, with who decided (person or pre-screen)."""
        return self.validation_dir / "decisions.json"

    # --- features and targets
    @property
    def feature_cache_dir(self) -> Path:
        return self.dir / "features"

    @property
    def targets_dir(self) -> Path:
        return self.dir / "targets"

    @property
    def targets(self) -> Path:
        """Parquet: per contemporary image its nearest-historic distance and kept flag."""
        return self.targets_dir / "selection.parquet"

    @property
    def targets_report(self) -> Path:
        return self.targets_dir / "report.json"

    @property
    def targets_distance_plot(self) -> Path:
        """PNG: distribution of nearest-historic embedding distances with the selection threshold."""
        return self.targets_dir / "distances.png"

    @property
    def targets_contact_sheet(self) -> Path:
        """PNG: thumbnails of the kept and the dropped contemporary images."""
        return self.targets_dir / "contact_sheet.png"

    # --- neural scene
    @property
    def neural_dir(self) -> Path:
        return self.dir / "neural"

    @property
    def neural_checkpoint(self) -> Path:
        return self.neural_dir / "tensorf.pt"

    @property
    def neural_partial_checkpoint(self) -> Path:
        """The last resume checkpoint of a neural training run still in progress (removed when it ends)."""
        return self.neural_dir / "tensorf.partial.pt"

    @property
    def neural_report(self) -> Path:
        """JSON: the neural scene's preset, training curve (held-out PSNR vs minutes) and held-out metrics."""
        return self.neural_dir / "report.json"

    @property
    def ray_cache(self) -> Path:
        return self.neural_dir / "rays.npz"

    # --- the ray-query localiser (histscene.localise)
    def localiser_checkpoint(self, backbone: str, preset: str) -> Path:
        """The localiser trained on this scene's contemporary frames with patch backbone ``backbone``."""
        return self.dir / "localiser" / f"{backbone}-{preset}.pt"

    # --- domain adaptation (histscene.adapt)
    def token_cyclegan_checkpoint(self, backbone: str, preset: str) -> Path:
        """HistReNeRF's token CycleGAN trained on this scene's historic-train vs target token grids of ``backbone``."""
        return self.dir / "adapt" / f"token-cyclegan-{backbone}-{preset}.pt"

    # --- splits, ground truth, stats, audit
    @property
    def splits(self) -> Path:
        """JSON: {test, train, targets}: lists of image ids, plus how each was decided."""
        return self.dir / "splits.json"

    def ground_truth(self, split: str = "test") -> Path:
        """JSON read by the evaluator: per ``<scene>/<image id>`` the reference cam_from_world (ENU)."""
        return self.dir / "gt" / f"{split}.json"

    @property
    def stats(self) -> Path:
        """JSON: the scene's Table 1 row."""
        return self.dir / "stats.json"

    @property
    def audit(self) -> Path:
        """JSON: demo only: reconstruction and registration errors against the exact truth."""
        return self.dir / "audit.json"

    # --- helpers
    def rel(self, path: Path) -> str:
        """A path relative to the scene folder, as stored in manifests."""
        return Path(path).relative_to(self.dir).as_posix()

    def abs(self, rel_path: str) -> Path:
        return self.dir / rel_path


# --------------------------------------------------------------------------- atomic writes


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path next to ``path``; rename it over ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():  # mkstemp makes 0600 files; give the result the permissions a plain open() would
            os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write JSON atomically (never a half-written file)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except json.JSONDecodeError as err:
        raise HistsceneError(f"{path}: not valid JSON ({err})") from err


def write_parquet(path: str | os.PathLike, frame) -> None:
    """Write a pandas DataFrame to Parquet atomically."""
    with atomic_path(path, suffix=".parquet") as tmp:
        frame.to_parquet(tmp, index=False)


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
