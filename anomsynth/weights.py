"""Which real weights are on this machine, do they load, and what do they enable?

:func:`find_weights` looks (never downloads) in

* the folder named by ``ANOMSYNTH_WEIGHTS`` (layout in :data:`EXPECTED`, e.g.
  ``DIR/authors-rugd/model-10.pt``, ``DIR/sam_vit_h_4b8939.pth``),
* explicit paths (each recognised by its name or, failing that, its tensors),
* the caches: the Hugging Face hub cache (open_clip's OpenAI ViT-B-16 is
  ``timm/vit_base_patch16_clip_224.openai``), ``~/.cache/clip`` and torch.hub's checkpoints folder.

Every file found gets a cheap check: its state dict is read (``torch.load(weights_only=True,
mmap=True)``, or a safetensors header) and its tensor names and shapes are compared with the
architecture built on the ``meta`` device (no memory, no weights). Nothing is run.

Each entry of :data:`EXPECTED` also says where the file is published (:class:`Download`: link,
size and sha256 where known, and the :data:`BUNDLES` it belongs to); :mod:`anomsynth.fetch`
downloads them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from anomsynth import weight_checks as checks
from anomsynth.errors import AnomsynthError

ENV = "ANOMSYNTH_WEIGHTS"
CLIP_HF_REPO = "timm/vit_base_patch16_clip_224.openai"


@dataclass(frozen=True)
class Download:
    """Where one file is published and how to check it.

    ``route`` is ``http`` (plain HTTPS, resumed with Range requests), ``hub`` (a Hugging Face repo
    file, fetched with huggingface_hub) or ``drive`` (a Google Drive file, fetched with gdown).
    ``url`` is the exact link a person can open; ``size_bytes`` and ``sha256`` are None where
    nobody publishes them; ``checksums`` says where the figures come from.
    """

    route: str
    url: str
    bundles: tuple[str, ...]
    size_bytes: int | None = None
    sha256: str | None = None
    checksums: str = ""
    size_note: str = ""  # what is known of the size where no figure is published
    hub_repo: str | None = None
    hub_file: str | None = None
    hub_revision: str | None = None
    drive_id: str | None = None

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("route", "url", "bundles", "size_bytes", "sha256", "checksums",
                                              "size_note", "hub_repo", "hub_file", "hub_revision", "drive_id")}


SAM_BASE = "https://dl.fbaipublicfiles.com/segment_anything/"  # segment-anything's README, "Model Checkpoints"
FEATUP_BASE = "https://marhamilresearch4.blob.core.windows.net/feature-upsampling-public/pretrained/"
CLIP_HF_FILE = "open_clip_model.safetensors"
CLIP_HF_REVISION = "977e3dd0ec55ab8da155f2fbeb6b5f54948b6e3d"
AUTHORS_RUGD_DRIVE_ID = "1AESshTkt8ezzUwYuOYWObZdGRf4HKNYt"  # cloud/files.json, "rugd_full_id_train/model-10.pt"
SAM_CHECKSUMS = ("size and sha256 not published by Meta; the values every public record of a download gives "
                 "(the 6 hex digits in the name start the file's MD5)")
# What --fetch BUNDLE downloads: everything the paper's configuration uses, or the same with the
# smallest SAM (ViT-B, 0.38 GB and 3.6 GB of memory instead of ViT-H's 2.56 GB and 6.5 GB).
BUNDLES = {"paper": ("authors-rugd", "clip", "featup-maskclip", "sam-vit-h"),
           "paper-lite": ("authors-rugd", "clip", "featup-maskclip", "sam-vit-b")}


def _bundles(key: str) -> tuple[str, ...]:
    return tuple(name for name, keys in BUNDLES.items() if key in keys)


def sam_download(name: str, size: int, sha256: str, key: str) -> Download:
    return Download("http", SAM_BASE + name, _bundles(key), size, sha256, SAM_CHECKSUMS)


@dataclass(frozen=True)
class Expected:
    """One kind of weights file: the names it has in the folder, where to get it, what it enables."""

    key: str
    what: str
    names: tuple[str, ...]  # relative to $ANOMSYNTH_WEIGHTS; the first is the one to use; may hold one "*"
    source: str
    size: str
    enables: str
    check: Callable[[Path], str]  # -> a one-line summary; raises checks.WrongFile
    download: Download | None = None  # None: not published anywhere


EXPECTED: tuple[Expected, ...] = (
    Expected("authors-rugd",
             "the authors' RUGD diffusion model (denoising-diffusion-pytorch 1.11.0 Trainer checkpoint)",
             ("authors-rugd/model-10.pt", "authors-rugd/model-*.pt"),
             "the authors' release rugd_full_id_train/model-10.pt (siddancha/anomalies-by-diffusion-synthesis, "
             "cloud/files.json)", checks.AUTHORS_SIZE,
             "--model authors-rugd:PATH (176x216): every detector row of Table I on RUGD (ours, the guidance and "
             "feature ablations)", checks.check_authors,
             Download("drive", f"https://drive.google.com/file/d/{AUTHORS_RUGD_DRIVE_ID}/view?usp=sharing",
                      _bundles("authors-rugd"), checksums="size and hash not published (cloud/files.json gives "
                      "only the link)", size_note="size not published (about 0.57 GB: a 1.11.0 Trainer checkpoint of "
                      "this architecture measures 572 MB)", drive_id=AUTHORS_RUGD_DRIVE_ID)),
    Expected("authors-rellis", "an authors'-architecture RELLIS-3D model (1.11.0 Trainer checkpoint)",
             ("authors-rellis/model-*.pt",),
             "not released by the authors (their cloud/files.json lists RUGD only): a model trained with their "
             "RELLIS-3D script (152x240)", checks.AUTHORS_SIZE,
             "--model authors-rellis:PATH (152x240): the detector rows of Table I on RELLIS-3D", checks.check_authors),
    Expected("clip", "OpenAI CLIP ViT-B/16 (open_clip ViT-B-16)",
             ("open_clip_model.safetensors", "open_clip_pytorch_model.bin", "ViT-B-16.pt"),
             f"open_clip's 'openai' weights: the Hugging Face repo {CLIP_HF_REPO} (open_clip_model.safetensors) "
             "or OpenAI's ViT-B-16.pt", "599 MB (safetensors, float32) or 351 MB (OpenAI's ViT-B-16.pt, float16)",
             "--features maskclip / clip (--weights FILE): rows Ours w/ FeatUp (maskclip), Ours w/ CLIP, "
             "GMM / nearest neighbour / normalizing flow w/ MaskCLIP + SAM", checks.check_clip,
             Download("hub", f"https://huggingface.co/{CLIP_HF_REPO}/resolve/{CLIP_HF_REVISION}/{CLIP_HF_FILE}",
                      _bundles("clip"), 598_516_980,
                      "4b8699299b1e8997753c64b052ba32031449d5d853f55a039148560ee02b820f",
                      "the hub's record of the file (Git LFS sha256) at the pinned revision",
                      hub_repo=CLIP_HF_REPO, hub_file=CLIP_HF_FILE, hub_revision=CLIP_HF_REVISION)),
    Expected("featup-maskclip", "FeatUp's JBU stack trained for MaskCLIP (no LayerNorm)",
             ("maskclip_jbu_stack_cocostuff.ckpt",),
             "FeatUp's pretrained no_norm/maskclip_jbu_stack_cocostuff.ckpt (mhamilton723/FeatUp README, torch.hub "
             "name maskclip)", "size not published (the JBU stack itself is 0.3 M parameters)",
             "--upsample jbu --jbu-checkpoint FILE with maskclip: the row Ours w/ FeatUp (without it: Ours w/o "
             "FeatUp, bilinear)", checks.check_featup,
             Download("http", FEATUP_BASE + "no_norm/maskclip_jbu_stack_cocostuff.ckpt", _bundles("featup-maskclip"),
                      checksums="size and hash not published (FeatUp's README gives only the link)",
                      size_note="size not published (the JBU stack in it has 0.3 M parameters)")),
    Expected("sam-vit-h", "SAM ViT-H (the paper's segments)", ("sam_vit_h_4b8939.pth",),
             "segment-anything's release sam_vit_h_4b8939.pth (the authors' cloud/files.json names it)", "2.56 GB",
             "--segments sam --sam-kind vit_h: the rows with + SAM and Ours (without SAM: Ours w/o SAM, or "
             "superpixels)", checks.sam_checker("vit_h"),
             sam_download("sam_vit_h_4b8939.pth", 2_564_550_879,
                          "a7bf3b02f3ebf1267aba913ff637d9a2d5c33d3173bb679e46d9f338c26f262e", "sam-vit-h")),
    Expected("sam-vit-l", "SAM ViT-L", ("sam_vit_l_0b3195.pth",), "segment-anything's release sam_vit_l_0b3195.pth",
             "1.25 GB", "--segments sam --sam-kind vit_l (between ViT-B and ViT-H)", checks.sam_checker("vit_l"),
             sam_download("sam_vit_l_0b3195.pth", 1_249_524_607,
                          "3adcc4315b642a4d2101128f611684e8734c41232a17c648ed1693702a49a622", "sam-vit-l")),
    Expected("sam-vit-b", "SAM ViT-B (the cheapest SAM)", ("sam_vit_b_01ec64.pth",),
             "segment-anything's release sam_vit_b_01ec64.pth", "375 MB",
             "--segments sam --sam-kind vit_b: the + SAM rows with the smallest SAM (the paper used ViT-H)",
             checks.sam_checker("vit_b"),
             sam_download("sam_vit_b_01ec64.pth", 375_042_383,
                          "ec2df62732614e57411cdcf32a23ffdf28910380d03139ee0f4fcbe91eb8c912", "sam-vit-b")),
)
BY_KEY = {e.key: e for e in EXPECTED}


@dataclass
class WeightItem:
    """One expected file: ``status`` is ``ok`` (found, its tensors fit), ``wrong`` (found, does not
    fit: ``detail`` says why) or ``missing``; ``expected`` names the file to bring and where."""

    key: str
    what: str
    status: str
    path: str | None
    size_bytes: int | None
    detail: str
    enables: str
    expected: str
    found_in: str = ""  # "$ANOMSYNTH_WEIGHTS", "path", "Hugging Face cache", ...

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("key", "what", "status", "path", "size_bytes", "detail", "enables",
                                              "expected", "found_in")}


@dataclass
class WeightsInventory:
    items: list[WeightItem]
    folder: str | None = None
    extra: list[WeightItem] = field(default_factory=list)  # explicit paths matching nothing expected

    def get(self, key: str) -> WeightItem:
        return next(item for item in self.items if item.key == key)

    def first_ok(self, *keys: str) -> WeightItem | None:
        return next((self.get(k) for k in keys if self.get(k).ok), None)

    @property
    def paper_model_spec(self) -> str | None:
        """``authors-rugd:PATH`` (else ``authors-rellis:PATH``) when that checkpoint loads."""
        item = self.first_ok("authors-rugd", "authors-rellis")
        return None if item is None else f"{item.key}:{item.path}"

    @property
    def paper_ready(self) -> bool:
        """The paper's configuration can run: an authors' model, CLIP ViT-B/16 and a SAM."""
        return not self.paper_needs()

    def paper_needs(self) -> list[str]:
        """What the paper's configuration still lacks, one line each (empty: ready)."""
        needs = []
        if self.paper_model_spec is None:
            needs.append(self.get("authors-rugd").expected)
        if not self.get("clip").ok:
            needs.append(self.get("clip").expected)
        if self.first_ok("sam-vit-h", "sam-vit-l", "sam-vit-b") is None:
            needs.append(self.get("sam-vit-h").expected)
        return needs

    def paper_analysis(self) -> dict:
        """AnalyzerConfig fields of the paper's analysis with the weights found (MaskCLIP, SAM, and
        FeatUp's JBU when present, else bilinear as in the row Ours w/o FeatUp)."""
        clip, jbu = self.get("clip"), self.get("featup-maskclip")
        sam = self.first_ok("sam-vit-h", "sam-vit-l", "sam-vit-b")
        out = {"features": "maskclip", "weights": clip.path if clip.ok else None,
               "upsample": "jbu" if jbu.ok else "bilinear", "jbu_checkpoint": jbu.path if jbu.ok else None,
               "segments": "sam" if sam else "superpixel"}
        if sam:
            out.update(sam_checkpoint=sam.path, sam_kind=sam.key.replace("sam-", "").replace("-", "_"))
        return out

    def to_dict(self) -> dict:
        return {"folder": self.folder, "paper_ready": self.paper_ready, "paper_model_spec": self.paper_model_spec,
                "paper_needs": self.paper_needs(),
                "paper_analysis": self.paper_analysis() if self.paper_ready else None,
                "items": [i.to_dict() for i in self.items], "extra": [i.to_dict() for i in self.extra],
                "downloads": {e.key: e.download.to_dict() for e in EXPECTED if e.download},
                "bundles": {name: list(keys) for name, keys in BUNDLES.items()}}


