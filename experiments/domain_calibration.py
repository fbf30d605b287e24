"""Calibrate the built-in model's domain check (anomsynth/domain.py) and measure it on held-out data.

Three parts, nothing shared between them:

* **tune**: world scenes of ``--tune`` roots (``python -m anomsynth world``, RUGD layout; several
  render sizes), novel-anomaly scenes of ``--tune-novel`` roots, and photos: those found offline
  (below) and those in the ``--tune-photos`` folders. The world's patch ratio mean and spread per
  timestep are measured on a share of the tune roots' ``world-val`` scenes; the logistic model of
  the image summaries and the domain net (anomsynth/domain_net.py) are fitted here, photo against
  world scene. The net sees each photo in ``--net-variants`` random variants and
  ``--net-faded`` dark, faded or colourless ones, and ``--net-composites`` of each batch are
  composites (a photo over part of a scene, or a scene over part of a photo) whose grid cells it
  learns one by one. The detail net learns on ``--detail-crops`` random crops of each tune scene
  (as rendered, and resized to a random size) and of each of ``--detail-variants`` random and
  ``--detail-faded`` faded variants of each tune photo, read as it reads an input
  (:func:`anomsynth.domain_net.detail_input`), every location of a crop labelled as its image.
* **calibrate**: world scenes of ``--calibrate`` roots and novel-anomaly scenes of
  ``--calibrate-novel`` roots, which no model is fitted on. The weights of the three log-odds
  in the score (of the logistic model's and the net's sum, ``--net-share`` from the net; of that
  and the detail net's, ``--detail-share`` from the detail net; each divided by its spread on
  these scenes) and the threshold (the ``--threshold-quantile`` of the scores of these scenes
  without anomalies; with ``--world-rate``, at least the score above which that share of all of them,
  anomalous and novel-anomaly scenes too, lie) are set here. Photos of ``--validation-photos``
  (none fitted) are scored here too: the figure a choice of settings is judged by.
* **test**: world scenes of ``--test`` roots (fresh seeds, sizes 64x80 to 512x640), novel-anomaly
  scenes of ``--novel`` roots (``python -m anomsynth novel``), the bundled examples (as they are
  and resized to six other sizes, 64x80 to 512x640), and the
  photos in ``--test-photos`` (a folder of photos no choice was made on). Reported: photos out,
  world scenes flagged (by kind and size; scenes whose anomalies cover more than 10 % of the
  pixels apart), examples flagged, each with its Wilson 95 % interval.

The photos found offline: those scikit-image, scikit-learn and matplotlib ship, and the wallpaper
photos of Debian's packages (``apt-get install --no-install-recommends plasma-workspace-wallpapers
lomiri-wallpapers-16.04 lomiri-wallpapers-20.04 mate-backgrounds``; ``--backgrounds`` and
``--wallpapers`` point elsewhere); the package photo sets of ``experiments/domain_photos.py``.
Each photo, tune, validation or test, is scored as it is and in ``--variants - 1`` random variants
(crop, rescale to a long side of 80 to 1024 pixels, blur, brightness and contrast, noise, JPEG
quality 30 to 95).

    python experiments/domain_calibration.py --tune DIR... --calibrate DIR... --test DIR... \\
        --novel DIR... --test-photos DIR --out assets/default-model/domain.json \\
        --report docs/experiments/domain-check.json
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image, ImageFilter  # noqa: E402

from anomsynth import domain  # noqa: E402
from anomsynth.diffusion.loaders import load_model  # noqa: E402
from anomsynth.domain_net import (  # noqa: E402
    DETAIL_CHANNELS,
    DETAIL_NAME,
    DETAIL_SIDE,
    DETAIL_STRIDES,
    NET_NAME,
    DomainNet,
    DomainNets,
    detail_input,
    net_logit,
)
from anomsynth.imageio import load_image, resize, to_model_range  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "assets" / "examples"
SKIMAGE = ("astronaut", "brick", "camera", "cell", "chelsea", "clock", "coffee", "coins", "grass", "gravel",
           "hubble_deep_field", "immunohistochemistry", "microaneurysms", "moon", "page", "retina", "rocket", "text")
BACKGROUNDS = ("Bridge_by_Sander_Klootwijk", "Dragonfly_by_Bolly", "Infinite-Sea_by_Aury88", "Kleiber_by_Lukas_Baubkus",
               "Picture_0B_by_freespace", "Picture_1A_by_freespace", "Wine_by_Jakkub_Mede",
               "aitzgorri_by_Aitzol_Berasategi", "analogpattern_by_Peter_Nerlich", "free_by_Peter_Nerlich",
               "friends_by_Aitzol_Berasategi", "life_by_Aitzol_Berasategi", "picosdeeuropa_by_Aitzol_Berasategi",
               "seeding_by_Clements_Engelhardt", "sunset_by_Aitzol_Berasategi")  # photos (not the drawings)
MATE = ("Aqua", "Blinds", "Dune", "FreshFlower", "Garden", "GreenMeadow", "LadyBird", "RainDrops", "Storm", "TwoWings",
        "Wood", "YellowFlower")
PLASMA = ("BytheWater", "ColdRipple", "EveningGlow", "FallenLeaf", "Kite", "MilkyWay", "OneStandsOut", "Path",
          "Canopee")
LARGE = 0.10  # an anomaly covering more than this share of the pixels is "large"
SIDES = (80, 120, 200, 320, 512, 720, 1024)  # the long sides of the photos' random variants
EXAMPLE_SIZES = ((64, 80), (96, 120), (128, 160), (192, 240), (384, 480), (512, 640))  # the 256x320 examples resized


# --- the photos --------------------------------------------------------------------------------


def rgb_picture(array) -> Image.Image:
    """Any image array (grey, RGBA, float) as an 8-bit RGB picture."""
    a = np.asarray(array)
    if a.dtype != np.uint8:
        a = (255 * (a - a.min()) / max(1e-9, float(a.max() - a.min()))).astype(np.uint8)
    if a.ndim == 2:
        a = np.stack([a] * 3, axis=-1)
    return Image.fromarray(np.ascontiguousarray(a[..., :3]))


def photo_sources(backgrounds: Path, wallpapers: Path) -> dict:
    """``{name: () -> PIL RGB image}`` of every photo found offline."""
    import matplotlib.cbook
    import skimage.data
    from sklearn.datasets import load_sample_image

    found = {f"skimage-{n}": (lambda n=n: rgb_picture(getattr(skimage.data, n)())) for n in SKIMAGE}
    found["skimage-stereo_motorcycle"] = lambda: rgb_picture(skimage.data.stereo_motorcycle()[0])
    for name in ("china.jpg", "flower.jpg"):
        found[f"sklearn-{name}"] = lambda name=name: rgb_picture(load_sample_image(name))
    found["matplotlib-grace_hopper"] = lambda: Image.open(matplotlib.cbook.get_sample_data("grace_hopper.jpg"))
    files = [(f"bg-{n}", backgrounds / f"{n}.jpg") for n in BACKGROUNDS]
    files += [(f"mate-{n}", backgrounds / "mate" / "nature" / f"{n}.jpg") for n in MATE]
    for n in PLASMA:  # each wallpaper's smallest rendition
        folder = wallpapers / n / "contents" / "images"
        sizes = sorted(folder.glob("*"), key=lambda f: f.stat().st_size) if folder.is_dir() else []
        files += [(f"plasma-{n}", sizes[0])] if sizes else []
    for name, path in files:
        if path.is_file():
            found[name] = lambda path=path: smaller(Image.open(path).convert("RGB"))
    return found


def smaller(picture: Image.Image, side: int = 1600) -> Image.Image:
    """A wallpaper (up to 4K) with its long side cut to ``side`` first: the variants are at most 1024."""
    picture.thumbnail((side, side), Image.LANCZOS)
    return picture


def variants(picture: Image.Image, rng: np.random.Generator, n: int) -> list[Image.Image]:
    """The picture and ``n - 1`` random variants (crop, rescale, blur, levels, noise, JPEG)."""
    out = [picture]
    width, height = picture.size
    for _ in range(n - 1):
        share = rng.uniform(0.4, 1.0)
        cw, ch = int(width * share), int(min(height, width * share * rng.uniform(0.6, 1.0)))
        x, y = int(rng.integers(0, width - cw + 1)), int(rng.integers(0, height - ch + 1))
        v = picture.crop((x, y, x + cw, y + ch))
        scale = int(rng.choice(SIDES)) / max(v.size)
        v = v.resize((max(8, int(v.width * scale)), max(8, int(v.height * scale))), Image.BICUBIC)
        if rng.random() < 0.3:
            v = v.filter(ImageFilter.GaussianBlur(rng.uniform(0.5, 2.0)))
        a = np.asarray(v).astype(np.float32)
        if rng.random() < 0.5:
            a = (a - 128) * rng.uniform(0.7, 1.3) + 128 + rng.uniform(-25, 25)
        if rng.random() < 0.4:
            a = a + rng.normal(0, rng.uniform(2, 10), a.shape)
        v = Image.fromarray(np.clip(a, 0, 255).astype(np.uint8))
        if rng.random() < 0.6:
            buffer = io.BytesIO()
            v.save(buffer, "JPEG", quality=int(rng.integers(30, 96)))
            v = Image.open(io.BytesIO(buffer.getvalue())).convert("RGB")
        out.append(v)
    return out


def faded_variants(picture: Image.Image, rng: np.random.Generator, n: int) -> list[Image.Image]:
    """``n`` variants that are, in turn, darkened (gamma 1.8 to 3.5), nearly colourless (saturation
    0 to 0.35) and washed out (contrast 0.3 to 0.6): kinds of photo the package photos have few of."""
    out = []
    for k in range(n):
        a = np.asarray(variants(picture, rng, 2)[1]).astype(np.float32) / 255
        if k % 3 == 0:
            a = a ** rng.uniform(1.8, 3.5)
        elif k % 3 == 1:
            gray = a.mean(axis=2, keepdims=True)
            a = gray + rng.uniform(0.0, 0.35) * (a - gray)
        else:
            c = rng.uniform(0.3, 0.6)
            a = 1 - c * (1 - a) if rng.random() < 0.5 else a * c + rng.uniform(0, 0.2)
        out.append(Image.fromarray(np.clip(a * 255, 0, 255).astype(np.uint8)))
    return out


def as_tensor(picture: Image.Image) -> torch.Tensor:
    return torch.from_numpy(np.asarray(picture.convert("RGB")).copy()).permute(2, 0, 1).float() / 255


# --- the world scenes --------------------------------------------------------------------------


def world_items(root: Path, source: str):
    """``(tensor loader, record)`` per non-training scene of a world or novel root (and each OOD
    scene's clean twin), with its kind, size and the share of its pixels that are anomalous."""
    manifest = next(root / n for n in ("world.json", "novel.json") if (root / n).is_file())
    data = json.loads(manifest.read_text())
    h, w = data["size"]
    for record in data["images"]:
        scene = record["scene"]
        if scene.endswith("train"):
            continue
        share = sum(o.get("pixels", 0) for o in record.get("objects", [])) / (h * w)
        kind = "novel" if source == "novel" and share > 0 else "anomalous" if share > 0 else "clean"
        path = root / "RUGD_frames-with-annotations" / scene / record["file"]
        yield path, {"source": source, "kind": kind, "scene": scene, "size": f"{h}x{w}", "share": share,
                     "path": str(path)}
        twin = root / "RUGD_clean-twins" / scene / record["file"]
        if twin.is_file():
            yield twin, {"source": source, "kind": "twin", "scene": scene, "size": f"{h}x{w}", "share": 0.0,
                         "path": str(twin)}


_DENOISER = None


def _load(model: str, threads: int) -> None:
    global _DENOISER
    torch.set_num_threads(threads)
    _DENOISER = load_model(model)


def _measure(item) -> tuple:
    load, record = item
    image = load_image(load) if isinstance(load, Path) else load
    ratios, colours, gray, small = domain.image_measures(image, _DENOISER, SETTINGS)
    return ratios, colours, gray, as_bytes(small), record


def as_bytes(image: torch.Tensor) -> np.ndarray:
    """(3, h, w) in [0, 1] -> uint8 (3, h, w): the model-size image, kept for the net."""
    return (image * 255).round().clamp(0, 255).to(torch.uint8).numpy()


SETTINGS = domain.DomainCalibration(domain.DEFAULT_TIMESTEPS, np.zeros(len(domain.DEFAULT_TIMESTEPS)),
                                    np.ones(len(domain.DEFAULT_TIMESTEPS)), 0.0)  # the statistic's settings


def measure(items, model: str, workers: int, threads: int) -> dict:
    """Each ``(loader, record)`` item's ``ratios`` (N, T, R, C), ``colours`` (N, 6, R, C), ``gray``
    (N,), ``small`` (N, 3, h, w) uint8 (the model-size image), ``records`` and ``images`` (the
    loaders: a path or a (3, H, W) tensor), measured by ``workers`` processes."""
    items = list(items)
    if workers > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers, _load, (model, threads)) as pool:
            rows = pool.map(_measure, items, chunksize=4)
    else:
        _load(model, threads)
        rows = [_measure(item) for item in items]
    ratios, colours, gray, small, records = zip(*rows)
    return {"ratios": np.stack(ratios), "colours": np.stack(colours), "gray": np.array(gray), "small": np.stack(small),
            "records": list(records), "images": [load for load, _ in items]}


