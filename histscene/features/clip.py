"""CLIP global image embeddings through open_clip (paper Sec. 3.2: target selection).

Weights come from, in order: an explicit checkpoint path (argument, else ``$HISTSCENE_CLIP_CHECKPOINT``),
else open_clip's normal hub cache / download for ``(model_name, pretrained)``. When neither is available the
constructor raises WeightsUnavailable and the registry falls back (histscene.features.load_embedder).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from histscene.errors import HistsceneError
from histscene.features.base import (
    OFFLINE_ENV,
    CheckpointMismatch,
    WeightsUnavailable,
    env_flag,
    file_identity,
    host_reachable,
    l2_normalise,
    load_state_dict_file,
)

log = logging.getLogger(__name__)

CLIP_CHECKPOINT_ENV = "HISTSCENE_CLIP_CHECKPOINT"


def describe_clip_state_dict(sd: dict) -> str:
    """The vision tower a CLIP state dict holds, in words (width, layers, patch size), for error messages."""
    conv = sd.get("visual.conv1.weight")
    if conv is None:
        conv = sd.get("visual.trunk.patch_embed.proj.weight")
    if conv is None:
        return "not an open_clip CLIP state dict (no visual.conv1.weight)"
    layers = {int(m.group(1)) for k in sd if (m := re.match(r"visual\.transformer\.resblocks\.(\d+)\.", k))}
    return f"vision width {conv.shape[0]}, {len(layers)} layers, patch {conv.shape[-1]} px"


def _describe_model(model) -> str:
    return describe_clip_state_dict({k: v for k, v in model.state_dict().items() if k.startswith("visual.")})


class ClipEmbedder:
    """open_clip image tower -> L2-normalised embedding, (B, D) float32."""

    name = "clip"
    kind = "global"

    def __init__(
        self,
        *,
        model_name: str = "ViT-B-32",  # a ViT-B/32-class CLIP, as the paper's Sec. 3.2 filter
        pretrained: str = "openai",  # Radford et al. 2021, the CLIP the paper cites
        checkpoint: str | None = None,  # local weights file; else $HISTSCENE_CLIP_CHECKPOINT; else the hub
        batch_size: int = 16,  # images per forward pass (CPU memory stays < 2 GiB for ViT-B/32)
        offline: bool | None = None,  # only the local hub cache; None: $HISTSCENE_OFFLINE
        cache_dir: str | None = None,  # hub cache folder; None: the library's default
        random_init: bool = False,  # benchmarks only: the real architecture without weights
    ) -> None:
        import open_clip
        import torch
        from open_clip import pretrained as oc_pretrained

        if model_name not in open_clip.list_models():
            raise HistsceneError(f"unknown open_clip model {model_name!r} (see open_clip.list_models())")
        self.model_name, self.batch_size = model_name, batch_size
        checkpoint = checkpoint or os.environ.get(CLIP_CHECKPOINT_ENV) or None
        offline = env_flag(OFFLINE_ENV) if offline is None else offline
        # the tag fixes the activation (OpenAI's QuickGELU) and the normalisation of its weights; a local
        # checkpoint is read as weights of (model_name, pretrained) when that tag is known
        tag_cfg = oc_pretrained.get_pretrained_cfg(model_name, pretrained) or {}
        path = None
        if not random_init:
            path = (
                Path(checkpoint)
                if checkpoint
                else self._hub_weights(model_name, pretrained, tag_cfg, offline, cache_dir)
            )
            if not path.is_file():
                raise FileNotFoundError(
                    f"CLIP checkpoint {path} does not exist (from config or ${CLIP_CHECKPOINT_ENV})"
                )
        torch.manual_seed(0)  # random_init is then deterministic
        model, _, self._preprocess = open_clip.create_model_and_transforms(
            model_name,
            pretrained=None,
            force_quick_gelu=bool(tag_cfg.get("quick_gelu", False)),
            image_mean=tag_cfg.get("mean"),
            image_std=tag_cfg.get("std"),
            image_interpolation=tag_cfg.get("interpolation"),
            image_resize_mode=tag_cfg.get("resize_mode"),
        )
        if path is None:
            self.weights = "random-init"
        else:
            self._load(model, path)
            self.weights = f"file {file_identity(path)}" if checkpoint else f"{pretrained} ({file_identity(path)})"
        self.pretrained = pretrained
        self.model = model.eval()
        with torch.no_grad():
            probe = self._preprocess(_blank_pil()).unsqueeze(0)
            self.dim = int(self.model.encode_image(probe).shape[-1])

    @staticmethod
    def _hub_weights(model_name: str, pretrained: str, cfg: dict, offline: bool, cache_dir: str | None) -> Path:
        import open_clip
        from open_clip import pretrained as oc_pretrained

        if not cfg:
            raise HistsceneError(
                f"open_clip has no pretrained tag {pretrained!r} for {model_name!r}; known: "
                f"{', '.join(open_clip.list_pretrained_tags_by_model(model_name)) or 'none'}"
            )
        from urllib.parse import urlparse

        target = None
        if cfg.get("hf_hub"):  # the local hub cache first: no network needed
            from huggingface_hub import hf_hub_download

            for filename in ("open_clip_model.safetensors", "open_clip_pytorch_model.bin"):
                try:
                    target = hf_hub_download(cfg["hf_hub"].rstrip("/"), filename, cache_dir=cache_dir,
                                             local_files_only=True)  # fmt: skip
                    break
                except Exception:  # not cached under that name
                    continue
        if target is None:
            host = "huggingface.co" if cfg.get("hf_hub") else urlparse(cfg.get("url", "")).hostname or ""
            hint = f"set ${CLIP_CHECKPOINT_ENV} or the config's checkpoint to a local file"
            if offline:
                raise WeightsUnavailable(f"CLIP weights {model_name}/{pretrained} are not cached (offline); {hint}")
            if not host_reachable(host):
                raise WeightsUnavailable(
                    f"CLIP weights {model_name}/{pretrained} are not cached and {host} is unreachable; {hint}"
                )
            try:
                target = oc_pretrained.download_pretrained(cfg, cache_dir=cache_dir)
            except Exception as err:  # any hub or URL error
                raise WeightsUnavailable(
                    f"CLIP weights {model_name}/{pretrained}: download failed ({err}); {hint}"
                ) from err
        if not target:
            raise WeightsUnavailable(f"CLIP weights {model_name}/{pretrained}: no download location known")
        return Path(target)

    def _load(self, model, path: Path) -> None:
        from open_clip import load_checkpoint

        try:
            load_checkpoint(model, str(path), strict=True)
        except (RuntimeError, KeyError, ValueError) as err:
            try:
                found = describe_clip_state_dict(load_state_dict_file(path))
            except CheckpointMismatch as inner:
                raise inner from err
            first = str(err).strip().splitlines()[0][:300]
            raise CheckpointMismatch(
                f"{path}: checkpoint ({found}) does not fit open_clip {self.model_name} "
                f"({_describe_model(model)}): {first}"
            ) from err

    def describe(self) -> dict:
        return {
            "embedder": self.name,
            "model": f"open_clip {self.model_name}",
            "weights": self.weights,
            "preprocess": repr(self._preprocess),
            "output": "image embedding, L2-normalised",
        }

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """RGB uint8 images (H, W, 3) -> (B, D) float32, unit norm."""
        import torch
        from PIL import Image

        out = []
        with torch.no_grad():
            for i in range(0, len(images), self.batch_size):
                batch = torch.stack([self._preprocess(Image.fromarray(im)) for im in images[i : i + self.batch_size]])
                out.append(self.model.encode_image(batch).float().numpy())
        return l2_normalise(np.concatenate(out) if out else np.zeros((0, self.dim), np.float32))


def _blank_pil():
    from PIL import Image

    return Image.new("RGB", (64, 64))
