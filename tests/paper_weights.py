"""Stand-in files of the paper's weights, at the real architectures, laid out as ``$ANOMSYNTH_WEIGHTS``
expects: ``authors-rugd/model-10.pt`` (the authors' Unet, a 1.11.0 Trainer checkpoint without its
EMA copy), ``open_clip_model.safetensors`` (open_clip ViT-B-16's vision tower, OpenAI's
architecture) and ``sam_vit_b_01ec64.pth`` (SAM ViT-B, the smallest SAM the inventory accepts).

``fill="zeros"`` writes zero tensors of the real names and shapes (seconds; enough for the
inventory, which reads names and shapes); ``fill="random"`` builds each network with random
weights and saves its state dict (minutes; what a run needs).
"""

from __future__ import annotations

from pathlib import Path

import torch

NAMES = ("authors-rugd/model-10.pt", "open_clip_model.safetensors", "sam_vit_b_01ec64.pth")


def _states(fill: str) -> tuple[dict, dict, dict]:
    if fill == "zeros":
        from anomsynth import weight_checks as checks

        def zeros(shapes):
            return {k: torch.zeros(s) for k, s in shapes.items()}

        clip = {k[len("visual."):]: s for k, s in checks.clip_shapes().items() if k.startswith("visual.")}
        return zeros(checks.authors_shapes()), zeros(clip), zeros(checks.sam_shapes("vit_b"))
    import open_clip
    from segment_anything import build_sam_vit_b

    from anomsynth.diffusion.ddpm_v1_unet import UnetV1

    torch.manual_seed(0)
    unet = UnetV1(64, (1, 2, 4, 8)).state_dict()
    clip = open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True).visual.state_dict()
    return unet, clip, build_sam_vit_b(checkpoint=None).state_dict()


def write_paper_weights(folder: Path, fill: str = "zeros") -> Path:
    """The three files in ``folder`` (made once: existing files are kept); returns ``folder``."""
    from safetensors.torch import save_file

    folder = Path(folder)
    if all((folder / name).is_file() for name in NAMES):
        return folder
    unet, clip, sam = _states(fill)
    (folder / "authors-rugd").mkdir(parents=True, exist_ok=True)
    model = {f"model.{k}": v for k, v in unet.items()}  # no schedule buffers: the preset states the sigmoid one
    torch.save({"step": 10, "model": model, "version": "1.11.0"}, folder / NAMES[0])
    save_file({k: v.contiguous() for k, v in clip.items()}, str(folder / NAMES[1]))
    torch.save(sam, folder / NAMES[2])
    return folder
