"""The app's examples: world scenes at 256x320 with their ground-truth OOD masks and their AP.

Each example is ``render_scene(seed, (256, 320), n_anomalies=n)`` of the procedural world;
``NAME_mask.png`` is its OOD mask (uint8, 255 = anomaly, RUGD's OOD classes), ``NAME_twin.png`` its
clean twin (the same scene without its anomalies: the perfect edit the app compares with). ``examples.json``
holds each one's AP with the app's defaults and the built-in model, and a caption.

    python -m anomsynth.ui.examples            # check the images, (re)write the masks and twins
    python -m anomsynth.ui.examples --score    # also re-measure the AP (about 10 s per example)
"""

from __future__ import annotations

import argparse
import hashlib
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image

SIZE = (256, 320)


@dataclass(frozen=True)
class ExampleScene:
    name: str
    seed: int
    n_anomalies: int


SCENES = (ExampleScene("world-011-park", 11, 2), ExampleScene("world-023-meadow", 23, 1),
          ExampleScene("world-037-meadow", 37, 3), ExampleScene("world-052-meadow", 52, 2),
          ExampleScene("world-068-meadow", 68, 1), ExampleScene("world-085-park", 85, 2))


@dataclass
class Example:
    name: str
    image_path: Path
    mask: np.ndarray  # (H, W) bool
    ap: float | None
    caption: str
    twin_path: Path | None = None  # the scene without its anomalies (NAME_twin.png), if shipped

    @cached_property
    def key(self) -> str:
        """:func:`image_key` of the image file (read once)."""
        return image_key(np.asarray(Image.open(self.image_path).convert("RGB")))


def render_example(scene: ExampleScene, size=SIZE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(H, W, 3)`` uint8 image, ``(H, W)`` bool OOD mask and ``(H, W, 3)`` uint8 clean twin of
    one example scene."""
    from anomsynth.data.classes import ood_mask
    from anomsynth.world import render_scene

    rendered = render_scene(scene.seed, size, n_anomalies=scene.n_anomalies)
    return rendered.image, ood_mask(rendered.label), rendered.clean_image


def image_key(image: np.ndarray) -> str:
    """Identifies an image by its pixels (an example stays recognisable under another file name)."""
    array = np.ascontiguousarray(image, dtype=np.uint8)
    return hashlib.sha1(repr(array.shape).encode() + array.tobytes()).hexdigest()


def load_examples(folder: str | Path) -> list[Example]:
    """The examples in ``folder`` that have a mask (``NAME.png`` + ``NAME_mask.png``)."""
    folder = Path(folder)
    meta = {}
    if (folder / "examples.json").is_file():
        meta = json.loads((folder / "examples.json").read_text())
    found = []
    for path in sorted(folder.glob("*.png")):
        mask_path = folder / f"{path.stem}_mask.png"
        if path.stem.endswith(("_mask", "_twin")) or not mask_path.is_file():
            continue
        info = meta.get(path.stem, {})
        twin_path = folder / f"{path.stem}_twin.png"
        found.append(Example(path.stem, path, np.asarray(Image.open(mask_path).convert("L")) > 127,
                             info.get("ap"), info.get("caption", ""), twin_path if twin_path.is_file() else None))
    return found


def ground_truth_table(examples: list[Example]) -> dict[str, np.ndarray]:
    """``{image_key(example image): mask}``."""
    return {e.key: e.mask for e in examples}


def twin_table(examples: list[Example]) -> dict[str, Path]:
    """``{image_key(example image): its clean twin's file}`` for the examples that ship one."""
    return {e.key: e.twin_path for e in examples if e.twin_path is not None}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--folder", default=str(Path(__file__).resolve().parents[2] / "assets" / "examples"))
    parser.add_argument("--score", action="store_true", help="measure each example's AP with the app's defaults")
    args = parser.parse_args(argv)
    folder = Path(args.folder)
    meta = json.loads((folder / "examples.json").read_text()) if (folder / "examples.json").is_file() else {}
    if args.score:
        from anomsynth.pipeline import Detector
        from anomsynth.ui.panels import scores

        detector = Detector()  # one model load for all the examples
    for scene in SCENES:
        image, mask, twin = render_example(scene)
        shipped_path = folder / f"{scene.name}.png"
        if shipped_path.is_file():
            shipped = np.asarray(Image.open(shipped_path).convert("RGB")).astype(int)
            difference = int(np.abs(shipped - image).max()) if shipped.shape == image.shape else None
            print(f"{scene.name}: regenerated image differs from the shipped one by at most {difference} "
                  f"(of 255); OOD pixels {100 * mask.mean():.2f}%")
            if difference is None or difference > 2:
                raise SystemExit(f"{scene.name} does not reproduce; regenerate the examples")
        else:
            Image.fromarray(image).save(shipped_path)
        Image.fromarray(mask.astype(np.uint8) * 255).save(folder / f"{scene.name}_mask.png")
        Image.fromarray(twin).save(folder / f"{scene.name}_twin.png")
        if args.score:
            detection = detector.detect(shipped_path)
            ap = scores(detection.anomaly, mask, float(detection.anomaly.max()) / 2)["ap"]
            meta.setdefault(scene.name, {})["ap"] = round(ap, 3)
            print(f"  AP {ap:.3f} (defaults, built-in model)")
    (folder / "examples.json").write_text(json.dumps(meta, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
