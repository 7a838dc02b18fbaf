"""The frozen image encoder: open_clip's vision tower, every token of every view.

Tokens are taken as LLaMA-Adapter does: the transformer's output for the class token and all
patches, after ln_post and the projection (257 x 768 per view for ViT-L/14). Weights come only
from a user-supplied checkpoint path (``paper``) or stay random for the ``tiny`` config (whose
architecture is an open_clip config JSON in this repository); nothing is fetched from a hub.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn

from tracklmm.errors import InputError
from tracklmm.model.config import PRESET_DIR, ClipConfig

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def build_visual(cfg: ClipConfig) -> nn.Module:
    import open_clip

    if cfg.config_file:
        open_clip.add_model_config(PRESET_DIR / cfg.config_file)
    if cfg.checkpoint and not Path(cfg.checkpoint).is_file():
        raise InputError("CLIP checkpoint not found", file=cfg.checkpoint, field="model.clip.checkpoint")
    device = torch.get_default_device()  # "meta" when counting FLOPs without weights
    # Without a checkpoint (tiny) the frozen encoder is random: seed it so every stage and every
    # process builds the very same one, and the feature cache stays valid.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = _create(open_clip, cfg, device)
    visual = model.visual
    visual.requires_grad_(False)
    return visual.eval()


def _create(open_clip, cfg: ClipConfig, device):
    try:
        model = open_clip.create_model(cfg.model_name, pretrained=cfg.checkpoint or None, load_weights=bool(cfg.checkpoint),
                                       device=device)
    except RuntimeError as err:
        if not cfg.checkpoint:
            raise
        raise InputError(f"cannot load the CLIP checkpoint into {cfg.model_name} ({str(err)[:300]})",
                         file=cfg.checkpoint, field="model.clip.checkpoint") from None
    return model


def encode_tokens(visual: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """(N, 3, H, W) normalised images -> (N, tokens, token_dim)."""
    x = visual._embeds(images)
    x = visual.transformer(x)
    x = visual.ln_post(x)
    return x @ visual.proj if visual.proj is not None else x


def preprocess(path: str | Path, size: int) -> torch.Tensor:
    """CLIP's preprocessing: bicubic resize of the short side, centre crop, mean / std."""
    try:
        with Image.open(path) as image:
            image = image.convert("RGB")
            scale = size / min(image.size)
            resized = image.resize((max(size, round(image.width * scale)), max(size, round(image.height * scale))),
                                   Image.BICUBIC)
    except (OSError, ValueError) as err:
        raise InputError(f"not a readable image ({err})", file=path) from None
    left, top = (resized.width - size) // 2, (resized.height - size) // 2
    array = np.asarray(resized.crop((left, top, left + size, top + size)), dtype=np.float32) / 255.0
    tensor = torch.from_numpy(array).permute(2, 0, 1)
    return (tensor - torch.tensor(CLIP_MEAN)[:, None, None]) / torch.tensor(CLIP_STD)[:, None, None]


def cache_key(path: str | Path, cfg: ClipConfig) -> str:
    """Features depend on the image bytes and the encoder: hash both."""
    digest = hashlib.sha256()
    digest.update(Path(path).read_bytes())
    digest.update(repr((cfg.model_name, cfg.config_file, cfg.checkpoint, cfg.image_size)).encode())
    return digest.hexdigest()


class FeatureCache:
    """Per-image CLIP tokens in one safetensors file per image, keyed by image hash + encoder config."""

    def __init__(self, root: str | Path, visual: nn.Module, cfg: ClipConfig):
        self.root, self.visual, self.cfg = Path(root), visual, cfg
        self.root.mkdir(parents=True, exist_ok=True)
        self.hits = self.misses = 0

    def tokens(self, paths: list[str | Path], batch_size: int = 64) -> torch.Tensor:
        """Tokens of each image, computing (in batches) and caching the ones not seen yet."""
        if len(paths) > batch_size:
            return torch.cat([self.tokens(paths[i:i + batch_size], batch_size) for i in range(0, len(paths), batch_size)])
        return self._tokens(paths)

    def _tokens(self, paths: list[str | Path]) -> torch.Tensor:
        from safetensors.torch import load_file, save_file

        out: list[torch.Tensor | None] = []
        todo = []
        for n, path in enumerate(paths):
            file = self.root / f"{cache_key(path, self.cfg)}.safetensors"
            if file.is_file():
                out.append(load_file(file)["tokens"])
                self.hits += 1
            else:
                out.append(None)
                todo.append((n, path, file))
        if todo:
            if self.visual is None:
                raise InputError(f"{len(todo)} image(s) missing from the CLIP feature cache", file=self.root)
            batch = torch.stack([preprocess(path, self.cfg.image_size) for _, path, _ in todo])
            with torch.no_grad():
                tokens = encode_tokens(self.visual, batch)
            for (n, _, file), value in zip(todo, tokens):
                tmp = file.with_suffix(".tmp")
                save_file({"tokens": value.contiguous()}, str(tmp))
                tmp.replace(file)
                out[n] = value
            self.misses += len(todo)
        return torch.stack(out)
