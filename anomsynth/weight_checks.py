"""Cheap checks of real weights files: tensor names and shapes against the architecture.

Each ``check_*`` reads the file's state dict (``torch.load(weights_only=True, mmap=True)``, a
safetensors header, or a TorchScript archive for OpenAI's CLIP file), builds the expected network
on the ``meta`` device (shapes only, no memory) and compares. It returns a one-line summary or
raises :class:`WrongFile` with one line saying what the file is instead. Used by
:mod:`anomsynth.weights`.
"""

from __future__ import annotations

import functools
import logging
import warnings
from pathlib import Path

import torch

from anomsynth.diffusion.ddpm_checkpoints import AUTHORS_PRESETS, prefixed

SAM_DIMS = {768: "vit_b", 1024: "vit_l", 1280: "vit_h"}
_AUTHORS = AUTHORS_PRESETS["authors-rugd"]  # both presets share the architecture; only the image size differs
AUTHORS_DIM, AUTHORS_MULTS = _AUTHORS.dim, _AUTHORS.dim_mults
AUTHORS_SIZE = ("about 0.57 GB (the release's size is not published; a 1.11.0 Trainer checkpoint of this "
                "architecture, model, EMA and Adam state, measures 572 MB)")
FEATUP_DIM = 512  # MaskCLIP's feature channels


class WrongFile(Exception):
    """The file exists but is not what its name says (the message says what it is)."""


# --- reading -----------------------------------------------------------------------------------


def read_state(path: Path):
    """The object a weights file holds (tensors mmapped where the format allows)."""
    path = Path(path)
    if not path.is_file():
        raise WrongFile(f"{path} is not a file")
    if path.suffix == ".safetensors":
        from safetensors import safe_open

        try:
            with safe_open(str(path), "pt") as handle:
                return {k: torch.empty(handle.get_slice(k).get_shape(), device="meta") for k in handle.keys()}
        except Exception as error:
            raise WrongFile(f"not a readable safetensors file ({type(error).__name__})") from None
    for mmap in (True, False):
        try:
            return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
        except Exception as error:
            first = error
    try:  # OpenAI's CLIP files are TorchScript archives
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.jit.load(str(path), map_location="cpu").state_dict()
    except Exception:
        raise WrongFile(f"not a readable torch checkpoint ({type(first).__name__}: {str(first)[:80]})") from None


def shapes(state) -> dict[str, tuple[int, ...]]:
    if not isinstance(state, dict):
        raise WrongFile(f"holds a {type(state).__name__}, not a state dict")
    return {k: tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)}


def unwrap(state) -> dict:
    for key in ("state_dict", "model", "module"):
        if isinstance(state, dict) and isinstance(state.get(key), dict) and key != "model":
            state = state[key]
    return state


def compare(found: dict[str, tuple], expected: dict[str, tuple], name: str) -> None:
    """Raise WrongFile naming the first differences between two {name: shape} maps."""
    missing = [k for k in expected if k not in found]
    unexpected = [k for k in found if k not in expected]
    wrong = [k for k in expected if k in found and found[k] != expected[k]]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        if wrong:
            k = wrong[0]
            parts.append(f"{len(wrong)} of another shape (e.g. {k} {found[k]}, expected {expected[k]})")
        raise WrongFile(f"does not fit {name}: " + ", ".join(parts) + " tensors")


def meta_shapes(build) -> dict[str, tuple[int, ...]]:
    logging.disable(logging.WARNING)
    try:
        with torch.device("meta"):
            module = build()
    finally:
        logging.disable(logging.NOTSET)
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


# --- the kinds -----------------------------------------------------------------------------------


@functools.cache
def sam_shapes(kind: str) -> dict[str, tuple[int, ...]]:
    from segment_anything import sam_model_registry

    return meta_shapes(lambda: sam_model_registry[kind](checkpoint=None))


def sam_kind_of(found: dict[str, tuple]) -> str | None:
    shape = found.get("image_encoder.patch_embed.proj.weight")
    return SAM_DIMS.get(shape[0]) if shape else None


