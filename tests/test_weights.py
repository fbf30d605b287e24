"""``find_weights`` / ``python -m anomsynth weights`` on files made here at the real architectures
(random weights): found, recognised, wrong ones named, missing ones listed."""

from __future__ import annotations

import json

import pytest
import torch

from anomsynth.cli import main
from anomsynth.weights import ENV, find_weights

EMPTY_HOME = {"HOME": "/nonexistent-home", "HF_HUB_CACHE": "/nonexistent-hub", "TORCH_HOME": "/nonexistent-torch"}


@pytest.fixture(scope="module")
def sam_b_file(tmp_path_factory):
    """A real-architecture SAM ViT-B state dict with random weights, named as segment-anything's release."""
    from segment_anything import build_sam_vit_b

    folder = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    torch.save(build_sam_vit_b(checkpoint=None).state_dict(), folder / "sam_vit_b_01ec64.pth")
    return folder / "sam_vit_b_01ec64.pth"


def authors_checkpoint(path, dim=64):
    """A Trainer-checkpoint layout ({'model': {'model.<unet tensor>': ...}, 'step', 'ema'}) of the
    authors' Unet (denoising-diffusion-pytorch 1.x tensors, random weights)."""
    from anomsynth.diffusion.ddpm_v1_unet import UnetV1

    unet = UnetV1(dim, (1, 2, 4, 8)).state_dict()
    model = {f"model.{k}": v for k, v in unet.items()} | {"betas": torch.linspace(1e-4, 0.02, 1000)}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"step": 10, "model": model, "ema": {f"ema_model.{k}": v for k, v in model.items()},
                "version": "1.11.0"}, path)
    return path


@pytest.mark.slow  # builds SAM ViT-B (94 M parameters) and writes its 375 MB state dict
def test_sam_vit_b_found_and_recognised(sam_b_file):
    inventory = find_weights({ENV: str(sam_b_file.parent), **EMPTY_HOME})
    item = inventory.get("sam-vit-b")
    assert item.status == "ok", item.detail
    assert item.path == str(sam_b_file) and item.size_bytes == sam_b_file.stat().st_size > 300e6
    assert "SAM vit_b" in item.detail and "93.7 M parameters" in item.detail
    assert item.found_in == f"${ENV}"
    assert "--sam-kind vit_b" in item.enables
    # the rest are missing, each naming the file expected and where
    for key, name in (("sam-vit-h", "sam_vit_h_4b8939.pth"), ("clip", "open_clip_model.safetensors"),
                      ("authors-rugd", "authors-rugd/model-10.pt"),
                      ("featup-maskclip", "maskclip_jbu_stack_cocostuff.ckpt")):
        missing = inventory.get(key)
        assert missing.status == "missing" and missing.path is None
        assert f"{sam_b_file.parent}/{name}" in missing.expected
    assert not inventory.paper_ready and inventory.paper_model_spec is None
    assert len(inventory.paper_needs()) == 2  # an authors' model and CLIP; a SAM is there


@pytest.mark.slow  # builds SAM ViT-B (94 M parameters) and writes its 375 MB state dict
def test_sam_by_explicit_path_of_another_name(sam_b_file, tmp_path):
    renamed = tmp_path / "my-sam.pth"
    renamed.symlink_to(sam_b_file)
    item = find_weights(EMPTY_HOME, [renamed]).get("sam-vit-b")
    assert item.status == "ok" and item.path == str(renamed) and item.found_in == "path"


@pytest.mark.slow  # builds SAM ViT-B (94 M parameters) and writes its 375 MB state dict
def test_sam_of_another_kind_under_the_vit_h_name(sam_b_file, tmp_path):
    (tmp_path / "sam_vit_h_4b8939.pth").symlink_to(sam_b_file)
    item = find_weights({ENV: str(tmp_path), **EMPTY_HOME}).get("sam-vit-h")
    assert item.status == "wrong"
    assert "a SAM vit_b checkpoint, not vit_h" in item.detail
    assert f"{tmp_path}/sam_vit_h_4b8939.pth" in item.expected and "2.56 GB" in item.expected


def test_corrupt_file_reported_wrong_with_the_expected_file(tmp_path):
    (tmp_path / "sam_vit_b_01ec64.pth").write_bytes(b"not a checkpoint" * 100)
    item = find_weights({ENV: str(tmp_path), **EMPTY_HOME}).get("sam-vit-b")
    assert item.status == "wrong" and item.size_bytes == 1600
    assert "not a readable torch checkpoint" in item.detail
    assert item.expected.startswith("SAM ViT-B") and f"{tmp_path}/sam_vit_b_01ec64.pth" in item.expected
    assert "segment-anything's release" in item.expected


@pytest.mark.slow  # builds SAM ViT-B (94 M parameters) and writes its 375 MB state dict
def test_truncated_sam_reported_wrong(sam_b_file, tmp_path):
    state = torch.load(sam_b_file, weights_only=True)
    state.pop("mask_decoder.iou_prediction_head.layers.2.bias")
    torch.save(state, tmp_path / "sam_vit_b_01ec64.pth")
    item = find_weights({ENV: str(tmp_path), **EMPTY_HOME}).get("sam-vit-b")
    assert item.status == "wrong" and "1 missing (e.g. mask_decoder.iou_prediction_head.layers.2.bias)" in item.detail


def test_authors_checkpoint_recognised_and_spec_given(tmp_path):
    path = authors_checkpoint(tmp_path / "authors-rugd" / "model-10.pt")
    inventory = find_weights({ENV: str(tmp_path), **EMPTY_HOME})
    item = inventory.get("authors-rugd")
    assert item.status == "ok", item.detail
    assert "283 tensors, step 10, with EMA weights" in item.detail
    assert inventory.paper_model_spec == f"authors-rugd:{path}"
    assert inventory.get("authors-rellis").status == "missing"


def test_authors_checkpoint_of_another_width_is_wrong(tmp_path):
    authors_checkpoint(tmp_path / "authors-rellis" / "model-3.pt", dim=32)
    item = find_weights({ENV: str(tmp_path), **EMPTY_HOME}).get("authors-rellis")
    assert item.status == "wrong" and "a Unet of dim 32, the authors' is 64" in item.detail


@pytest.mark.slow  # builds SAM ViT-B (94 M parameters) and writes its 375 MB state dict
def test_cli_lists_and_writes_json(sam_b_file, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HOME", "/nonexistent-home")
    monkeypatch.setenv("HF_HUB_CACHE", "/nonexistent-hub")
    monkeypatch.setenv("TORCH_HOME", "/nonexistent-torch")
    assert main(["weights", "--dir", str(sam_b_file.parent)]) == 0
    out = capsys.readouterr().out
    assert "[ok     ] sam-vit-b" in out and "[missing] sam-vit-h" in out
    assert "paper configuration: not ready" in out and "authors-rugd/model-10.pt" in out
    assert main(["weights", "--dir", str(sam_b_file.parent), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["paper_ready"] is False and data["folder"] == str(sam_b_file.parent)
    assert {i["key"]: i["status"] for i in data["items"]}["sam-vit-b"] == "ok"