def fetch_targets(name: str, table: Sequence[Expected] | None = None) -> list[Expected]:
    """The entries ``--fetch NAME`` downloads: a bundle of :data:`BUNDLES` or one entry's key."""
    table = EXPECTED if table is None else table
    by_key = {e.key: e for e in table}
    keys = BUNDLES.get(name, (name,))
    missing = [k for k in keys if k not in by_key or by_key[k].download is None]
    if missing:
        choices = ", ".join(list(BUNDLES) + [e.key for e in table if e.download])
        raise AnomsynthError(f"nothing to fetch for {name!r}: "
                             + ("not published anywhere" if name in by_key else f"choose one of {choices}"))
    return [by_key[k] for k in keys]


def expected_text(spec: Expected, folder: str | None) -> str:
    where = f"{folder}/{spec.names[0]}" if folder else f"${ENV}/{spec.names[0]}"
    return f"{spec.what}: {where} ({spec.size}; from {spec.source})"


def examine(spec: Expected, path: Path, folder: str | None, found_in: str) -> WeightItem:
    """Check one file against ``spec``."""
    size = path.stat().st_size if path.is_file() else None
    try:
        detail, status = spec.check(path), "ok"
    except checks.WrongFile as error:
        detail, status = str(error), "wrong"
    return WeightItem(spec.key, spec.what, status, str(path), size, detail, spec.enables,
                      expected_text(spec, folder), found_in)


