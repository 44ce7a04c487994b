"""Which local features a build uses: ``features = "auto"`` (the default) resolved against the installed weights.

``build.register.features = "auto"`` is ``sift+aliked-lightglue`` (SIFT first, the learned features for the photos
SIFT leaves) where the two published checkpoints are installed, else ``sift`` with a warning that every output
records. ``build.reconstruct.features = "auto"`` is ``aliked-lightglue`` for scenes the known-pose mapper maps
(frames with GPS and headings) where the weights are installed, else ``sift``. An explicit value is used as given.

Installed weights that are not the published files (another version, a damaged copy) stop an ``auto`` build with
both digests named: a build does not silently fall back from learned to SIFT because a file changed.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

from histscene.build.learned.weights import LEARNED_FILES, weights_dir
from histscene.config import RegisterConfig
from histscene.errors import HistsceneError
from histscene.io import sha256_file

log = logging.getLogger("histscene.build.learned")

AUTO = "auto"
LEARNED_REGISTER = "sift+aliked-lightglue"  # what register's auto becomes with the weights
LEARNED_RECONSTRUCT = "aliked-lightglue"  # what reconstruct's auto becomes with the weights (known-pose scenes)
_DIGESTS: dict[tuple, str] = {}  # (path, size, mtime_ns) -> sha256: a file is hashed once per process


class WeightsMismatch(HistsceneError):
    """Installed checkpoint files whose SHA-256 is not the published one."""


@dataclass(frozen=True, kw_only=True)
class FeatureChoice:
    """The features a build resolved to, and why (written into the reconstruct and register reports)."""

    requested_register: str  # build.register.features as configured
    requested_reconstruct: str  # build.reconstruct.features as configured
    register: str  # what the register stage runs
    reconstruct_learned_allowed: bool  # reconstruct's auto may use learned matching (known-pose scenes only)
    weights_dir: str
    weights_installed: bool  # both published checkpoints are in weights_dir
    warning: str  # empty, or why SIFT runs where the learned features were meant to

    def reconstruct(self, mapper: str) -> str:
        """Reconstruct's features once its mapper is known (learned matching needs the known-pose mapper)."""
        if self.requested_reconstruct != AUTO:
            return self.requested_reconstruct
        return LEARNED_RECONSTRUCT if self.reconstruct_learned_allowed and mapper == "known_poses" else "sift"

    def to_json(self) -> dict:
        return asdict(self)

    def fingerprint(self) -> dict:
        """What a stage's fingerprint takes from the choice (not the folder path: only what it resolves to)."""
        return {"register": self.register, "learned_allowed": self.reconstruct_learned_allowed}


def _digest(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _DIGESTS:
        _DIGESTS[key] = sha256_file(path)
    return _DIGESTS[key]


def installed_weights(cfg: RegisterConfig) -> tuple[Path, bool]:
    """(folder, whether both published checkpoints are in it). Files present with another SHA-256:
    WeightsMismatch naming each file, the digest found and the published one."""
    folder = weights_dir(cfg)
    paths = {spec: folder / spec.name for spec in LEARNED_FILES.values()}
    if not all(p.is_file() for p in paths.values()):
        return folder, False
    wrong = [(p, d, spec.sha256) for spec, p in paths.items() if (d := _digest(p)) != spec.sha256]
    if wrong:
        detail = "; ".join(f"{p}: sha256 {d}, published {want}" for p, d, want in wrong)
        raise WeightsMismatch(
            f"build.register.features = 'auto' found learned-feature checkpoints that are not the published files "
            f"({detail}). Reinstall them with `histscene weights`, or name the features explicitly "
            "(build.register.features = 'aliked-lightglue' runs your own checkpoints, recorded as unpublished; "
            "'sift' runs without them)"
        )
    return folder, True


def choose(register: RegisterConfig, reconstruct_features: str) -> FeatureChoice:
    """Resolve ``auto`` for the register and reconstruct stages against the installed weights."""
    wants_auto = AUTO in (register.features, reconstruct_features)
    if register.features == AUTO:
        folder, installed = installed_weights(register)  # the published files, or WeightsMismatch
    else:  # learned features named explicitly may run the user's own checkpoints (recorded as unpublished)
        folder = weights_dir(register)
        installed = wants_auto and all((folder / spec.name).is_file() for spec in LEARNED_FILES.values())
    warning = ""
    if register.naive:
        chosen = "sift"
    elif register.features == AUTO:
        chosen = LEARNED_REGISTER if installed else "sift"
    else:
        chosen = register.features
    if wants_auto and not installed:
        warning = (
            f"learned features not installed ({folder} lacks {', '.join(s.name for s in LEARNED_FILES.values())}): "
            "SIFT runs instead. On real archival photographs SIFT registers few photos; run `histscene weights` "
            "once, then rebuild (the stages that use them rerun)"
        )
    return FeatureChoice(
        requested_register=register.features,
        requested_reconstruct=reconstruct_features,
        register=chosen,
        reconstruct_learned_allowed=installed and chosen != "sift",
        weights_dir=str(folder),
        weights_installed=installed,
        warning=warning,
    )


def scene_choice(scene) -> FeatureChoice:
    """:func:`choose` for a SceneConfig."""
    return choose(scene.build.register, scene.build.reconstruct.features)
