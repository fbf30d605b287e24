"""Time each analysis stage for a small (64x80) and a RELLIS/RUGD-sized (550x688) input; CPU.

    python benchmarks/bench_analysis.py [--sam-vit-b] [--repeat N] [--sizes 64x80,550x688]
    python benchmarks/bench_analysis.py --tiny   # a smoke run: one 32x40 input

Weights are random (MaskCLIP: open_clip ViT-B-16; SAM: a tiny encoder, and with --sam-vit-b the
real vit_b architecture): speed does not depend on the values. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from anomsynth.analysis.analyze import Analyzer  # noqa: E402
from anomsynth.analysis.analyzer_config import AnalyzerConfig  # noqa: E402
from anomsynth.analysis.embed import joint_embedding  # noqa: E402
from anomsynth.analysis.fusion import CALIBRATION_FILE, Calibration  # noqa: E402
from anomsynth.analysis.registry import load_features  # noqa: E402
from anomsynth.analysis.segments import SamArch, SamSettings, build_sam, sam_masks  # noqa: E402
from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR  # noqa: E402

SIZES = [(64, 80), (550, 688)]
TINY = SamArch(embed_dim=64, depth=2, num_heads=2, global_attn_indexes=(1,), img_size=256, window_size=4)


def timed(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def scene(h, w):
    g = torch.Generator().manual_seed(0)
    img = torch.zeros(3, h, w)
    img[:, : h // 3] = torch.tensor([0.5, 0.7, 0.9]).view(3, 1, 1)
    img[:, h // 3:] = torch.tensor([0.25, 0.45, 0.15]).view(3, 1, 1)
    img[:, h // 2: h // 2 + h // 5, w // 3: w // 3 + w // 5] = torch.tensor([0.8, 0.1, 0.1]).view(3, 1, 1)
    return (img + 0.05 * torch.randn(3, h, w, generator=g)).clamp(0, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sam-vit-b", action="store_true", help="also time SAM vit_b (slow on CPU)")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--sizes", default=",".join(f"{h}x{w}" for h, w in SIZES), help="HxW inputs, comma-separated")
    parser.add_argument("--tiny", action="store_true", help="a smoke run: one 32x40 input")
    args = parser.parse_args()
    sizes = [(32, 40)] if args.tiny else [tuple(int(v) for v in size.split("x")) for size in args.sizes.split(",")]
    torch.set_grad_enabled(False)
    import open_clip

    tmp = Path(tempfile.mkdtemp())
    torch.save(open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True).state_dict(), tmp / "clip.pt")
    t = time.perf_counter()
    maskclip = load_features("maskclip", weights=tmp / "clip.pt")
    load_s = time.perf_counter() - t
    rgb = load_features("rgb")
    unet = load_features("unet")  # the built-in model's own features (the offline default)
    tiny = build_sam(TINY)
    vit_b = build_sam("vit_b") if args.sam_vit_b else None
    rows = [("load maskclip weights (600 MB file)", f"{load_s:.2f}", "")]
    content = Calibration.load(DEFAULT_MODEL_DIR / CALIBRATION_FILE).content  # the built-in model's
    t = time.perf_counter()
    content.expected(scene(*sizes[0]))
    rows.append((f"content null: load + first query ({len(content.descriptors)} null pixels, k = {content.neighbours})",
                 f"{time.perf_counter() - t:.2f}", ""))
    results = {}
    for h, w in sizes:
        image, edited = scene(h, w), scene(h, w).flip(-1)
        pair = torch.stack([image, edited])
        r = results.setdefault((h, w), {})
        r["features rgb"] = timed(lambda: rgb(pair), args.repeat)
        r["features maskclip (2 images, 224^2)"] = timed(lambda: maskclip(pair), args.repeat)
        r["features unet (built-in model, 2 images)"] = timed(lambda: unet(pair), args.repeat)
        unet_feats = unet(pair)
        an = Analyzer(AnalyzerConfig(upsample="bilateral"), extractor=unet)
        r["upsample bilateral + cosine (unet, 256 ch)"] = timed(lambda: an.score(unet_feats, image), args.repeat)
        feats = maskclip(pair)
        for method in ("bilinear", "bilateral"):
            an = Analyzer(AnalyzerConfig(upsample=method), extractor=maskclip)
            r[f"upsample {method} + cosine (512 ch, exact)"] = timed(lambda: an.score(feats, image), args.repeat)
        an = Analyzer(AnalyzerConfig(upsample="bilateral", upsample_rank=64), extractor=maskclip)
        r["upsample bilateral + cosine (top 64 directions)"] = timed(lambda: an.score(feats, image), args.repeat)
        r["content null: expected score of every pixel (k nearest)"] = timed(
            lambda: content.expected(image), args.repeat
        )
        r["segments superpixel (SLIC, size-aware default) + disjoint"] = timed(
            lambda: Analyzer(AnalyzerConfig(segments="superpixel")).segment_levels(image), args.repeat)
        tiny_settings = SamSettings(points_per_side=8, pred_iou_thresh=0, stability_score_thresh=0)
        r["segments SAM-tiny (8x8 points)"] = timed(lambda: sam_masks(image, tiny, tiny_settings), args.repeat)
        if vit_b is not None:
            r["segments SAM vit_b (16x16 points, max_side 512)"] = timed(
                lambda: sam_masks(image, vit_b, SamSettings(pred_iou_thresh=0, stability_score_thresh=0)), 1)
        r["embedding PCA (maskclip grid)"] = timed(lambda: joint_embedding(feats[0], feats[1], "pca"), args.repeat)
        r["embedding t-SNE (maskclip grid, 392 px)"] = timed(
            lambda: joint_embedding(feats[0], feats[1], "tsne"), args.repeat)
        r["embedding t-SNE (rgb, 300 sampled + NN)"] = timed(
            lambda: joint_embedding(pair[0], pair[1], "tsne"), args.repeat)
    stages = list(results[sizes[0]])
    print(
        f"| stage (seconds, CPU, {torch.get_num_threads()} threads) | "
        + " | ".join(f"{h}x{w}" for h, w in sizes)
        + " |"
    )
    print("|---|" + "---:|" * len(sizes))
    for name, a, _ in rows:
        print(f"| {name} | {a} |" + " |" * (len(sizes) - 1))
    for s in stages:
        print(f"| {s} | " + " | ".join(f"{results[size][s]:.3f}" for size in sizes) + " |")


if __name__ == "__main__":
    main()
