"""The embedder registry (a plain dict) and loading with the offline fallback."""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field

from histscene.errors import HistsceneError
from histscene.features.base import Embedder, WeightsUnavailable

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class EmbedderEntry:
    kind: str  # "global" (one vector per image) or "patch" (a grid x grid x C token grid, the localiser's input)
    factory: str  # "module:Class", imported only when used (torch, open_clip and timm are heavy)
    fallback: str | None = None  # the registry key used, with a warning, when weights are unavailable
    checkpoint_env: str | None = None  # environment variable naming a local checkpoint
    summary: str = ""


EMBEDDERS: dict[str, EmbedderEntry] = {
    "clip": EmbedderEntry(
        kind="global",
        factory="histscene.features.clip:ClipEmbedder",
        fallback="classical-global",
        checkpoint_env="HISTSCENE_CLIP_CHECKPOINT",
        summary="CLIP image embedding through open_clip (default ViT-B-32 / openai)",
    ),
    "classical-global": EmbedderEntry(
        kind="global",
        factory="histscene.features.classical:ClassicalGlobalEmbedder",
        summary="CLAHE + uniform LBP texture histogram of the grey image (offline, no weights)",
    ),
    "classical-gradient": EmbedderEntry(
        kind="global",
        factory="histscene.features.classical:GradientPyramidEmbedder",
        summary="grey gradient-orientation spatial pyramid (offline, no weights; comparison only)",
    ),
    "dinov2": EmbedderEntry(
        kind="patch",
        factory="histscene.features.dinov2:Dinov2PatchEncoder",
        fallback="classical-patch",
        checkpoint_env="HISTSCENE_DINOV2_CHECKPOINT",
        summary="DINOv2 ViT-S/14 last-layer patch tokens through timm, 16x16x384",
    ),
    "classical-patch": EmbedderEntry(
        kind="patch",
        factory="histscene.features.classical:ClassicalPatchEncoder",
        summary="DAISY on the DINOv2 patch grid (offline, no weights), 16x16x256",
    ),
    # offline candidates whose published weights ship in wheels (histscene/features/dense.py); no fallback: asking
    # for one of them and silently getting another backbone would mislabel a comparison
    "aliked": EmbedderEntry(
        kind="patch",
        factory="histscene.features.dense:AlikedBackbone",
        summary="ALIKED-n16 dense descriptor map (kornia), area-pooled, 16x16x128",
    ),
    "disk": EmbedderEntry(
        kind="patch",
        factory="histscene.features.dense:DiskBackbone",
        summary="DISK dense descriptor map (kornia), area-pooled, 16x16x128",
    ),
    "xfeat": EmbedderEntry(
        kind="patch",
        factory="histscene.features.dense:XfeatBackbone",
        summary="XFeat 1/8-resolution descriptor map (kornia), area-pooled, 16x16x64",
    ),
    "efficientnet-lite0": EmbedderEntry(
        kind="patch",
        factory="histscene.features.dense:EfficientNetLite0Backbone",
        summary="EfficientNet-Lite0 ImageNet features, last stage at 512 px input, 16x16x320",
    ),
    "mobilenetv2": EmbedderEntry(
        kind="patch",
        factory="histscene.features.dense:MobileNetV2Backbone",
        summary="MobileNetV2 ImageNet features, last inverted residual at 512 px input, 16x16x320",
    ),
}

DEFAULT_BACKBONE = "dinov2"  # the paper's backbone; falls back to classical-patch where its weights are missing


def backbones() -> list[str]:
    """Registry keys of the token-grid backbones (kind "patch"), the default first."""
    return [DEFAULT_BACKBONE] + [k for k, e in EMBEDDERS.items() if e.kind == "patch" and k != DEFAULT_BACKBONE]


@dataclass(kw_only=True)
class LoadedEmbedder:
    """An embedder together with how it was chosen; ``info()`` goes into every output that used it."""

    embedder: Embedder
    requested: str  # the registry key asked for
    fallback: bool = False  # True when a classical substitute replaced the requested embedder
    reason: str = ""  # why the fallback happened
    options: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.embedder.name

    def info(self) -> dict:
        return {
            "embedder_requested": self.requested,
            "embedder_used": self.embedder.name,
            "fallback": self.fallback,
            "fallback_reason": self.reason or None,
            "description": self.embedder.describe(),
        }


def _construct(name: str, options: dict) -> Embedder:
    if name not in EMBEDDERS:
        raise HistsceneError(f"unknown embedder {name!r}; known: {', '.join(EMBEDDERS)}")
    module_name, cls_name = EMBEDDERS[name].factory.split(":")
    return getattr(importlib.import_module(module_name), cls_name)(**options)


def load_embedder(
    name: str, *, options: dict | None = None, allow_fallback: bool = True, kind: str | None = None
) -> LoadedEmbedder:
    """Construct the embedder ``name`` (a key of EMBEDDERS) with ``options`` (its keyword arguments).

    When its weights are unavailable (WeightsUnavailable) and ``allow_fallback``, the entry's classical
    fallback is used instead and a warning is logged; the result says so (``fallback=True``). A checkpoint of
    the wrong architecture (CheckpointMismatch) or a missing checkpoint file is an error, never a fallback.
    ``kind``, when given, must match the entry's kind ("global" or "patch").
    """
    if name not in EMBEDDERS:
        raise HistsceneError(f"unknown embedder {name!r}; known: {', '.join(EMBEDDERS)}")
    entry = EMBEDDERS[name]
    if kind is not None and entry.kind != kind:
        known = [k for k, e in EMBEDDERS.items() if e.kind == kind]
        raise HistsceneError(
            f"embedder {name!r} is a {entry.kind} embedder; a {kind} one is needed: {', '.join(known)}"
        )
    options = dict(options or {})
    try:
        return LoadedEmbedder(embedder=_construct(name, options), requested=name, options=options)
    except WeightsUnavailable as err:
        if not (allow_fallback and entry.fallback):
            raise
        log.warning(
            "WARNING: %s; using the classical fallback %r instead (outputs are marked fallback: true)",
            err,
            entry.fallback,
        )
        return LoadedEmbedder(embedder=_construct(entry.fallback, {}), requested=name, fallback=True, reason=str(err))
