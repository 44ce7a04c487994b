"""DINOv2 ViT-S/14 patch tokens through timm (the localiser's frozen backbone, METHOD.md).

Short side -> 256 px (bicubic), centre crop 224 px, ImageNet normalisation; the output is the last layer's
normalised patch tokens without the CLS (or register) tokens: (B, 16, 16, 384) float32.

Weights come from, in order: an explicit checkpoint path (argument, else ``$HISTSCENE_DINOV2_CHECKPOINT``;
timm or original facebookresearch layout, .pth or .safetensors), else the published
``dinov2_vits14_pretrain.pth`` in ``$HISTSCENE_BACKBONE_WEIGHTS`` or torch's hub cache (where
``histscene weights dinov2`` puts it; its SHA-256 is checked on every load), else timm's Hugging Face hub cache /
download. timm is used rather than torch.hub because torch.hub needs the network for the model code itself.
"""

from __future__ import annotations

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
    load_state_dict_file,
    resize_short_center_crop,
)

DINOV2_CHECKPOINT_ENV = "HISTSCENE_DINOV2_CHECKPOINT"
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # DINOv2's evaluation transform
IMAGENET_STD = (0.229, 0.224, 0.225)


def describe_vit_state_dict(sd: dict) -> str:
    """The ViT a state dict holds, in words (width, depth, patch size), for error messages."""
    sd = sd.get("model", sd)
    conv = sd.get("patch_embed.proj.weight")
    if conv is None:
        return "not a ViT state dict (no patch_embed.proj.weight)"
    depth = {int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k))}
    return f"embed dim {conv.shape[0]}, depth {len(depth)}, patch {conv.shape[-1]} px"


