"""Networks with random weights saved to files and loaded by path: MaskCLIP (open_clip ViT-B-16)
and a tiny SAM. No network access (HF_HUB_OFFLINE=1)."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"

from functools import partial

import pytest
import torch
import torch.nn.functional as F

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.analysis.clip_features import CLIP_MEAN, CLIP_STD, ClipFeatures
from anomsynth.analysis.registry import load_features
from anomsynth.analysis.segments import SamArch, SamSettings, load_sam, sam_masks
from anomsynth.errors import AnomsynthError


@pytest.fixture(scope="module")
def clip_model_file(tmp_path_factory):
    open_clip = pytest.importorskip("open_clip")
    torch.manual_seed(0)
    # OpenAI's ViT-B-16 uses QuickGELU; the loader builds it that way, so the reference does too
    model = open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True).eval()
    path = tmp_path_factory.mktemp("clip") / "vit_b16_random.pt"
    torch.save(model.state_dict(), path)
    return model, path


def maskclip_reference(visual, images):
    """MaskCLIP written out step by step from the open_clip modules."""
    x = F.interpolate(images, size=(224, 224), mode="bilinear", antialias=True, align_corners=False)
    x = (x - torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)) / torch.tensor(CLIP_STD).view(1, 3, 1, 1)
    x = visual.conv1(x).flatten(2).transpose(1, 2)  # (B, 196, 768)
    x = torch.cat([visual.class_embedding.view(1, 1, -1).expand(len(x), 1, -1), x], dim=1)
    x = visual.ln_pre(x + visual.positional_embedding)
    for block in visual.transformer.resblocks[:-1]:
        x = block(x)
    last = visual.transformer.resblocks[-1]
    _, _, v = F.linear(last.ln_1(x), last.attn.in_proj_weight, last.attn.in_proj_bias).chunk(3, dim=-1)
    x = last.attn.out_proj(v)[:, 1:]
    x = visual.ln_post(x) @ visual.proj  # (B, 196, 512)
    return x.transpose(1, 2).reshape(len(x), 512, 14, 14)


@pytest.mark.slow
def test_maskclip_by_path_matches_step_by_step_reference(clip_model_file):
    model, path = clip_model_file
    extractor = load_features("maskclip", weights=path)
    assert extractor.stride == 16 and extractor.name == "maskclip"
    images = torch.rand(1, 3, 90, 120, generator=torch.Generator().manual_seed(1))
    feats = extractor(images)
    assert feats.shape == (1, 512, 14, 14)
    with torch.no_grad():
        ref = maskclip_reference(model.visual, images)
        full = model.visual.ln_post(model.visual.transformer(model.visual._embeds(
            extractor.prepare(images, CLIP_MEAN, CLIP_STD)))[:, 1:]) @ model.visual.proj
    assert torch.allclose(feats, ref, atol=1e-4, rtol=1e-4)
    # it is not the plain last layer (attention + MLP), which the "clip" entry gives
    full = full.transpose(1, 2).reshape(1, 512, 14, 14)
    assert (feats - full).abs().max() > 1e-2
    plain = ClipFeatures(extractor.model, maskclip=False)(images)  # what load_features("clip") builds
    assert torch.allclose(plain, full, atol=1e-4, rtol=1e-4)
    # another input size: positional embedding interpolated, grid follows
    wide = ClipFeatures(extractor.model, maskclip=True, input_size=(224, 320))(images)
    assert wide.shape == (1, 512, 14, 20)


def test_missing_weights_offline_error_names_the_path(tmp_path):
    missing = tmp_path / "no_such_clip.safetensors"
    with pytest.raises(AnomsynthError) as info:
        load_features("maskclip", weights=missing)
    message = str(info.value)
    assert str(missing) in message and "\n" not in message
    assert "rgb" in message and "ssim" in message and "unet" in message


def test_missing_cache_offline_error_names_the_cache_location(tmp_path, monkeypatch):
    from huggingface_hub import try_to_load_from_cache

    for name in ("open_clip_model.safetensors", "open_clip_pytorch_model.bin"):
        if isinstance(try_to_load_from_cache("timm/vit_base_patch16_clip_224.openai", name), str):
            pytest.skip("CLIP weights are cached on this machine")
    monkeypatch.setenv("HOME", str(tmp_path))  # open_clip's ~/.cache/clip -> an empty folder
    with pytest.raises(AnomsynthError) as info:
        load_features("maskclip")
    message = str(info.value)
    assert "HF_HUB_OFFLINE" in message and "vit_base_patch16_clip_224.openai" in message
    assert str(tmp_path) in message and "--weights" in message


TINY = SamArch(embed_dim=64, depth=2, num_heads=2, global_attn_indexes=(1,), img_size=256, window_size=4)


def _tiny_sam_from_modeling_classes():
    """Built independently of the library, from segment-anything's modeling classes."""
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    return Sam(
        image_encoder=ImageEncoderViT(img_size=256, patch_size=16, embed_dim=64, depth=2, num_heads=2,
                                      mlp_ratio=4, out_chans=256, qkv_bias=True,
                                      norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), use_rel_pos=True,
                                      window_size=4, global_attn_indexes=(1,)),
        prompt_encoder=PromptEncoder(embed_dim=256, image_embedding_size=(16, 16),
                                     input_image_size=(256, 256), mask_in_chans=16),
        mask_decoder=MaskDecoder(num_multimask_outputs=3,
                                 transformer=TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8),
                                 transformer_dim=256, iou_head_depth=3, iou_head_hidden_dim=256),
        pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375],
    ).eval()


@pytest.fixture(scope="module")
def tiny_sam_file(tmp_path_factory):
    pytest.importorskip("segment_anything")
    torch.manual_seed(0)
    sam = _tiny_sam_from_modeling_classes()
    path = tmp_path_factory.mktemp("sam") / "sam_tiny.pth"
    torch.save(sam.state_dict(), path)
    return sam, path


@pytest.mark.slow
def test_tiny_sam_by_path_gives_masks_of_image_size(tiny_sam_file):
    original, path = tiny_sam_file
    sam = load_sam(path, kind=TINY)
    assert torch.equal(sam.image_encoder.patch_embed.proj.weight, original.image_encoder.patch_embed.proj.weight)
    image = torch.rand(3, 60, 76, generator=torch.Generator().manual_seed(2))
    settings = SamSettings(points_per_side=4, points_per_batch=16, pred_iou_thresh=0.0,
                           stability_score_thresh=0.0, box_nms_thresh=1.0, max_side=40)
    masks = sam_masks(image, sam, settings)
    assert masks.dtype == bool and masks.ndim == 3 and masks.shape[1:] == (60, 76)
    assert len(masks) >= 1 and masks.any()
    # and through the analyzer
    config = AnalyzerConfig(features="rgb", segments="sam", sam_settings=settings, embedding="none", min_segment_area=1)
    result = Analyzer(config, sam=sam)(image, image.flip(-1))
    assert result.segment_ids.shape == (60, 76) and result.segment_ids.max() >= 0


def test_sam_checkpoint_errors(tmp_path, tiny_sam_file):
    with pytest.raises(AnomsynthError, match="not found"):
        load_sam(tmp_path / "missing.pth", kind="vit_b")
    _, path = tiny_sam_file
    with pytest.raises(AnomsynthError, match="does not match"):
        load_sam(path, kind=SamArch(embed_dim=32, depth=2, num_heads=2, global_attn_indexes=(1,), img_size=256,
                                    window_size=4))
