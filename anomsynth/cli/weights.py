"""``python -m anomsynth weights [PATH ...]``: the real weights on this machine and what they enable.

Looks (never downloads) in ``$ANOMSYNTH_WEIGHTS`` (layout: ``authors-rugd/model-10.pt``,
``authors-rellis/model-N.pt``, ``open_clip_model.safetensors`` or ``ViT-B-16.pt``,
``maskclip_jbu_stack_cocostuff.ckpt``, ``sam_vit_h_4b8939.pth``, ``sam_vit_l_0b3195.pth``,
``sam_vit_b_01ec64.pth``), the PATHs given, the Hugging Face hub cache, ``~/.cache/clip`` and
torch.hub's checkpoints folder. Each file's tensor names and shapes are checked against its
architecture (cheap: nothing is run). Exit code 0 either way; ``--json`` for the inventory as JSON.
"""

from __future__ import annotations

import argparse
import json


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("weights", help="list the real weights found and what they enable",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="*", metavar="PATH", help="weights files to check besides the folder and caches")
    parser.add_argument("--dir", default=None, help="the weights folder (default: $ANOMSYNTH_WEIGHTS)")
    parser.add_argument("--json", action="store_true", help="print the inventory as JSON")
    parser.set_defaults(func=run)


def format_size(size: int | None) -> str:
    if size is None:
        return "-"
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if size >= scale:
            return f"{size / scale:.2f} {unit}"
    return f"{size} B"


def run(args: argparse.Namespace) -> int:
    import os

    from anomsynth.weights import ENV, find_weights

    environ = dict(os.environ)
    if args.dir:
        environ[ENV] = args.dir
    inventory = find_weights(environ, args.paths)
    if args.json:
        print(json.dumps(inventory.to_dict(), indent=1))
        return 0
    print(f"weights folder: {inventory.folder or f'(none: set {ENV}=DIR)'}")
    marks = {"ok": "ok     ", "wrong": "WRONG  ", "missing": "missing"}
    for item in inventory.items + inventory.extra:
        print(f"\n[{marks.get(item.status, item.status)}] {item.key}: {item.what}")
        if item.path:
            print(f"  file     {item.path} ({format_size(item.size_bytes)}, {item.found_in or 'path'})")
        print(f"  check    {item.detail}")
        if item.enables:
            print(f"  enables  {item.enables}")
        if not item.ok and item.expected:
            print(f"  expected {item.expected}")
    print()
    if inventory.paper_ready:
        analysis = inventory.paper_analysis()
        print(f"paper configuration: ready (--model {inventory.paper_model_spec} --features maskclip "
              f"--weights {analysis['weights']} --segments sam --sam-checkpoint {analysis['sam_checkpoint']} "
              f"--sam-kind {analysis['sam_kind']} --upsample {analysis['upsample']}"
              + (f" --jbu-checkpoint {analysis['jbu_checkpoint']})" if analysis["jbu_checkpoint"] else ")"))
    else:
        print("paper configuration: not ready; it needs")
        for line in inventory.paper_needs():
            print(f"  - {line}")
    return 0