def folder_candidates(spec: Expected, folder: Path) -> list[Path]:
    found = []
    for name in spec.names:
        found += sorted(folder.glob(name)) if "*" in name else [folder / name] if (folder / name).exists() else []
    return found


def cache_candidates(spec: Expected, environ: Mapping[str, str]) -> list[tuple[Path, str]]:
    """Files of this kind in the caches (looked at, never filled)."""
    home = Path(environ.get("HOME", str(Path.home())))
    out = []
    if spec.key == "clip":
        hub = Path(environ.get("HF_HUB_CACHE") or Path(environ.get("HF_HOME", home / ".cache/huggingface")) / "hub")
        repo = hub / ("models--" + CLIP_HF_REPO.replace("/", "--")) / "snapshots"
        for name in spec.names[:2]:
            out += [(p, "Hugging Face cache") for p in sorted(repo.glob(f"*/{name}"))]
        out += [(p, "open_clip cache") for p in [home / ".cache/clip/ViT-B-16.pt"] if p.exists()]
    torch_home = Path(environ.get("TORCH_HOME", home / ".cache/torch"))
    if spec.key == "featup-maskclip" or spec.key.startswith("sam-"):
        out += [(p, "torch.hub cache") for p in [torch_home / "hub/checkpoints" / spec.names[0]] if p.exists()]
    return out