def sam_checker(kind: str):
    def check(path: Path) -> str:
        found = shapes(unwrap(read_state(path)))
        actual = sam_kind_of(found)
        if actual and actual != kind:
            raise WrongFile(f"a SAM {actual} checkpoint, not {kind}: name it as segment-anything does")
        compare(found, sam_shapes(kind), f"SAM {kind}")
        return f"SAM {kind}: {len(found)} tensors, {sum(_numel(s) for s in found.values()) / 1e6:.1f} M parameters"

    return check


@functools.cache
def clip_shapes() -> dict[str, tuple[int, ...]]:
    import open_clip

    return meta_shapes(lambda: open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True,
                                                       device="meta"))


def check_clip(path: Path) -> str:
    found = shapes(unwrap(read_state(path)))
    expected = clip_shapes()
    if not any(k.startswith("visual.") for k in found):  # a vision tower alone
        expected = {k[len("visual."):]: v for k, v in expected.items() if k.startswith("visual.")}
    found = {k: v for k, v in found.items() if k not in ("input_resolution", "context_length", "vocab_size")}
    compare(found, expected, "open_clip ViT-B-16 (OpenAI)")
    return f"CLIP ViT-B/16: {len(found)} tensors"


def check_featup(path: Path) -> str:
    from anomsynth.analysis.upsample import JBUStack

    state = shapes(unwrap(read_state(path)))
    prefix = "upsampler." if any(k.startswith("upsampler.") for k in state) else ""
    found = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    fixup = found.get("fixup_proj.1.weight")
    if fixup is None:
        raise WrongFile("not a FeatUp JBU stack (no upsampler.fixup_proj.1.weight)")
    if fixup[0] != FEATUP_DIM:
        raise WrongFile(f"a FeatUp JBU stack for {fixup[0]}-channel features, not MaskCLIP's {FEATUP_DIM}")
    compare(found, meta_shapes(lambda: JBUStack(learned=True, feat_dim=FEATUP_DIM)), "FeatUp's JBU stack (MaskCLIP)")
    return f"FeatUp JBU stack for MaskCLIP: {len(found)} tensors"


@functools.cache
def authors_shapes() -> dict[str, tuple[int, ...]]:
    from anomsynth.diffusion.ddpm_v1_unet import UnetV1

    return meta_shapes(lambda: UnetV1(AUTHORS_DIM, AUTHORS_MULTS))


def check_authors(path: Path) -> str:
    state = read_state(path)
    if not isinstance(state, dict) or not isinstance(state.get("model"), dict):
        raise WrongFile("not a denoising-diffusion-pytorch Trainer checkpoint (no 'model' entry)")
    found = prefixed(shapes(state["model"]), "model.")
    if any(k.endswith("block1.norm.g") for k in found):
        raise WrongFile("a denoising-diffusion-pytorch 2.x Unet (its blocks normalise with RMSNorm, block1.norm.g); "
                        "the authors' presets need 1.11.0's (GroupNorm): load it as a plain .pt model")
    init = found.get("init_conv.weight")
    if init is not None and init[0] != AUTHORS_DIM:
        raise WrongFile(f"a Unet of dim {init[0]}, the authors' is {AUTHORS_DIM}")
    compare(found, authors_shapes(), "the authors' Unet (dim 64, dim_mults 1,2,4,8, 1.11.0)")
    step = state.get("step")
    return f"authors' Unet (1.11.0): {len(found)} tensors" + (f", step {step}" if step is not None else "") + (
        ", with EMA weights" if "ema" in state else "")


def sniff(path: Path) -> str | None:
    """The expected key a file of unknown name looks like, or None."""
    try:
        state = read_state(path)
    except WrongFile:
        return None
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        return "authors-rugd"
    try:
        found = shapes(unwrap(state))
    except WrongFile:
        return None
    kind = sam_kind_of(found)
    if kind:
        return "sam-" + kind.replace("_", "-")
    if any(k.endswith("fixup_proj.1.weight") for k in found):
        return "featup-maskclip"
    if any(k.endswith("conv1.weight") for k in found) and any("transformer.resblocks" in k for k in found):
        return "clip"
    return None


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for s in shape:
        n *= s
    return n