def photo_items(sources: dict, n: int, seed: int):
    """Each photo of ``{name: () -> PIL image}`` and its ``n - 1`` variants, as ``(tensor, record)``."""
    rng = np.random.default_rng(seed)
    for name in sorted(sources):
        for k, v in enumerate(variants(sources[name](), rng, n)):
            yield as_tensor(v), {"source": "photo", "kind": "photo", "scene": name, "size": f"{v.height}x{v.width}",
                                 "share": 1.0, "path": f"{name}#{k}"}


def folder_photos(*folders: Path | None) -> dict:
    """``{name: () -> PIL RGB image}`` of the image files in ``folders``."""
    files = sorted(f for folder in folders if folder for f in folder.iterdir()
                   if f.suffix.lower() in (".jpg", ".jpeg", ".png"))
    return {f.stem: (lambda f=f: smaller(Image.open(f).convert("RGB"))) for f in files}


def net_photos(sources: dict, size: tuple[int, int], n: int, faded: int, seed: int) -> np.ndarray:
    """The net's photo samples: each photo in ``n`` random and ``faded`` faded variants at the
    model's ``size``, uint8 ``(N, 3, h, w)``."""
    rng = np.random.default_rng(seed)
    out = []
    for name in sorted(sources):
        picture = sources[name]()
        for v in variants(picture, rng, n) + faded_variants(picture, rng, faded):
            out.append(as_bytes(domain.model_input(as_tensor(v), size)))
    return np.stack(out)