def identify(path: Path) -> Expected | None:
    """The expected kind an explicit path is, by its name, else by its tensors."""
    for spec in EXPECTED:
        for name in spec.names:
            tail = Path(name)
            if "*" not in name and path.name == tail.name:
                return spec
            if "*" in name and path.match(name):
                return spec
    kind = checks.sniff(path)
    return BY_KEY.get(kind) if kind else None


def find_weights(environ: Mapping[str, str] | None = None, paths: Sequence[str | os.PathLike] = ()) -> WeightsInventory:
    """Every expected file, found or not (see the module's docstring)."""
    environ = os.environ if environ is None else environ
    folder = environ.get(ENV) or None
    root = Path(folder).expanduser() if folder else None
    explicit: dict[str, list[Path]] = {}
    extra = []
    for p in map(Path, paths):
        spec = identify(p) if p.exists() else None
        if spec is None:
            extra.append(WeightItem("unknown", "unrecognised file", "wrong" if p.exists() else "missing", str(p),
                                    p.stat().st_size if p.is_file() else None,
                                    "not a file this project uses" if p.exists() else "no such file", "", ""))
        else:
            explicit.setdefault(spec.key, []).append(p)
    items = []
    for spec in EXPECTED:
        candidates = [(p, "path") for p in explicit.get(spec.key, [])]
        if root is not None and root.is_dir():
            candidates += [(p, f"${ENV}") for p in folder_candidates(spec, root)]
        candidates += cache_candidates(spec, environ)
        examined = [examine(spec, p, folder, where) for p, where in candidates]
        good = [i for i in examined if i.ok]
        if good or examined:
            items.append((good or examined)[0])
        else:
            items.append(WeightItem(spec.key, spec.what, "missing", None, None,
                                    "not found" + ("" if root else f" (${ENV} is not set)"), spec.enables,
                                    expected_text(spec, folder)))
    return WeightsInventory(items, folder, extra)
