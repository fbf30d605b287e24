"""``python -m anomsynth prepare rugd|rellis ROOT -o DIR``: the in-distribution training folder.

As the authors' scripts do: the frames of the training split (RUGD: its 11 training scenes;
RELLIS-3D: train.lst) whose labels have no anomaly (RUGD: fewer than 100 OOD pixels; RELLIS-3D:
less than 0.025 % OOD pixels) are copied (or linked) into DIR, one flat folder of images that
``python -m anomsynth train DIR`` trains on. DIR/prepare.json lists what was kept and dropped.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

from anomsynth.errors import AnomsynthError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("prepare", help="build the ID training folder of RUGD or RELLIS-3D",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", choices=("rugd", "rellis"))
    p.add_argument("root", metavar="ROOT", help="dataset folder in its published layout")
    p.add_argument("-o", "--out", required=True, metavar="DIR")
    p.add_argument("--split", default="train", help="RUGD: train/val/test scenes; RELLIS-3D: train/val/test list")
    p.add_argument("--include-water", action="store_true", help="RUGD: water counts as OOD (paper's appendix)")
    p.add_argument("--link", choices=("copy", "symlink", "hardlink"), default="copy")
    p.set_defaults(func=run)


def prepare(dataset: str, root: str | Path, out: str | Path, split: str = "train", include_water: bool = False,
            link: str = "copy", progress: bool = True) -> dict:
    """Write the ID frames of ``split`` into ``out``; returns the summary also saved as prepare.json."""
    from tqdm.auto import tqdm

    from anomsynth.data import rellis, rugd

    root, out = Path(root), Path(out)
    if dataset == "rugd":
        scenes = [s for s in rugd.split_scenes(split)]
        frames_dir = root / rugd.FRAMES_DIR
        available = {p.name for p in frames_dir.iterdir() if p.is_dir()} if frames_dir.is_dir() else set()
        present = [s for s in scenes if s in available]
        if not present:
            raise AnomsynthError(f"{root} has none of RUGD's {split} scenes ({', '.join(scenes)})")
        data = rugd.RUGDDataset(root, present)
        candidates = [
            (frame, f"{frame.stem}{frame.suffix}", lambda a=annotation: rugd.load_annotation(a, data.palette))
            for _, frame, annotation in data.items
        ]

        def is_ood(label):
            return rugd.is_ood_image(label, include_water=include_water)
    elif dataset == "rellis":
        data = rellis.RellisDataset(root, split)
        candidates = []
        for i in range(len(data)):
            image, label = data.paths(i)
            candidates.append((image, f"{data.name(i)}{image.suffix}", lambda p=label: rellis.load_label(p)))
        is_ood = rellis.is_ood_image
    else:
        raise AnomsynthError(f"unknown dataset {dataset!r}; choose rugd or rellis")
    out.mkdir(parents=True, exist_ok=True)
    kept, dropped = [], []
    for source, name, load_label in tqdm(candidates, desc="prepare", unit="img", disable=not progress):
        if not source.is_file():
            raise AnomsynthError(f"no such frame: {source}")
        if is_ood(load_label()):
            dropped.append(name)
            continue
        target = out / name
        if target.exists() or target.is_symlink():
            target.unlink()
        if link == "symlink":
            os.symlink(source.resolve(), target)
        elif link == "hardlink":
            os.link(source, target)
        else:
            shutil.copy2(source, target)
        kept.append(name)
    summary = {"dataset": dataset, "root": str(root), "split": split, "include_water": include_water,
               "kept": len(kept), "dropped_ood": len(dropped), "files": kept, "dropped": dropped}
    (out / "prepare.json").write_text(json.dumps(summary, indent=1))
    return summary


def run(args: argparse.Namespace) -> int:
    summary = prepare(args.dataset, args.root, args.out, args.split, args.include_water, args.link)
    print(f"{summary['kept']} in-distribution frames -> {args.out} ({summary['dropped_ood']} OOD frames left out)")
    return 0
