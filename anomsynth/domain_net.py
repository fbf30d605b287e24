"""The domain check's second and third cues: small convolutional nets that tell the model's world from photos.

A net gives a log-odds "not the world" per location of a coarse grid and averages the lowest
``keep`` share of them: like the patch statistics, a verdict of the image as a whole, which an
anomaly covering a minority of a scene moves little. A few such nets, fitted alike from different
seeds, are averaged (:class:`DomainNets`). Two kinds read the input:

- the **domain nets** read it at the model's size (3 x 64 x 80 for the built-in model; an 8 x 10
  grid): the layout, colours and coarse texture of a scene;
- the **detail nets** read it at its own resolution (:func:`detail_input`: at most ``DETAIL_AREA``
  pixels; a grid of a quarter of its side): the fine texture of how an image was made, the world's
  renderer or a camera. An anomaly of the world is rendered like the rest of its scene, so a scene
  that a large anomaly covers still reads as the world here, and a photo of a meadow, whose
  colours and layout the world has, does not.

Values in [-1, 1]. They are fitted on world scenes against photos by
``experiments/domain_calibration.py`` and stored beside the model as safetensors
(``domain-net.safetensors``, ``domain-detail-net.safetensors``); ``domain.json`` names the files
and their weights in the score.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from anomsynth.errors import AnomsynthError
from anomsynth.imageio import to_model_range

NET_NAME = "domain-net.safetensors"
DETAIL_NAME = "domain-detail-net.safetensors"
NET_FORMAT = "anomsynth-domain-net"
DEFAULT_CHANNELS = (16, 32, 64, 64, 64)  # the first layer keeps the full size, the next three halve it
STRIDES = (1, 2, 2, 2, 1)
DETAIL_CHANNELS = (32, 32, 64, 64)  # the detail net: a receptive field of 17 pixels, a grid of 1/4 the side
DETAIL_STRIDES = (1, 2, 2, 1)
DETAIL_AREA = 512 * 640  # a larger input is read scaled down to this many pixels
DETAIL_SIDE = 48  # a smaller side is padded to this (the side of the detail nets' training crops)


def conv_block(inputs: int, outputs: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(inputs, outputs, 3, stride, 1), nn.BatchNorm2d(outputs), nn.ReLU()]


class DomainNet(nn.Module):
    """(B, 3, h, w) in [-1, 1] -> (B,) log-odds that each image is not the model's world: the mean of
    the lowest ``keep`` share of a per-location log-odds map ``(B, h / s, w / s)``, s the product of
    the ``strides`` (:meth:`location_logits`)."""

    def __init__(self, channels: tuple[int, ...] = DEFAULT_CHANNELS, keep: float = 1.0,
                 strides: tuple[int, ...] = STRIDES):
        super().__init__()
        if len(channels) != len(strides):
            raise AnomsynthError(f"the domain net has {len(strides)} convolution layers, got channels {channels}")
        if not 0 < keep <= 1:
            raise AnomsynthError(f"the domain net's keep share is in (0, 1], got {keep}")
        self.channels, self.keep = tuple(int(c) for c in channels), float(keep)
        self.strides = tuple(int(s) for s in strides)
        layers, inputs = [], 3
        for outputs, stride in zip(self.channels, self.strides):
            layers += conv_block(inputs, outputs, stride)
            inputs = outputs
        self.features = nn.Sequential(*layers)
        self.head = nn.Conv2d(inputs, 1, 1)

    def location_logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))[:, 0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat = self.location_logits(x).flatten(1)
        kept = max(1, round(self.keep * flat.shape[1]))
        return flat.topk(kept, dim=1, largest=False).values.mean(dim=1)


class DomainNets(nn.Module):
    """The mean log-odds ``(B,)`` of a few :class:`DomainNet` (of one shape) on (B, 3, h, w)."""

    def __init__(self, members: list[DomainNet]):
        super().__init__()
        if not members or len({(m.channels, m.keep, m.strides) for m in members}) != 1:
            raise AnomsynthError("domain nets are averaged in groups of one or more nets of one shape")
        self.members = nn.ModuleList(members)

    @property
    def channels(self) -> tuple[int, ...]:
        return self.members[0].channels

    @property
    def keep(self) -> float:
        return self.members[0].keep

    @property
    def strides(self) -> tuple[int, ...]:
        return self.members[0].strides

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(dim=0)


@torch.no_grad()
def net_logit(nets: nn.Module, image: torch.Tensor) -> float:
    """The nets' log-odds for one image (3, h, w) in [0, 1]: at the model's size for the domain
    nets, :func:`detail_input` for the detail nets."""
    nets.eval()
    return float(nets(to_model_range(image.float())[None])[0])


def detail_input(image: torch.Tensor, area: int = DETAIL_AREA, side: int = DETAIL_SIDE) -> torch.Tensor:
    """(3, H, W) in [0, 1] -> what the detail nets read: the image at its own resolution, scaled
    down (antialiased, aspect kept) where it has more than ``area`` pixels, its sides padded to at
    least ``side`` by repeating the edge."""
    h, w = image.shape[-2:]
    scale = min(1.0, math.sqrt(area / (h * w)))
    if scale < 1:
        image = F.interpolate(image[None].float(), size=(max(1, round(h * scale)), max(1, round(w * scale))),
                              mode="bilinear", antialias=True, align_corners=False)[0].clamp(0, 1)
    h, w = image.shape[-2:]
    if h < side or w < side:
        image = F.pad(image[None].float(), (0, max(0, side - w), 0, max(0, side - h)), mode="replicate")[0]
    return image


def save_domain_net(nets: DomainNets, path: str | Path) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    save_file({k: v.contiguous() for k, v in nets.state_dict().items()}, str(path),
              metadata={"format": NET_FORMAT, "channels": ",".join(map(str, nets.channels)), "keep": repr(nets.keep),
                        "strides": ",".join(map(str, nets.strides)), "members": str(len(nets.members))})
    return path


def load_domain_net(path: str | Path) -> DomainNets:
    """Nets saved by :func:`save_domain_net`; a clear error for a missing or foreign file."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise AnomsynthError(f"the domain calibration names a net {path.name} that is not in {path.parent}")
    try:
        with safe_open(str(path), "pt") as f:
            metadata = f.metadata() or {}
        state = load_file(str(path))
    except Exception as error:  # safetensors raises its own error types for a corrupt file
        raise AnomsynthError(f"cannot read domain net {path}: {error}") from None
    if metadata.get("format") != NET_FORMAT:
        raise AnomsynthError(f"{path} is not an anomsynth domain net")
    channels = tuple(int(c) for c in metadata["channels"].split(","))
    strides = tuple(int(s) for s in metadata["strides"].split(",")) if "strides" in metadata else STRIDES
    nets = DomainNets([DomainNet(channels, float(metadata["keep"]), strides) for _ in range(int(metadata["members"]))])
    try:
        nets.load_state_dict(state)
    except RuntimeError as error:
        raise AnomsynthError(f"domain net {path} does not fit its stated shape: {str(error).splitlines()[0]}") \
            from None
    return nets.eval()
