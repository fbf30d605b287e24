"""The paper's feature stack at its real architectures (random weights) on a 550x688 input.

Each network is built at full size, its state dict saved, and loaded back by path through the
code a user runs (load_features, load_featup_jbu, load_sam). Shapes are checked; the speed and
memory of each are in benchmarks/bench_feature_stack.py. SAM's automatic masks use 8 points per
side here (64 prompts, one batch; the project's default is 16, SAM's own 32) to keep the test short.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.slow

H, W = 550, 688


@pytest.fixture(scope="module")
def image():
    torch.manual_seed(0)
    y = torch.linspace(0, 1, H)[:, None].expand(H, W)
    x = torch.linspace(0, 1, W)[None].expand(H, W)
    return torch.stack([y, x, (x * y) ** 0.5]).clamp(0, 1) * 0.8 + 0.2 * torch.rand(3, H, W)  # (3, H, W)


@pytest.fixture(scope="module")
def clip_file(tmp_path_factory):
    """open_clip ViT-B-16 with OpenAI's architecture (QuickGELU), random weights, saved as a state dict."""
    import open_clip

    logging.disable(logging.WARNING)
    try:
        model = open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True)
    finally:
        logging.disable(logging.NOTSET)
    path = tmp_path_factory.mktemp("clip") / "open_clip_model.safetensors"
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    return path


def test_maskclip_full_size(image, clip_file):
    from anomsynth.analysis.registry import load_features
    from anomsynth.weights import find_weights

    extractor = load_features("maskclip", weights=clip_file)
    assert sum(p.numel() for p in extractor.model.parameters()) > 86e6  # the ViT-B/16 vision tower
    with torch.inference_mode():
        features = extractor(image[None])
    assert features.shape == (1, 512, 14, 14) and torch.isfinite(features).all()
    item = find_weights({"HOME": "/nonexistent"}, [clip_file]).get("clip")
    assert item.status == "ok", item.detail


def jbu_checkpoint(path):
    """FeatUp's checkpoint layout for MaskCLIP: {"state_dict": {"upsampler.<JBUStack tensor>": ...}}."""
    from anomsynth.analysis.upsample import JBUStack

    torch.manual_seed(0)
    stack = JBUStack(learned=True, feat_dim=512)
    torch.save({"state_dict": {f"upsampler.{k}": v for k, v in stack.state_dict().items()}}, path)
    return path


def test_featup_jbu_full_size(image, tmp_path):
    from anomsynth.analysis.upsample import load_featup_jbu, upsample
    from anomsynth.weights import find_weights

    path = jbu_checkpoint(tmp_path / "maskclip_jbu_stack_cocostuff.ckpt")
    stack = load_featup_jbu(path)
    assert stack.n_stages == 4 and stack.fixup_proj[1].in_channels == 512
    features = torch.randn(1, 512, 14, 14)
    out = upsample(features, image[None], "jbu", upsampler=stack)
    assert out.shape == (1, 512, H, W) and torch.isfinite(out).all()
    item = find_weights({"ANOMSYNTH_WEIGHTS": str(tmp_path), "HOME": "/nonexistent"}).get("featup-maskclip")
    assert item.status == "ok", item.detail


@pytest.mark.parametrize("kind", ["vit_b", "vit_h"])
def test_sam_automatic_masks_full_size(image, kind, tmp_path):
    from anomsynth.analysis.segments import SamSettings, build_sam, load_sam, sam_masks

    torch.manual_seed(0)
    path = tmp_path / f"sam_{kind}.pth"
    torch.save(build_sam(kind).state_dict(), path)
    sam = load_sam(path, kind)
    width = {"vit_b": 768, "vit_h": 1280}[kind]
    assert sam.image_encoder.patch_embed.proj.out_channels == width
    assert sam.image_encoder.img_size == 1024 and len(sam.image_encoder.blocks) == {"vit_b": 12, "vit_h": 32}[kind]
    masks = sam_masks(image, sam, SamSettings(points_per_side=8, pred_iou_thresh=0.0, stability_score_thresh=0.0))
    assert masks.dtype == np.bool_ and masks.ndim == 3 and masks.shape[1:] == (H, W)
    assert len(masks) >= 1  # with the quality filters off, random weights still give masks