class Dinov2PatchEncoder:
    """timm ``vit_small_patch14_dinov2`` -> last-layer normalised patch tokens, (B, 16, 16, 384)."""

    name = "dinov2"
    kind = "patch"

    def __init__(
        self,
        *,
        model_name: str = "vit_small_patch14_dinov2",  # DINOv2 ViT-S/14 (METHOD.md: ray-query matching)
        hub_tag: str = "lvd142m",  # timm's tag for the released DINOv2 weights
        checkpoint: str | None = None,  # local weights file; else $HISTSCENE_DINOV2_CHECKPOINT; else the hub
        resize: int = 256,  # short side, px (DINOv2 evaluation transform)
        crop: int = 224,  # centre crop, px: 16 x 16 patches of 14 px
        batch_size: int = 8,  # images per forward pass
        offline: bool | None = None,  # only the local hub cache; None: $HISTSCENE_OFFLINE
        cache_dir: str | None = None,  # hub cache folder; None: the library's default
        random_init: bool = False,  # benchmarks only: the real architecture without weights
        verify_sha256: bool = True,  # the published .pth found in a weights folder must have its published SHA-256
    ) -> None:
        import timm
        import torch

        self.model_name, self.resize, self.crop, self.batch_size = model_name, resize, crop, batch_size
        torch.manual_seed(0)  # random_init is then deterministic
        model = timm.create_model(model_name, pretrained=False, img_size=crop, num_classes=0)
        checkpoint = checkpoint or os.environ.get(DINOV2_CHECKPOINT_ENV) or None
        if random_init:
            self.weights = "random-init"
        else:
            offline = env_flag(OFFLINE_ENV) if offline is None else offline
            # the published file is ViT-S/14's; another model_name reads only its own checkpoint or hub files
            vits = model_name == "vit_small_patch14_dinov2"
            published = None if checkpoint or not vits else self._published_file(verify_sha256)
            if checkpoint:
                path = Path(checkpoint)
            elif published is not None:
                path = published.path
            else:
                path = self._hub_weights(model_name, hub_tag, offline, cache_dir)
            if not path.is_file():
                raise FileNotFoundError(
                    f"DINOv2 checkpoint {path} does not exist (from config or ${DINOV2_CHECKPOINT_ENV})"
                )
            self._load(model, path)
            if checkpoint:
                self.weights = f"file {file_identity(path)}"
            elif published is not None:
                self.weights = f"{path.name} sha256 {published.sha256} ({published.source})"
            else:
                self.weights = f"{hub_tag} ({file_identity(path)})"
        self.model = model.eval()
        patch = model.patch_embed.patch_size[0]
        if crop % patch:
            raise HistsceneError(f"crop {crop} px is not a multiple of the patch size {patch} px")
        self.grid = crop // patch
        self.dim = int(model.embed_dim)

    @staticmethod
    def _published_file(verify_sha256: bool):
        """The published facebookresearch file in a weights folder, checked (ResolvedWeights), or None."""
        from histscene.features.weights import resolve_weights

        try:
            return resolve_weights("dinov2", require_published=verify_sha256)
        except WeightsUnavailable:
            return None

    @staticmethod
    def _hub_weights(model_name: str, hub_tag: str, offline: bool, cache_dir: str | None) -> Path:
        from huggingface_hub import hf_hub_download

        repo = f"timm/{model_name}.{hub_tag}"
        hint = (
            f"run `histscene weights dinov2` once, or set ${DINOV2_CHECKPOINT_ENV} or the config's checkpoint to a "
            "local file"
        )
        try:  # the local hub cache first: no network needed
            return Path(hf_hub_download(repo, "model.safetensors", cache_dir=cache_dir, local_files_only=True))
        except Exception:  # not cached
            pass
        if offline:
            raise WeightsUnavailable(f"DINOv2 weights {repo} are not cached (offline); {hint}")
        if not host_reachable("huggingface.co"):
            raise WeightsUnavailable(f"DINOv2 weights {repo} are not cached and huggingface.co is unreachable; {hint}")
        try:
            return Path(hf_hub_download(repo, "model.safetensors", cache_dir=cache_dir))
        except Exception as err:  # any hub error
            raise WeightsUnavailable(f"DINOv2 weights {repo}: download failed ({err}); {hint}") from err

    def _load(self, model, path: Path) -> None:
        from timm.models.vision_transformer import checkpoint_filter_fn

        sd = load_state_dict_file(path)
        found = describe_vit_state_dict(sd)
        try:
            model.load_state_dict(checkpoint_filter_fn(sd, model), strict=True)
        except (RuntimeError, KeyError, ValueError) as err:
            first = str(err).strip().splitlines()[0][:300]
            raise CheckpointMismatch(
                f"{path}: checkpoint ({found}) does not fit timm {self.model_name} "
                f"({describe_vit_state_dict(model.state_dict())}): {first}"
            ) from err

    def describe(self) -> dict:
        return {
            "embedder": self.name,
            "model": f"timm {self.model_name}",
            "weights": self.weights,
            "preprocess": f"short side {self.resize} px bicubic, centre crop {self.crop} px, ImageNet mean/std",
            "output": f"last-layer normalised patch tokens, no CLS, {self.grid}x{self.grid}x{self.dim}",
        }

    def encode(self, images: list[np.ndarray]) -> np.ndarray:
        """RGB uint8 images (H, W, 3) -> (B, 16, 16, 384) float32 patch tokens (row-major grid)."""
        import torch

        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        out = []
        with torch.no_grad():
            for i in range(0, len(images), self.batch_size):
                crops = np.stack(
                    [
                        resize_short_center_crop(im, short=self.resize, crop=self.crop)
                        for im in images[i : i + self.batch_size]
                    ]
                )
                x = (torch.from_numpy(crops).permute(0, 3, 1, 2).float() / 255.0 - mean) / std
                tokens = self.model.forward_features(x)[:, self.model.num_prefix_tokens :]
                out.append(tokens.reshape(len(crops), self.grid, self.grid, self.dim).numpy())
        if not out:
            return np.zeros((0, self.grid, self.grid, self.dim), np.float32)
        return np.concatenate(out).astype(np.float32)
