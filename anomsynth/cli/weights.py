"""``python -m anomsynth weights [PATH ...]``: the real weights on this machine, what they enable,
and where each is published; ``--fetch paper|paper-lite --dir DIR`` downloads them.

Looks in ``$ANOMSYNTH_WEIGHTS`` (layout: ``authors-rugd/model-10.pt``,
``authors-rellis/model-N.pt``, ``open_clip_model.safetensors`` or ``ViT-B-16.pt``,
``maskclip_jbu_stack_cocostuff.ckpt``, ``sam_vit_h_4b8939.pth``, ``sam_vit_l_0b3195.pth``,
``sam_vit_b_01ec64.pth``), the PATHs given, the Hugging Face hub cache, ``~/.cache/clip`` and
torch.hub's checkpoints folder. Each file's tensor names and shapes are checked against its
architecture (cheap: nothing is run); each entry prints its download link and expected size.
Exit code 0 either way; ``--json`` for the inventory as JSON.

``--fetch paper`` downloads the authors' RUGD checkpoint (Google Drive, with gdown), CLIP ViT-B/16
(Hugging Face, with huggingface_hub), FeatUp's JBU for MaskCLIP and SAM ViT-H (plain HTTPS);
``--fetch paper-lite`` the same with SAM ViT-B; ``--fetch KEY`` one entry. Downloads resume, are
checked (size, and sha256 where known) and renamed into place only when complete; files
already there are skipped; a failure prints one ``error: ...`` line and the others go on (exit
code 2 if any failed). It ends with the inventory of DIR.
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
    parser.add_argument("--fetch", metavar="BUNDLE", default=None,
                        help="download into --dir: 'paper' (the paper's four files, SAM ViT-H), 'paper-lite' (the "
                             "same with SAM ViT-B) or one key (e.g. sam-vit-l)")
    parser.add_argument("--mirror", metavar="URL", default=None,
                        help="for mirrors and tests: fetch every file over plain HTTP from URL/<its name in the "
                             "folder layout> (default: $ANOMSYNTH_WEIGHTS_MIRROR)")
    parser.set_defaults(func=run)


def format_size(size: int | None) -> str:
    if size is None:
        return "-"
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if size >= scale:
            return f"{size / scale:.2f} {unit}"
    return f"{size} B"


def format_download(download) -> str:
    size = f"{format_size(download.size_bytes)} ({download.size_bytes:,} bytes)" if download.size_bytes else \
        download.size_note or "size not published"
    if download.route == "hub":
        how = f"Hugging Face {download.hub_repo}, file {download.hub_file}, revision {download.hub_revision[:12]}"
    else:
        how = f"Google Drive id {download.drive_id}" if download.route == "drive" else "HTTPS"
    sha = f", sha256 {download.sha256}" if download.sha256 else ""
    return f"{download.url}\n           {size}{sha}; {how}"


def print_inventory(inventory) -> None:
    from anomsynth.weights import BUNDLES, BY_KEY, ENV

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
        spec = BY_KEY.get(item.key)
        if spec is not None:
            print(f"  download {format_download(spec.download)}" if spec.download else "  download none published")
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
        folder = inventory.folder or "DIR"
        for name, keys in BUNDLES.items():
            print(f"fetch with: python -m anomsynth weights --fetch {name} --dir {folder}  ({', '.join(keys)})")


def run(args: argparse.Namespace) -> int:
    import os
    import sys

    from anomsynth.errors import AnomsynthError
    from anomsynth.weights import ENV, fetch_targets, find_weights

    environ = dict(os.environ)
    if args.dir:
        environ[ENV] = args.dir
    failed = []
    if args.fetch:
        from anomsynth.fetch import MIRROR_ENV, fetch

        if not environ.get(ENV):
            raise AnomsynthError(f"--fetch needs a folder: --dir DIR (or set {ENV})")
        specs = fetch_targets(args.fetch)
        mirror = args.mirror or os.environ.get(MIRROR_ENV) or None
        log = (lambda line: print(line, file=sys.stderr)) if args.json else print
        outcomes = fetch(specs, environ[ENV], mirror, log=log, error_log=lambda line: print(line, file=sys.stderr))
        failed = [o for o in outcomes if o.status == "failed"]
        log(f"fetched {len(outcomes) - len(failed)} of {len(outcomes)} files into {environ[ENV]}\n")
    inventory = find_weights(environ, args.paths)
    if args.json:
        print(json.dumps(inventory.to_dict(), indent=1))
    else:
        print_inventory(inventory)
    if failed:
        print(f"error: {len(failed)} file(s) not fetched: {', '.join(o.key for o in failed)} (the lines above say "
              "why; run again to resume)", file=sys.stderr)
        return 2
    return 0
