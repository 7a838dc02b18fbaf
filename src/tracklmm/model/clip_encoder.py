"""The frozen image encoder: open_clip's vision tower, every token of every view.

Tokens are taken as LLaMA-Adapter does: the transformer's output for the class token and all
patches, after ln_post and the projection (257 x 768 per view for ViT-L/14). Weights come only
from a user-supplied checkpoint path (``paper``) or stay random for the ``tiny`` config (whose
architecture is an open_clip config JSON in this repository); nothing is fetched from a hub.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn

from tracklmm.errors import InputError
from tracklmm.images import open_image
from tracklmm.model.config import PRESET_DIR, ClipConfig
from tracklmm.model.sources import clip_tensors, open_clip_sidecar, relocated
from tracklmm.model.tensorfiles import load_safetensors, misfit

# What a CLIP that does not fit its weights is fixed by.
ARCHITECTURE_SETTINGS = (
    "name the architecture the weights were trained with in training.model_overrides: clip.model_name (an "
    "open_clip model), clip.config_file (a bare open_clip model config JSON under src/tracklmm/model/presets, not "
    "the open_clip_config.json sidecar) and clip.token_dim (its output width)"
)
# Part of every cache key: how an image becomes tokens (the whole frame squashed, open_clip's forward).
TOKEN_RECIPE = "open_clip.image_transform(squash)+output_tokens"


def build_visual(cfg: ClipConfig) -> nn.Module:
    """open_clip's vision tower for ``cfg``, frozen, with its weights: the checkpoint it names
    (every visual tensor from the file, every file tensor used or ignored by rule, the activation
    checked), or random by declaration (``random_init``: the tiny preset). On the meta device
    (counting parameters and FLOPs) the architecture alone."""
    # open_clip (timm, torchvision: ~2.6 s) only where a CLIP tower is built
    import open_clip

    if cfg.config_file:
        open_clip.add_model_config(PRESET_DIR / cfg.config_file)
    device = torch.get_default_device()  # "meta" when counting FLOPs without weights
    # Without a checkpoint (tiny) the frozen encoder is random: seed it so every stage and every
    # process builds the very same one, and the feature cache stays valid.
    with torch.random.fork_rng(devices=[]), _quiet("open_clip", when=bool(cfg.checkpoint)):
        torch.manual_seed(0)
        model = open_clip.create_model(cfg.model_name, device=device)
    visual = model.visual
    if visual.attn_pool is not None or visual.pool_type != "tok" or visual.final_ln_after_pool:
        raise InputError(
            f"{cfg.model_name}: LLaMA-Adapter reads the class token and every patch after ln_post; this "
            "tower pools otherwise (attentional pool, pool_type != 'tok' or ln after pool)",
            field="model.clip.model_name",
        )
    visual.output_tokens = True  # forward returns the projected class token and the patch tokens
    if device.type != "meta":
        if cfg.checkpoint:
            load_clip_weights(visual, cfg)
        elif not cfg.random_init:
            raise InputError(
                f"no CLIP weights for {cfg.model_name}: a random image encoder would be built. Give the "
                "weights (training.base.clip_checkpoint, or a LLaMA-Adapter checkpoint with clip.* "
                "tensors) or declare random_init in the preset",
                field="model.clip.checkpoint",
            )
    visual.requires_grad_(False)
    return visual.eval()


@contextlib.contextmanager
def _quiet(logger: str, *, when: bool):
    """A library's logger at ERROR meanwhile: open_clip says "No pretrained weights loaded ...
    initialized randomly" when it builds a tower whose weights we load right after (``when``)."""
    log = logging.getLogger(logger)
    level = log.level
    if when:
        log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def tokens_per_image(cfg: ClipConfig) -> int:
    """The class token and every patch: what encode_tokens returns per view."""
    # open_clip (timm, torchvision: ~2.6 s) only where a CLIP tower is built
    import open_clip

    if cfg.config_file:
        open_clip.add_model_config(PRESET_DIR / cfg.config_file)
    vision = open_clip.get_model_config(cfg.model_name)["vision_cfg"]
    return (cfg.image_size // vision["patch_size"]) ** 2 + 1


def quick_gelu(cfg: ClipConfig) -> bool:
    # open_clip (timm, torchvision: ~2.6 s) only where a CLIP tower is built
    import open_clip

    return bool((open_clip.get_model_config(cfg.model_name) or {}).get("quick_gelu", False))


def load_clip_weights(visual: nn.Module, cfg: ClipConfig) -> None:
    """Fill ``visual`` from ``cfg.checkpoint``, strictly: same tensors, same shapes, same activation."""
    # open_clip (timm, torchvision: ~2.6 s) only where a CLIP tower is built
    import open_clip

    checkpoint = relocated(cfg.checkpoint)
    where = {"file": checkpoint, "field": "model.clip.checkpoint"}
    if cfg.checkpoint_format == "llama_adapter" and not quick_gelu(cfg):
        raise InputError(
            f"the LLaMA-Adapter checkpoint's CLIP is OpenAI's ViT-L/14, trained with QuickGELU; "
            f"{cfg.model_name} uses GELU: set model.clip.model_name to its -quickgelu variant "
            "(ViT-L-14-quickgelu)",
            **where,
        )
    sidecar = open_clip_sidecar(checkpoint) if cfg.checkpoint_format == "open_clip" else None
    if sidecar is not None:
        ours = open_clip.get_model_config(cfg.model_name) or {}
        for key in ("embed_dim", "quick_gelu"):
            theirs, mine = sidecar.get(key), ours.get(key)
            if key == "quick_gelu":
                theirs, mine = bool(theirs), bool(mine)
            if theirs != mine:
                raise InputError(
                    f"open_clip_config.json beside the weights says {key}={sidecar.get(key)!r}, "
                    f"{cfg.model_name} has {ours.get(key)!r}: the architecture must be the weights' "
                    f"({ARCHITECTURE_SETTINGS})",
                    **where,
                )
        for key, value in (sidecar.get("vision_cfg") or {}).items():
            if (
                key in ("image_size", "layers", "width", "patch_size")
                and (ours.get("vision_cfg") or {}).get(key) != value
            ):
                raise InputError(
                    f"open_clip_config.json beside the weights says vision_cfg.{key}={value!r}, "
                    f"{cfg.model_name} has {(ours.get('vision_cfg') or {}).get(key)!r} ({ARCHITECTURE_SETTINGS})",
                    **where,
                )
    state = visual.state_dict()
    mapped = clip_tensors(
        checkpoint,
        "clip." if cfg.checkpoint_format == "llama_adapter" else "",
        {name: tuple(t.shape) for name, t in state.items()},
    )
    mapped.refuse_unknown()
    given = {name.removeprefix("visual."): mapped.shapes[name] for name in mapped.tensors}
    if problem := misfit({name: tuple(t.shape) for name, t in state.items()}, given):
        raise InputError(f"the CLIP weights do not fit {cfg.model_name} ({problem}): {ARCHITECTURE_SETTINGS}", **where)
    with torch.no_grad():
        for name, tensor in state.items():
            tensor.copy_(mapped.tensors[f"visual.{name}"]())


def encode_tokens(visual: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """(N, 3, H, W) transformed images -> (N, 1 + patches, token_dim): open_clip's forward (with
    ``output_tokens``) gives the projected class token and the patches after ln_post; the patches
    get the same projection here."""
    pooled, patches = visual(images)
    if visual.proj is not None:
        patches = patches @ visual.proj
    return torch.cat([pooled[:, None], patches], 1)


def image_transform(cfg: ClipConfig):
    """The whole frame, resized to the square input (bicubic, aspect ratio not kept), OpenAI mean /
    std: DriveLM's baseline (its training and demo transform ``Resize((224, 224))``) and the paper.
    open_clip's default would resize the short side and centre-crop, dropping 44 % of a 1600 x 900
    camera (x outside ~345-1248), where a quarter of DriveLM's key objects lie."""
    # open_clip (timm, torchvision: ~2.6 s) only where a CLIP tower is built
    import open_clip

    return open_clip.image_transform(cfg.image_size, is_train=False, resize_mode="squash")


def load_image(path: str | Path, transform) -> torch.Tensor:
    """One image file through ``transform``; an unreadable file is an input error naming it."""
    with open_image(path) as image:
        return transform(image.convert("RGB"))


def cache_key(path: str | Path, cfg: ClipConfig) -> str:
    """Features depend on the image bytes and the encoder: hash both."""
    digest = hashlib.sha256()
    digest.update(Path(path).read_bytes())
    digest.update(
        repr(
            (TOKEN_RECIPE, cfg.model_name, cfg.config_file, cfg.checkpoint, cfg.checkpoint_sha256, cfg.image_size)
        ).encode()
    )
    return digest.hexdigest()


DAMAGED_ENTRY = "; a damaged CLIP feature cache entry: delete it and the next run computes it again"


def read_cache_entry(file: Path) -> torch.Tensor:
    """One image's cached tokens; a damaged entry (cut short, foreign, not finite) names its file."""
    entry = load_safetensors(file, field="training.feature_cache", hint=DAMAGED_ENTRY)
    tokens = entry.get("tokens")
    if not isinstance(tokens, torch.Tensor) or tokens.ndim != 2 or not torch.isfinite(tokens).all():
        raise InputError("no finite 2-D 'tokens' tensor" + DAMAGED_ENTRY, file=file, field="training.feature_cache")
    return tokens


class CachedFeatures(Mapping):
    """Cached CLIP tokens by key, read from disk on each access (safetensors, memory-mapped): a
    worker holds the tokens of the batch it is building, whatever the size of the data set."""

    def __init__(self, files: dict[str, Path]):
        self.files = files

    def __getitem__(self, key: str) -> torch.Tensor:
        return read_cache_entry(self.files[key])

    def __iter__(self):
        return iter(self.files)

    def __len__(self) -> int:
        return len(self.files)


class FeatureCache:
    """Per-image CLIP tokens in one safetensors file per image, keyed by image hash + encoder
    config. The encoder is built only when an image is missing, on ``device``."""

    def __init__(
        self, root: str | Path, cfg: ClipConfig, visual: nn.Module | None = None, *, device: str | torch.device = "cpu"
    ):
        self.root, self.cfg, self.visual, self.device = Path(root), cfg, visual, torch.device(device)
        self.root.mkdir(parents=True, exist_ok=True)
        self.hits = self.misses = 0
        self._keys: dict[Path, str] = {}

    def file(self, path: str | Path) -> Path:
        path = Path(path)
        if path not in self._keys:
            self._keys[path] = cache_key(path, self.cfg)
        return self.root / f"{self._keys[path]}.safetensors"

    def fill(self, paths: list[str | Path], *, rank: int = 0, world: int = 1, batch_size: int = 64) -> int:
        """Compute the tokens of the images the cache lacks (this worker's share: every
        ``world``-th image from ``rank``); returns how many were computed."""

        share = [Path(p) for i, p in enumerate(paths) if i % world == rank]
        todo = [p for p in share if not self.file(p).is_file()]
        self.hits += len(share) - len(todo)
        if not todo:
            return 0
        if self.visual is None:
            self.visual = build_visual(self.cfg)
        self.visual.to(self.device)
        dtype = next(self.visual.parameters()).dtype
        transform = image_transform(self.cfg)
        for start in range(0, len(todo), batch_size):
            chunk = todo[start : start + batch_size]
            batch = torch.stack([load_image(path, transform) for path in chunk]).to(self.device, dtype)
            with torch.no_grad():
                tokens = encode_tokens(self.visual, batch).float().cpu()
            for path, value in zip(chunk, tokens):
                file = self.file(path)
                tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp")
                save_file({"tokens": value.contiguous()}, str(tmp))
                tmp.replace(file)
        self.misses += len(todo)
        return len(todo)

    def features(self, paths: dict[str, str | Path]) -> CachedFeatures:
        """{key: image path} -> the lazy mapping over their cached tokens (all must be cached)."""
        files = {key: self.file(path) for key, path in paths.items()}
        missing = [key for key, file in files.items() if not file.is_file()]
        if missing:
            raise InputError(
                f"{len(missing)} image(s) missing from the CLIP feature cache (e.g. {missing[0]})", file=self.root
            )
        return CachedFeatures(files)

    def tokens(self, paths: list[str | Path]) -> torch.Tensor:
        """Tokens of each image, computing and caching the ones not seen yet."""
        self.fill(paths)
        features = self.features({str(p): p for p in paths})
        return torch.stack([features[str(p)] for p in paths])
