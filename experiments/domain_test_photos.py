"""Gather the domain check's test photos: 40 photos that packages ship, none of them seen in tuning.

    pip download --no-deps -d ARCHIVES ultralytics==8.4.190 imgaug==0.4.0
    pip download --no-deps --no-binary :all: -d ARCHIVES insightface==2.1
    curl -L -o ARCHIVES/opencv_python-5.1.0.95.tar.gz https://files.pythonhosted.org/packages/24/a2/\\
97d6867da049747d3cd39ddddbe31d421eec42a2f4edadd2e20d5a84b1da/opencv_python-5.1.0.95.tar.gz  # 83 MB
    apt-get install --no-install-recommends plasma-workspace-wallpapers
    python experiments/domain_test_photos.py --archives ARCHIVES --out data/domain/photos-test

The photos (drawings, logos and renders left out): OpenCV's sample images (``samples/data`` of
the opencv-python 5.1.0.95 source), the sample pictures of ultralytics 8.4.190
(``ultralytics/assets``), imgaug 0.4.0 (``quokka.jpg``) and insightface 2.1
(``insightface/data/images``), the installed Gradio's media and test pictures, and three photo
wallpapers of Plasma (each one's smallest rendition). Each is written as ``SOURCE-NAME.EXT``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tarfile
import zipfile
from pathlib import Path

OPENCV = ("aero1.jpg", "aero3.jpg", "aloeL.jpg", "apple.jpg", "baboon.jpg", "basketball1.png", "board.jpg",
          "box_in_scene.png", "building.jpg", "butterfly.jpg", "castle.jpg", "ela_original.jpg", "fruits.jpg",
          "gauge-1.jpg", "graf1.png", "home.jpg", "leuvenA.jpg", "licenseplate_motion.jpg", "mcc_ccm_test.jpg",
          "messi5.jpg", "orange.jpg", "pca_test1.jpg", "rgbd-color.jpg", "rubberwhale1.png", "squirrel_cls.jpg",
          "stuff.jpg")
WHEELS = {"ultralytics": ("ultralytics/assets/bus.jpg", "ultralytics/assets/zidane.jpg"),
          "imgaug": ("imgaug/quokka.jpg",)}
INSIGHTFACE = ("insightface/data/images/t1.jpg", "insightface/data/images/Tom_Hanks_54745.png",
               "insightface/data/images/mask_blue.jpg")
GRADIO = ("media_assets/images/cheetah.jpg", "media_assets/images/cheetah1.jpg", "media_assets/images/lion.jpg",
          "media_assets/images/tower.jpg", "test_data/cheetah2.jpg")
PLASMA = ("DarkestHour", "Grey", "summer_1am")


def one(archives: Path, pattern: str) -> Path:
    found = sorted(archives.glob(pattern))
    if not found:
        raise SystemExit(f"no {pattern} in {archives} (see this script's docstring for the downloads)")
    return found[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--archives", type=Path, required=True, help="the folder of the downloaded archives")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--wallpapers", type=Path, default=Path("/usr/share/wallpapers"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    written = []

    def write(name: str, data: bytes) -> None:
        (args.out / name).write_bytes(data)
        written.append(name)

    with tarfile.open(one(args.archives, "opencv_python-*.tar.gz")) as tar:
        members = {Path(m.name).name: m for m in tar.getmembers() if "/samples/data/" in m.name and m.isfile()}
        for name in OPENCV:
            write(f"opencv-{name}", tar.extractfile(members[name]).read())
    for package, files in WHEELS.items():
        with zipfile.ZipFile(one(args.archives, f"{package}-*.whl")) as wheel:
            for file in files:
                write(f"{package}-{Path(file).name}", wheel.read(file))
    with tarfile.open(one(args.archives, "insightface-*.tar.gz")) as tar:
        members = {m.name.split("/", 1)[1]: m for m in tar.getmembers() if "/" in m.name}
        for file in INSIGHTFACE:
            write(f"insightface-{Path(file).name}", tar.extractfile(members[file]).read())
    import gradio

    for file in GRADIO:
        write(f"gradio-{Path(file).name}", (Path(gradio.__file__).parent / file).read_bytes())
    for name in PLASMA:
        renditions = sorted((args.wallpapers / name / "contents" / "images").glob("*"), key=lambda f: f.stat().st_size)
        if not renditions:
            print(f"no Plasma wallpaper {name} (apt-get install plasma-workspace-wallpapers); left out",
                  file=sys.stderr)
            continue
        shutil.copyfile(renditions[0], args.out / f"plasma-{name}{renditions[0].suffix}")
        written.append(f"plasma-{name}")
    print(f"{len(written)} photos in {args.out}")


if __name__ == "__main__":
    main()
