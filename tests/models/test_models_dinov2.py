"""DINOv2 encoder: built from a config (no hub), weights from an HF directory or a .pth (key mapping)."""

import pytest
import torch

from navcmpo.errors import NavcmpoError
from navcmpo.models.encoders import Dinov2Encoder, dinov2_config, load_dinov2_weights

HID, LAYERS = 32, 2


def _small():
    return dinov2_config(hidden=HID, layers=LAYERS, heads=2, image_size=28)


def _original_state(prefix: str = "") -> dict:
    """A random state dict named like facebookresearch/dinov2 (or Depth-Anything-V2 with prefix 'pretrained.')."""
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    sd = {"cls_token": r(1, 1, HID), "pos_embed": r(1, 5, HID), "mask_token": r(1, HID),
          "patch_embed.proj.weight": r(HID, 3, 14, 14), "patch_embed.proj.bias": r(HID),
          "norm.weight": r(HID), "norm.bias": r(HID)}
    for i in range(LAYERS):
        b = f"blocks.{i}."
        sd.update({b + "norm1.weight": r(HID), b + "norm1.bias": r(HID), b + "norm2.weight": r(HID), b + "norm2.bias": r(HID),
                   b + "attn.qkv.weight": r(3 * HID, HID), b + "attn.qkv.bias": r(3 * HID),
                   b + "attn.proj.weight": r(HID, HID), b + "attn.proj.bias": r(HID),
                   b + "ls1.gamma": r(HID), b + "ls2.gamma": r(HID),
                   b + "mlp.fc1.weight": r(4 * HID, HID), b + "mlp.fc1.bias": r(4 * HID),
                   b + "mlp.fc2.weight": r(HID, 4 * HID), b + "mlp.fc2.bias": r(HID)})
    out = {prefix + k: v for k, v in sd.items()}
    if prefix:
        out["depth_head.projects.0.weight"] = r(4, HID)  # Depth-Anything's head: not part of the ViT
    return out


@pytest.mark.parametrize("prefix", ["", "pretrained."])
def test_pth_weights_map_onto_the_hf_model(tmp_path, prefix):
    sd = _original_state(prefix)
    torch.save(sd, tmp_path / "w.pth")
    enc = Dinov2Encoder(16, weights=str(tmp_path / "w.pth"), vit_config=_small())
    own = enc.vit.state_dict()
    qkv = sd[prefix + "blocks.1.attn.qkv.weight"]
    torch.testing.assert_close(own["encoder.layer.1.attention.q_proj.weight"], qkv[:HID])
    torch.testing.assert_close(own["encoder.layer.1.attention.v_proj.weight"], qkv[2 * HID:])
    torch.testing.assert_close(own["encoder.layer.0.layer_scale2.lambda1"], sd[prefix + "blocks.0.ls2.gamma"])
    torch.testing.assert_close(own["embeddings.position_embeddings"], sd[prefix + "pos_embed"])
    assert enc(torch.zeros(2, 3, 28, 28)).shape == (2, 4, 16)


def test_hf_directory_and_frozen(tmp_path):
    from transformers import Dinov2Model

    src = Dinov2Model(_small())
    src.save_pretrained(tmp_path / "hf")
    enc = Dinov2Encoder(16, weights=str(tmp_path / "hf"), frozen=True, vit_config=_small())
    torch.testing.assert_close(enc.vit.state_dict()["layernorm.weight"], src.state_dict()["layernorm.weight"])
    assert not any(p.requires_grad for p in enc.vit.parameters())
    assert all(p.requires_grad for p in enc.proj.parameters())


def test_wrong_weights_are_a_clear_error(tmp_path):
    torch.save({"blocks.0.norm1.weight": torch.zeros(7)}, tmp_path / "bad.pth")
    with pytest.raises(NavcmpoError, match="does not fit a ViT-S/14"):
        load_dinov2_weights(Dinov2Encoder(16, vit_config=_small()).vit, tmp_path / "bad.pth")
    with pytest.raises(NavcmpoError, match="do not exist"):
        load_dinov2_weights(Dinov2Encoder(16, vit_config=_small()).vit, tmp_path / "missing.pth")