def composites(world: torch.Tensor, photos: torch.Tensor, n: int, generator: torch.Generator
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` composites of a random world scene and photo (images ``(N, 3, h, w)`` in [0, 1]): a
    random rectangle (a quarter to all of each side) of one pasted over the other, and its mask
    ``(n, 1, h, w)``, 1 where the photo shows."""
    h, w = world.shape[-2:]
    scenes = world[torch.randint(len(world), (n,), generator=generator)]
    pictures = photos[torch.randint(len(photos), (n,), generator=generator)]
    mask = torch.zeros(n, 1, h, w)
    for k in range(n):
        rh, rw = (int(torch.randint(max(1, side // 4), side + 1, (1,), generator=generator)) for side in (h, w))
        top = int(torch.randint(0, h - rh + 1, (1,), generator=generator))
        left = int(torch.randint(0, w - rw + 1, (1,), generator=generator))
        mask[k, :, top:top + rh, left:left + rw] = 1
        if torch.rand(1, generator=generator) < 0.5:  # the world pasted over the photo
            mask[k] = 1 - mask[k]
    return mask * pictures + (1 - mask) * scenes, mask


def cell_loss(net: DomainNet, images: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The per-location loss on composites: each grid cell that is mostly photo (share above 3/4)
    or mostly world (below 1/4) labelled so; the cells between are left out."""
    cells = net.location_logits(to_model_range(images))
    share = torch.nn.functional.adaptive_avg_pool2d(mask, cells.shape[-2:])[:, 0]
    clear = (share < 0.25) | (share > 0.75)
    return torch.nn.functional.binary_cross_entropy_with_logits(cells[clear], (share[clear] > 0.5).float())


def fit(net: DomainNet, x: torch.Tensor, y: torch.Tensor, epochs: int, batch: int, rate: float, batch_loss,
        name: str) -> DomainNet:
    """Fit ``net`` on uint8 images ``x`` ``(N, 3, h, w)`` with labels ``y`` ``(N,)`` (world 0, photo
    1): AdamW with a one-cycle rate, shuffled batches, each image mirrored at random;
    ``batch_loss(net, images in [0, 1], labels)`` gives a batch's loss."""
    optimiser = torch.optim.AdamW(net.parameters(), rate, weight_decay=1e-3)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, rate, total_steps=epochs * math.ceil(len(x) / batch))
    for epoch in range(epochs):
        net.train()
        order, total = torch.randperm(len(x)), 0.0
        for start in range(0, len(x), batch):
            chosen = order[start:start + batch]
            images = x[chosen].float() / 255
            mirrored = torch.rand(len(chosen)) < 0.5
            images[mirrored] = images[mirrored].flip(-1)
            loss = batch_loss(net, images, y[chosen])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item() * len(chosen)
        print(f"{name} epoch {epoch + 1}/{epochs}: loss {total / len(x):.4f}", flush=True)
    return net.eval()


def labels(world: int, photos: int) -> torch.Tensor:
    """``world`` zeros, then ``photos`` ones."""
    return torch.cat([torch.zeros(world), torch.ones(photos)])


def train_net(world: np.ndarray, photos: np.ndarray, epochs: int, seed: int, keep: float, composite: float = 0.5,
              batch: int = 64, rate: float = 2e-3) -> DomainNet:
    """A domain net fitted on uint8 model-size images ``(N, 3, h, w)``, world scenes against photos
    (the classes weighted equal; each image mirrored at random). With ``composite`` > 0, each batch
    also holds that share of composites (a photo over part of a scene, or a scene over part of a
    photo) whose grid cells are labelled one by one, so that a cell judges what it sees rather
    than its surroundings."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    world_x, photo_x = torch.from_numpy(world).float() / 255, torch.from_numpy(photos).float() / 255
    loss_of = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(len(world) / len(photos)))

    def batch_loss(net: DomainNet, images: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        loss = loss_of(net(to_model_range(images)), y)
        if composite > 0:
            loss = loss + cell_loss(net, *composites(world_x, photo_x, max(1, round(composite * len(y))), generator))
        return loss

    return fit(DomainNet(keep=keep), torch.cat([torch.from_numpy(world), torch.from_numpy(photos)]),
               labels(len(world), len(photos)), epochs, batch, rate, batch_loss, "domain net")


@torch.no_grad()
def net_logits(net: torch.nn.Module, small: np.ndarray) -> np.ndarray:
    """The net's log-odds ``(N,)`` of uint8 model-size images ``(N, 3, h, w)``."""
    x = to_model_range(torch.from_numpy(small).float() / 255)
    return torch.cat([net(x[i:i + 256]) for i in range(0, len(x), 256)]).double().numpy()


# --- the detail net ----------------------------------------------------------------------------


def detail_crops(image: torch.Tensor, n: int, rng: np.random.Generator, side: int = DETAIL_SIDE) -> torch.Tensor:
    """``n`` random ``side x side`` crops, uint8 ``(n, 3, side, side)``, of what the detail net reads
    of a (3, H, W) image in [0, 1]."""
    x = detail_input(image, side=side)
    h, w = x.shape[-2:]
    tops, lefts = rng.integers(0, h - side + 1, n), rng.integers(0, w - side + 1, n)
    return torch.stack([torch.from_numpy(as_bytes(x[:, t:t + side, left:left + side])) for t, left in zip(tops, lefts)])


def rescaled(image: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """A (3, H, W) image in [0, 1] resized to a random long side of SIDES (aspect kept), by PIL's
    bicubic or an antialiased bilinear at random: how a user's tool may have resized a scene."""
    scale = int(rng.choice(SIDES)) / max(image.shape[-2:])
    size = (max(8, round(image.shape[-2] * scale)), max(8, round(image.shape[-1] * scale)))
    if rng.random() < 0.5:
        return resize(image, size)
    picture = Image.fromarray(as_bytes(image).transpose(1, 2, 0)).resize(size[::-1], Image.BICUBIC)
    return as_tensor(picture)


def detail_training_crops(scenes: list[Path], sources: dict, crops: int, n: int, faded: int, seed: int
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """The detail net's samples, uint8 ``(N, 3, s, s)``: ``crops`` crops of each world scene as it
    is rendered and as many of it :func:`rescaled` (a world scene is the world at any size, however
    it was resized), and ``crops // 2`` of each of the ``n`` random and ``faded`` faded variants of
    each photo of ``sources``."""
    rng, picked = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    world = []
    for path in scenes:
        image = load_image(path)
        world += [detail_crops(image, crops, picked), detail_crops(rescaled(image, rng), crops, picked)]
    world = torch.cat(world)
    photos = []
    for name in sorted(sources):
        picture = sources[name]()
        photos += [detail_crops(as_tensor(v), max(1, crops // 2), picked)
                   for v in variants(picture, rng, n) + faded_variants(picture, rng, faded)]
    return world, torch.cat(photos)


def train_detail_net(world: torch.Tensor, photos: torch.Tensor, epochs: int, seed: int, keep: float,
                     batch: int = 128, rate: float = 2e-3) -> DomainNet:
    """A detail net fitted on uint8 crops ``(N, 3, s, s)``, every location of a crop labelled as its
    image (world 0, photo 1; the classes weighted equal; each crop mirrored at random)."""
    torch.manual_seed(seed)
    balance = torch.tensor(len(world) / len(photos))

    def batch_loss(net: DomainNet, images: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        cells = net.location_logits(to_model_range(images))
        return torch.nn.functional.binary_cross_entropy_with_logits(cells, y[:, None, None].expand_as(cells),
                                                                    pos_weight=balance)

    return fit(DomainNet(DETAIL_CHANNELS, keep, DETAIL_STRIDES), torch.cat([world, photos]),
               labels(len(world), len(photos)), epochs, batch, rate, batch_loss, "detail net")


def detail_logits(nets: torch.nn.Module | None, images: list) -> np.ndarray:
    """The detail nets' log-odds ``(N,)`` of images (paths or (3, H, W) tensors in [0, 1]); zeros
    without nets."""
    if nets is None:
        return np.zeros(len(images))
    return np.array([net_logit(nets, detail_input(load_image(i) if isinstance(i, Path) else i))
                     for i in images])


def features_of(measured: dict, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """The image summaries ``(N, F)`` of measured items."""
    return np.stack([domain.image_features(r, c, g, mean, std)
                     for r, c, g in zip(measured["ratios"], measured["colours"], measured["gray"])])


def logistic(C: float):
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    return make_pipeline(StandardScaler(), LogisticRegression(C=C, max_iter=5000))


# --- the figures -------------------------------------------------------------------------------


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """The Wilson score 95 % interval of the rate k / n."""
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(0.0, centre - half), 4), round(min(1.0, centre + half), 4)]


def rate(flags: np.ndarray) -> dict:
    k, n = int(np.sum(flags)), int(len(flags))
    return {"k": k, "n": n, "rate": round(k / max(1, n), 4), "interval95": wilson(k, n)}


def report(out: np.ndarray, scores: np.ndarray, records: list[dict]) -> dict:
    """Rates of out-of-domain verdicts ``out`` (N,) on every group of ``records``."""
    out = np.asarray(out)
    kind = np.array([r["kind"] for r in records])
    source = np.array([r["source"] for r in records])
    size = np.array([r["size"] for r in records])
    share = np.array([r["share"] for r in records])
    world = np.isin(source, ("world", "novel"))
    large = world & (kind == "anomalous") & (share > LARGE)
    groups = {"photos out": source == "photo", "world scenes flagged (all)": world,
              "world scenes flagged (large anomalies aside)": world & ~large,
              "clean scenes flagged": world & (kind == "clean"), "clean twins flagged": world & (kind == "twin"),
              "anomalous scenes flagged (anomaly <= 10 %)": world & (kind == "anomalous") & (share <= LARGE),
              "large-anomaly scenes flagged (> 10 %)": large,
              "novel-anomaly scenes flagged": world & (kind == "novel"), "examples flagged": source == "example",
              "examples resized flagged": source == "example-resized"}
    figures = {name: rate(out[m]) for name, m in groups.items() if m.any()}
    figures["world flagged by size"] = {s: rate(out[world & (size == s)])
                                        for s in sorted(set(size[world]), key=lambda s: int(s.split("x")[0]))}
    missed = Counter(r["scene"] for r, o in zip(records, out) if r["source"] == "photo" and not o)
    figures["photos with a use missed"] = dict(sorted(missed.items()))
    figures["photos missed"] = sorted(r["path"] for r, o in zip(records, out) if r["source"] == "photo" and not o)
    figures["world scenes flagged"] = [{"path": r["path"], "kind": r["kind"], "share": round(r["share"], 3),
                                        "score": round(float(s), 3)}
                                       for r, s, o in zip(records, scores, out) if r["source"] != "photo" and o]
    return figures


def add_test_part_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments that build and measure the test part (:func:`items_of_test_part`), shared with
    ``experiments/domain_compare.py``: the same values give the same items."""
    parser.add_argument("--model", default="default")
    parser.add_argument("--test", nargs="*", default=[], help="world roots of the test part")
    parser.add_argument("--novel", nargs="*", default=[], help="novel-anomaly roots of the test part")
    parser.add_argument("--test-photos", type=Path, help="a folder of photos for the test part")
    parser.add_argument("--variants", type=int, default=6, help="uses of each photo (itself and random variants)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="at most this many scenes of each world root")
    parser.add_argument("--workers", type=int, default=1, help="processes measuring the images")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")


def verdicts(calibration: domain.DomainCalibration, measured: dict) -> tuple[np.ndarray, np.ndarray]:
    """The out-of-domain verdicts and scores ``(N,)`` of measured items under ``calibration``."""
    features = features_of(measured, calibration.ratio_mean, calibration.ratio_std)
    nets = net_logits(calibration.net, measured["small"]) if calibration.net is not None else 0.0
    scores = calibration.score(calibration.logit(features), nets, detail_logits(calibration.detail, measured["images"]))
    return (scores > calibration.threshold) | (measured["gray"] > calibration.gray_limit), scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_test_part_arguments(parser)
    parser.add_argument("--tune", nargs="+", required=True, help="world roots the two models are fitted on")
    parser.add_argument("--tune-novel", nargs="*", default=[], help="novel-anomaly roots of the tune part")
    parser.add_argument("--tune-photos", nargs="*", type=Path, default=[], help="folders of more tune photos")
    parser.add_argument("--calibrate", nargs="+", required=True,
                        help="world roots that set the score's weights and the threshold")
    parser.add_argument("--calibrate-novel", nargs="*", default=[], help="novel-anomaly roots of the calibrate part")
    parser.add_argument("--validation-photos", nargs="*", type=Path, default=[],
                        help="folders of photos scored with the calibrate part (none fitted)")
    parser.add_argument("--backgrounds", type=Path, default=Path("/usr/share/backgrounds"))
    parser.add_argument("--wallpapers", type=Path, default=Path("/usr/share/wallpapers"))
    parser.add_argument("--fit-share", type=float, default=0.6, help="share of the tune world-val scenes "
                                                                     "whose patches give the ratios' moments")
    parser.add_argument("--C", type=float, default=0.1, help="the logistic model's inverse regularisation")
    parser.add_argument("--net-variants", type=int, default=40, help="random variants of each tune photo for the net")
    parser.add_argument("--net-faded", type=int, default=9, help="dark, faded or colourless variants for the net")
    parser.add_argument("--net-epochs", type=int, default=16)
    parser.add_argument("--net-keep", type=float, default=0.75,
                        help="a net's score: the mean of this share of its lowest location log-odds")
    parser.add_argument("--net-composites", type=float, default=0.5,
                        help="composites per batch (a share of its images) whose cells the net learns one by one")
    parser.add_argument("--nets", type=int, default=3, help="nets averaged (fitted alike, seeds seed, seed + 1, ...)")
    parser.add_argument("--net-share", type=float, default=0.7,
                        help="the nets' share of their and the logistic model's part of the score")
    parser.add_argument("--detail-share", type=float, default=0.5, help="the detail nets' share of the score (0: none)")
    parser.add_argument("--detail-crops", type=int, default=16,
                        help="crops of each tune scene for the detail net (half as many of each photo variant)")
    parser.add_argument("--detail-variants", type=int, default=20, help="random variants of each tune photo for it")
    parser.add_argument("--detail-faded", type=int, default=6, help="dark, faded or colourless variants for it")
    parser.add_argument("--detail-epochs", type=int, default=6)
    parser.add_argument("--threshold-quantile", type=float, default=0.998,
                        help="threshold: this quantile of the scores of the calibrate scenes without anomalies")
    parser.add_argument("--world-rate", type=float, default=None,
                        help="threshold: at least the score above which this share of all calibrate world scenes lie "
                             "(by default not used)")
    parser.add_argument("--patch-quantile", type=float, default=0.99,
                        help="a patch is unlike the world above this quantile of the tune clean scenes' patches")
    parser.add_argument("--gray-limit", type=float, default=0.5,
                        help="out of domain where more than this share of the pixels has no colour")
    parser.add_argument("--out", type=Path, help="write the calibration here (domain.json; the net beside it)")
    parser.add_argument("--report", type=Path, help="write the figures here (JSON)")
    args = parser.parse_args()
    started = time.perf_counter()
    size = tuple(load_model(args.model).image_size)

    # tune: the ratio moments, the logistic model, the net
    tune_photos = photo_sources(args.backgrounds, args.wallpapers) | folder_photos(*args.tune_photos)
    tune_items = world_scenes(args.tune, args.tune_novel, args.limit)
    tune = measure(tune_items + list(photo_items(tune_photos, args.variants, args.seed)), args.model, args.workers,
                   args.threads)
    records = tune["records"]
    source = np.array([r["source"] for r in records])
    rng = np.random.default_rng(args.seed)
    fitted = np.array([r["scene"] == "world-val" and r["source"] == "world" for r in records]) \
        & (rng.random(len(records)) < args.fit_share)
    mean, std = domain.ratio_moments(tune["ratios"][fitted])
    foreign = (source == "photo").astype(int)
    model = logistic(args.C).fit(features_of(tune, mean, std), foreign)
    scaler, fit = model[0], model[-1]
    clean = np.array([r["kind"] in ("clean", "twin") for r in records])
    patch_limit = float(np.quantile(domain.patch_scores(tune["ratios"][clean & ~fitted], mean, std),
                                    args.patch_quantile))
    torch.set_num_threads(max(1, args.workers * args.threads))
    photos = net_photos(tune_photos, size, args.net_variants, args.net_faded, args.seed)
    net = DomainNets([train_net(tune["small"][source != "photo"], photos, args.net_epochs, args.seed + k, args.net_keep,
                                args.net_composites) for k in range(args.nets)])
    detail, crops = None, (torch.zeros(0), torch.zeros(0))
    if args.detail_share > 0:
        crops = detail_training_crops([path for path, _ in tune_items], tune_photos, args.detail_crops,
                                      args.detail_variants, args.detail_faded, args.seed)
        detail = DomainNets([train_detail_net(*crops, args.detail_epochs, args.seed, args.net_keep)])
    calibration = domain.DomainCalibration(domain.DEFAULT_TIMESTEPS, mean, std, 0.0, fit.coef_[0],
                                           float(fit.intercept_[0]), scaler.mean_, scaler.scale_, patch_limit,
                                           gray_limit=args.gray_limit, model=args.model, image_size=size,
                                           net_file=NET_NAME, net=net, detail_file=DETAIL_NAME if detail else None,
                                           detail=detail)

    # calibrate: the weights of the three log-odds and the threshold
    validation = folder_photos(*args.validation_photos)
    held_items = world_scenes(args.calibrate, args.calibrate_novel, args.limit)
    held = measure(held_items + list(photo_items(validation, args.variants, args.seed + 1)), args.model, args.workers,
                   args.threads)
    cues = np.stack([calibration.logit(features_of(held, mean, std)), net_logits(net, held["small"]),
                     detail_logits(detail, held["images"])])  # (3, N)
    held_clean = np.array([r["kind"] in ("clean", "twin") for r in held["records"]])
    held_world = np.array([r["source"] in ("world", "novel") for r in held["records"]])
    held_gray = held["gray"] > args.gray_limit
    detail_share = args.detail_share if detail is not None else 0.0

    def weighed(share: float, detail_share: float) -> tuple[np.ndarray, float, np.ndarray]:
        """The weights (3,), threshold and scores of the calibrate part with these shares."""
        weights = cue_weights(cues, held_clean, share, detail_share)
        scores = weights @ cues
        return weights, threshold_of(scores, held_clean, held_world, args.threshold_quantile, args.world_rate), scores

    def rates(share: float, detail_share: float) -> dict:
        *_, limit, scores = weighed(share, detail_share)  # each with its own threshold: how the cues combine
        return {k: v for k, v in report((scores > limit) | held_gray, scores, held["records"]).items()
                if isinstance(v, dict) and "rate" in v}

    weights, threshold, held_scores = weighed(args.net_share, detail_share)
    calibration.feature_weight, calibration.net_weight, calibration.detail_weight = map(float, weights)
    calibration.threshold = threshold
    figures = {"threshold": threshold, "feature_weight": calibration.feature_weight,
               "net_weight": calibration.net_weight, "detail_weight": calibration.detail_weight,
               "patch_limit": patch_limit,
               "calibrate": report((held_scores > threshold) | held_gray, held_scores, held["records"])}
    shares = (0.0, 0.3, 0.5, 0.7, 1.0)
    figures["calibrate by the nets' share"] = {str(share): rates(share, detail_share) for share in shares}
    if detail is not None:
        figures["calibrate by the detail share"] = {str(d): rates(args.net_share, d) for d in shares}

    # test
    items, test_photos = items_of_test_part(args.test, args.novel, args.test_photos, args.variants, args.seed,
                                            args.limit)
    test = measure(items, args.model, args.workers, args.threads)
    figures["test"] = report(*verdicts(calibration, test), test["records"])
    figures["photos"] = {"tune": sorted(tune_photos), "validation": sorted(validation), "test": sorted(test_photos)}
    figures["seconds"] = round(time.perf_counter() - started, 1)
    summary = {part: {k: v for k, v in figures[part].items() if isinstance(v, dict) and "rate" in v}
               for part in ("calibrate", "test")}
    print(json.dumps({"threshold": threshold, **summary}, indent=1))
    command = "python experiments/domain_calibration.py " + " ".join(sys.argv[1:])
    if args.report:
        args.report.write_text(json.dumps({"made_by": command, **figures}, indent=1) + "\n")
    if args.out:
        calibration.info = {"made_by": command,
                            "fit": f"ratio moments: {int(fitted.sum())} world-val scenes of the tune roots; logistic "
                                   f"model (C {args.C}) and domain net: {int((source != 'photo').sum())} tune scenes "
                                   f"against {len(tune_photos)} photos ({int(foreign.sum())} uses; the net "
                                   f"{len(photos)} variants)"
                                   + (f"; detail net: {len(crops[0])} crops of the scenes against {len(crops[1])} "
                                      f"of photo variants" if detail is not None else ""),
                            "threshold": f"{args.threshold_quantile} quantile of the scores of "
                                         f"{int(held_clean.sum())} calibrate scenes without anomalies"
                                         + (f", at least the score above which {args.world_rate} of all "
                                            f"{int(held_world.sum())} lie" if args.world_rate is not None else "")
                                         + f"; the net's share of the score {args.net_share}, the detail "
                                           f"net's {detail_share}",
                            "test": summary["test"]}
        print("wrote", calibration.save(args.out), "and the nets beside it")


def cue_weights(cues: np.ndarray, clean: np.ndarray, net_share: float, detail_share: float) -> np.ndarray:
    """The weights ``(3,)`` of the three log-odds ``cues`` ``(3, N)`` (logistic model, nets, detail
    nets): the logistic model's and the nets' sum takes ``net_share`` from the nets, then that sum and
    the detail nets take ``detail_share`` from the detail nets, each part divided by its spread over
    the ``clean`` items (mask (N,)), so that a share is a share of the score's spread."""
    first = np.array([(1 - net_share) / cues[0, clean].std(), net_share / cues[1, clean].std(), 0.0])
    if detail_share == 0:
        return first
    both = (first @ cues)[clean].std()
    return np.array([*((1 - detail_share) * first[:2] / both), detail_share / cues[2, clean].std()])


def threshold_of(scores: np.ndarray, clean: np.ndarray, world: np.ndarray, quantile: float,
                 world_rate: float | None = None) -> float:
    """The threshold on ``scores`` (N,): their ``quantile`` over the ``clean`` items, or, given a
    ``world_rate``, the higher of that and the score above which that share of the ``world`` items
    lie (masks (N,))."""
    threshold = float(np.quantile(scores[clean], quantile))
    if world_rate is None:
        return threshold
    return max(threshold, float(np.quantile(scores[world], 1 - world_rate)))


def world_scenes(roots, novel_roots, limit: int | None) -> list:
    """The items of world ``roots`` and novel-anomaly ``novel_roots``, at most ``limit`` scenes each."""
    items = [item for root in roots for item in limited(world_items(Path(root), "world"), limit)]
    return items + [item for root in novel_roots for item in limited(world_items(Path(root), "novel"), limit)]


def items_of_test_part(roots, novel_roots, photo_folder: Path | None, uses: int, seed: int,
                       limit: int | None) -> tuple[list, dict]:
    """The test part's items (world and novel scenes, the bundled examples as they are and resized
    to the other sizes of EXAMPLE_SIZES, ``uses`` uses of each photo in ``photo_folder``) and those
    photos."""
    items = world_scenes(roots, novel_roots, limit)
    examples = [p for p in sorted(EXAMPLES.glob("world-*.png")) if not p.stem.endswith(("_mask", "_twin"))]
    items += [(p, {"source": "example", "kind": "example", "scene": p.stem, "size": "", "share": 0.0,
                   "path": p.name}) for p in examples]
    items += [(resize(load_image(p), size), {"source": "example-resized", "kind": "example", "scene": p.stem,
                                             "size": "", "share": 0.0, "path": f"{p.name}@{size[0]}x{size[1]}"})
              for p in examples for size in EXAMPLE_SIZES]
    photos = folder_photos(photo_folder)
    return items + list(photo_items(photos, uses, seed + 2)), photos


def limited(items, limit: int | None):
    """At most ``limit`` scenes (each with its clean twin) of a root, evenly spaced."""
    items = list(items)
    if limit is None:
        return items
    scenes = [i for i, (_, r) in enumerate(items) if r["kind"] != "twin"]
    keep = set(scenes[k] for k in np.linspace(0, len(scenes) - 1, min(limit, len(scenes))).round().astype(int))
    kept = []
    for i, item in enumerate(items):
        if i in keep or (item[1]["kind"] == "twin" and i - 1 in keep):
            kept.append(item)
    return kept


if __name__ == "__main__":
    main()
