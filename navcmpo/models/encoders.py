"""Image encoders: images -> tokens.

`compact` (CPU presets) turns each image into an (H/8)(W/8) grid of tokens.
Three stems were measured (benchmarks/bench_train.py --encoders --threads 1
--data, default preset: 64x64, history 4, batch 32, d_model 64; one whole
navcmp training step = forward, loss, backward, AdamW; shared 2-core machine;
held-out losses after 150 iterations on a default-preset store of 32
episodes, 3/4 of them for training):

| variant  | tokens | CPU ms/step | held-out OPP | held-out critic |
|----------|--------|-------------|--------------|-----------------|
| cnn      | 320    | 302         | 0.80         | 2.02            |
| cnn_pool | 80     | 284         | 0.82         | 2.00            |
| patch    | 320    | 174         | 0.81         | 1.91            |

The losses do not separate the stems at this budget, so the default is the
cheapest: `patch`, one 8x8 strided projection (a ViT stem), 1.7x faster
than the 3-conv CNN. `model.compact_variant` selects another.

`dinov2` (the `paper` preset) is a DINOv2 ViT-S/14 built from a
`transformers.Dinov2Config` (no hub access). Weights load from a local
Hugging Face directory (`from_pretrained(dir, local_files_only=True)`) or from
a DINOv2 / Depth-Anything-V2 `.pth` state dict (`torch.load(weights_only=True)`,
keys mapped to the HF names by `map_dinov2_keys`).

Shapes: B' images, C channels, H x W pixels, P tokens per image, D model width.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from torch import nn

from navcmpo.errors import NavcmpoError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
COMPACT_VARIANTS = ("cnn", "cnn_pool", "patch")
COMPACT_DEFAULT = "patch"


class CompactEncoder(nn.Module):
    """(B', C, H, W) float -> (B', P, D) tokens.

    cnn: 3 strided convs, P = (H/8)(W/8); cnn_pool: the same pooled to 4x4, P = 16;
    patch: one 8x8 patch projection (ViT-style stem), P = (H/8)(W/8).
    """

    def __init__(self, in_ch: int, width: int, d: int, variant: str = COMPACT_DEFAULT):
        super().__init__()
        if variant not in COMPACT_VARIANTS:
            raise ValueError(f"unknown compact variant {variant!r}; valid: {', '.join(COMPACT_VARIANTS)}")
        self.variant = variant
        if variant == "patch":
            self.body = nn.Conv2d(in_ch, 2 * width, kernel_size=8, stride=8)
        else:
            self.body = nn.Sequential(
                nn.Conv2d(in_ch, width, 5, stride=2, padding=2), nn.GELU(),
                nn.Conv2d(width, 2 * width, 3, stride=2, padding=1), nn.GELU(),
                nn.Conv2d(2 * width, 2 * width, 3, stride=2, padding=1), nn.GELU(),
            )
        self.pool = nn.AdaptiveAvgPool2d(4) if variant == "cnn_pool" else nn.Identity()
        self.proj = nn.Sequential(nn.Linear(2 * width, d), nn.LayerNorm(d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.pool(self.body(x))
        return self.proj(f.flatten(2).transpose(1, 2))


def dinov2_config(hidden: int = 384, layers: int = 12, heads: int = 6, image_size: int = 518):
    """ViT-S/14 as in DINOv2 (518 px positional grid, interpolated to the input size)."""
    from transformers import Dinov2Config

    return Dinov2Config(hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=heads,
                        intermediate_size=4 * hidden, patch_size=14, image_size=image_size, layerscale_value=1.0)


class Dinov2Encoder(nn.Module):
    """(B', 3, H, W) ImageNet-normalised -> (B', (H/14)(W/14), D) patch tokens projected to D."""

    def __init__(self, d: int, weights: str | None = None, frozen: bool = False, vit_config=None):
        super().__init__()
        from transformers import Dinov2Model

        self.vit = Dinov2Model(vit_config or dinov2_config())
        if weights:
            load_dinov2_weights(self.vit, weights)
        self.frozen = frozen
        if frozen:
            self.vit.requires_grad_(False)
        self.proj = nn.Linear(self.vit.config.hidden_size, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.frozen:
            self.vit.eval()  # a frozen backbone keeps inference behaviour (no dropout) in training
            with torch.no_grad():
                h = self.vit(pixel_values=x).last_hidden_state
        else:
            h = self.vit(pixel_values=x).last_hidden_state
        return self.proj(h[:, 1:])


_BLOCK_MAP = {
    "norm1": "norm1", "norm2": "norm2",
    "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2", "ls1.gamma": "layer_scale1.lambda1", "ls2.gamma": "layer_scale2.lambda1",
}
_TOP_MAP = {
    "cls_token": "embeddings.cls_token", "mask_token": "embeddings.mask_token", "pos_embed": "embeddings.position_embeddings",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
    "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias",
}


# attention names of transformers' Dinov2Layer: 5.x uses q/k/v/o_proj, 4.x attention.query/key/value + output.dense
_ATTN_NAMES = {
    "new": ("attention.q_proj", "attention.k_proj", "attention.v_proj", "attention.o_proj"),
    "old": ("attention.attention.query", "attention.attention.key", "attention.attention.value", "attention.output.dense"),
}


def map_dinov2_keys(state: dict[str, torch.Tensor], style: str = "new") -> dict[str, torch.Tensor]:
    """Original DINOv2 / Depth-Anything-V2 names -> transformers `Dinov2Model` names.

    Depth-Anything-V2 keeps the ViT under `pretrained.` next to `depth_head.*`
    (dropped). The fused `attn.qkv` is split into query / key / value; `style`
    picks the attention names of the installed transformers (see _ATTN_NAMES).
    """
    q, k, v, o = _ATTN_NAMES[style]
    block_map = {**_BLOCK_MAP, "attn.proj": o}
    for wrapper in ("model", "state_dict"):
        if wrapper in state and isinstance(state[wrapper], dict):
            state = state[wrapper]
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        key = re.sub(r"^(module\.)?(pretrained\.|backbone\.)?", "", key)
        if key in _TOP_MAP:
            out[_TOP_MAP[key]] = value
            if key == "mask_token" and value.dim() == 3:
                out[_TOP_MAP[key]] = value.reshape(1, -1)
            continue
        m = re.match(r"blocks\.(\d+)\.(.+)$", key)
        if not m:
            continue  # heads of the wrapping model (depth_head, register tokens) are not part of the ViT
        i, rest = m.groups()
        prefix = f"encoder.layer.{i}."
        if rest.startswith("attn.qkv."):
            kind = rest.rsplit(".", 1)[1]
            for name, part in zip((q, k, v), value.chunk(3, dim=0)):
                out[f"{prefix}{name}.{kind}"] = part.clone()
            continue
        base, _, kind = rest.rpartition(".")
        if rest in block_map:
            out[prefix + block_map[rest]] = value
        elif base in block_map:
            out[f"{prefix}{block_map[base]}.{kind}"] = value
    return out


def load_dinov2_weights(vit: nn.Module, weights: str | Path) -> None:
    """Load a local HF directory or a `.pth` into `vit` (a `Dinov2Model`); clear error on mismatch."""
    path = Path(weights)
    if not path.exists():
        raise NavcmpoError(f"DINOv2 weights {path} do not exist; give a local HF directory or a .pth file")
    if path.is_dir():
        from transformers import Dinov2Model

        try:
            state = Dinov2Model.from_pretrained(str(path), local_files_only=True).state_dict()
        except (OSError, ValueError) as exc:
            raise NavcmpoError(f"{path} is not a local Hugging Face DINOv2 directory ({exc})".splitlines()[0]) from exc
    else:
        try:
            raw = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as exc:
            raise NavcmpoError(f"cannot read {path} as a weights-only PyTorch state dict ({exc})".splitlines()[0]) from exc
        own = vit.state_dict()
        state = map_dinov2_keys(raw, "new" if "encoder.layer.0.attention.q_proj.weight" in own else "old")
    own = vit.state_dict()
    missing = sorted(set(own) - set(state) - {"embeddings.mask_token"})
    bad = [k for k in own if k in state and own[k].shape != state[k].shape]
    if missing or bad:
        what = f"missing {missing[:3]}" if missing else f"shape mismatch at {bad[:3]}"
        raise NavcmpoError(f"{path} does not fit a ViT-S/14 ({what}); give DINOv2 ViT-S/14 or Depth-Anything-V2-Small weights")
    vit.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)


def build_image_encoders(mcfg, depth_max: float) -> tuple[nn.Module, nn.Module, "ImagePrep"]:
    """RGB and depth encoders for the config, and the matching preprocessing."""
    if mcfg.encoder == "dinov2":
        rgb = Dinov2Encoder(mcfg.d_model, mcfg.rgb_weights, frozen=mcfg.freeze_rgb)
        depth = Dinov2Encoder(mcfg.d_model, mcfg.depth_weights, frozen=False)
        return rgb, depth, ImagePrep(imagenet=True, depth_channels=3, depth_scale=1.0)
    rgb = CompactEncoder(3, mcfg.encoder_width, mcfg.d_model, mcfg.compact_variant)
    depth = CompactEncoder(1, mcfg.encoder_width, mcfg.d_model, mcfg.compact_variant)
    # freeze_rgb only applies to DINOv2: a compact encoder starts random, freezing it would freeze noise
    return rgb, depth, ImagePrep(imagenet=False, depth_channels=1, depth_scale=1.0 / depth_max)


class ImagePrep(nn.Module):
    """uint8 RGB (..., H, W, 3) -> float (..., 3, H, W); depth (..., H, W) metres -> (..., C, H, W)."""

    def __init__(self, imagenet: bool, depth_channels: int, depth_scale: float, depth_min: float = 0.1, depth_max: float = 5.0):
        super().__init__()
        mean = torch.tensor(IMAGENET_MEAN if imagenet else (0.5, 0.5, 0.5)).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD if imagenet else (0.5, 0.5, 0.5)).view(3, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        self.depth_channels, self.depth_scale = depth_channels, depth_scale
        self.depth_min, self.depth_max = depth_min, depth_max

    def rgb(self, x: torch.Tensor) -> torch.Tensor:
        x = x.movedim(-1, -3).float() / 255.0
        return (x - self.mean) / self.std

    def depth(self, d: torch.Tensor) -> torch.Tensor:
        d = d.float()
        d = torch.where((d < self.depth_min) | (d > self.depth_max), torch.zeros_like(d), d) * self.depth_scale
        return d.unsqueeze(-3).expand(*d.shape[:-2], self.depth_channels, *d.shape[-2:])
