"""Choose the default analysis on validation scenes: every feature space alone and fused.

Run:  python experiments/analysis_validation.py --root data/world [--n 40] [--model default]
          [--strength 1e4] [--t-start N] [--cache runs/validation-edits.npz] [--json FILE]

The first N ``world-ood`` scenes of the given world (a seed the report's test split does not use)
are edited once with the given edit settings (cached), then analysed with each single space
(``lab``, ``texture``, ``unet``, ``rgb``, ``ssim``) and fusions of them, with and without
superpixel segments, and with the clean twin as a perfect edit. Figures: pooled average precision
over all pixels (unweighted), with a 95% bootstrap interval over images (1,000 resamples).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from sklearn.metrics import average_precision_score  # noqa: E402

from anomsynth.analysis.analyze import Analyzer  # noqa: E402
from anomsynth.analysis.analyzer_config import AnalyzerConfig  # noqa: E402
from anomsynth.data.classes import ood_mask  # noqa: E402
from anomsynth.data.world import WorldDataset  # noqa: E402
from anomsynth.diffusion.edit import edit_images  # noqa: E402
from anomsynth.diffusion.edit_config import EditConfig  # noqa: E402
from anomsynth.diffusion.loaders import load_model  # noqa: E402
from anomsynth.pipeline import resolve_analysis  # noqa: E402

SINGLE = ("lab", "texture", "unet", "rgb", "ssim")
FUSIONS = (("lab", "texture"), ("lab", "texture", "unet"), ("lab", "unet"), ("rgb", "lab", "texture"))


def edited_scenes(root: Path, n: int, model: str, edit: EditConfig, cache: Path | None):
    """(inputs, edits at model resolution, twins, masks) of the first n OOD scenes."""
    key = json.dumps({"root": str(root), "n": n, "model": model, "edit": dataclasses.asdict(edit)}, sort_keys=True)
    if cache is not None and cache.is_file():
        stored = np.load(cache)
        if str(stored["key"]) == key:
            return [torch.from_numpy(stored[k]) for k in ("inputs", "edits", "twins")] + [stored["masks"]]
    dataset = WorldDataset(root, "ood")
    samples = [dataset[k] for k in range(min(n, len(dataset)))]
    denoiser = load_model(model)
    inputs = torch.stack([s.image for s in samples])
    edits = torch.cat(
        [
            edit_images(
                denoiser, list(inputs[k : k + 4]), edit, seeds=[edit.seed + j for j in range(k, min(k + 4, n))]
            ).edited_model
            for k in range(0, len(samples), 4)
        ]
    )
    twins = torch.stack([dataset.clean_twin(s.name).image for s in samples])
    masks = np.stack([ood_mask(s.label) for s in samples])
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            cache, key=key, inputs=inputs.numpy(), edits=edits.numpy(), twins=twins.numpy(), masks=masks
        )
    return inputs, edits, twins, masks


def pooled_ap(maps: np.ndarray, masks: np.ndarray, resamples: int = 1000, seed: int = 0) -> tuple[float, float, float]:
    """Pooled AP over all pixels of (N, H, W) maps, and its 95% bootstrap interval over images."""
    point = average_precision_score(masks.reshape(-1), maps.reshape(-1))
    rng = np.random.default_rng(seed)
    n = len(maps)
    draws = []
    for _ in range(resamples):
        pick = rng.integers(0, n, n)
        truth = masks[pick].reshape(-1)
        if truth.any():
            draws.append(average_precision_score(truth, maps[pick].reshape(-1)))
    lo, hi = np.quantile(draws, [0.025, 0.975])
    return float(point), float(lo), float(hi)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="data/world")
    parser.add_argument("--n", type=int, default=40)
    parser.add_argument("--model", default="default")
    parser.add_argument("--strength", type=float, default=EditConfig().strength)
    parser.add_argument("--t-start", type=int, default=None)
    parser.add_argument("--cache", default=None, help="npz of the edits (made once, reused)")
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--analyses", default=None, help="only these, comma-separated (e.g. lab+texture,lab)")
    parser.add_argument("--no-perfect", action="store_true", help="skip the perfect-edit column")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    edit = EditConfig(strength=args.strength, t_start=args.t_start)
    inputs, edits, twins, masks = edited_scenes(Path(args.root), args.n, args.model, edit,
                                                Path(args.cache) if args.cache else None)
    rows = []
    configs = [(space, AnalyzerConfig(features=space)) for space in SINGLE]
    configs += [("+".join(f), AnalyzerConfig(fusion=f)) for f in FUSIONS]
    configs += [
        ("+".join(f) + " (each image by itself)", AnalyzerConfig(fusion=f, calibration="")) for f in FUSIONS[:1]
    ]
    if args.analyses:
        wanted = args.analyses.split(",")
        configs = [(name, config) for name, config in configs if name in wanted]
    for name, config in configs:
        started = time.perf_counter()
        if config.calibration == "":
            config = dataclasses.replace(config, calibration=None)
        else:
            config = resolve_analysis(config, args.model)
        analyzer = Analyzer(dataclasses.replace(config, embedding="none"))
        results = [analyzer(inputs[k], edits[k]) for k in range(len(inputs))]
        perfect = [] if args.no_perfect else [analyzer(inputs[k], twins[k]) for k in range(len(inputs))]
        row = {
            "analysis": name,
            "segments": pooled_ap(np.stack([r.anomaly for r in results]), masks, args.resamples),
            "raw": pooled_ap(np.stack([r.raw_score for r in results]), masks, args.resamples),
            "perfect_edit": pooled_ap(np.stack([r.anomaly for r in perfect]), masks, args.resamples)
            if perfect
            else None,
            "seconds_per_image": (time.perf_counter() - started) / (2 * len(inputs)),
        }
        rows.append(row)
        print(name, row, flush=True)
    chance = float(masks.mean())
    print(
        f"\n{len(inputs)} validation OOD scenes of {args.root}; "
        f"edit: strength {args.strength:g}, t_start {args.t_start}; "
        f"anomalous pixels {100 * chance:.1f}% (the AP of a random map)\n"
    )
    print("| analysis | AP, superpixel segments | AP, no segments | AP with a perfect edit (the twin) |")
    print("|---|---|---|---|")
    fmt = lambda t: "–" if t is None else f"{t[0]:.3f} [{t[1]:.3f}, {t[2]:.3f}]"  # noqa: E731
    for r in rows:
        print(f"| {r['analysis']} | {fmt(r['segments'])} | {fmt(r['raw'])} | {fmt(r['perfect_edit'])} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "args": vars(args), "chance": chance}, indent=1))


if __name__ == "__main__":
    main()
