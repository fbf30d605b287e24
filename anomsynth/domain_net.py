"""The domain check's second cue: small convolutional nets that tell the model's world from photos.

A net reads the input at the model's size (3 x 64 x 80 for the built-in model, values in
[-1, 1]), gives a log-odds "not the world" per location of a coarse grid (an 8 x 10 grid at
64x80) and averages the lowest ``keep`` share of them: like the patch statistics, a verdict of
the image as a whole, which an anomaly covering a minority of a scene moves little. A few such
nets, fitted alike from different seeds, are averaged (:class:`DomainNets`). They are fitted on
world scenes against photos by ``experiments/domain_calibration.py`` and stored beside the model
as safetensors (``domain-net.safetensors``); ``domain.json`` names the file and its weight in the
score.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from anomsynth.errors import AnomsynthError
from anomsynth.imageio import to_model_range

NET_NAME = "domain-net.safetensors"
NET_FORMAT = "anomsynth-domain-net"
DEFAULT_CHANNELS = (16, 32, 64, 64, 64)  # the first layer keeps the full size, the next three halve it
STRIDES = (1, 2, 2, 2, 1)


def conv_block(inputs: int, outputs: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(inputs, outputs, 3, stride, 1), nn.BatchNorm2d(outputs), nn.ReLU()]


class DomainNet(nn.Module):
    """(B, 3, h, w) in [-1, 1] -> (B,) log-odds that each image is not the model's world: the mean of
    the lowest ``keep`` share of a per-location log-odds map ``(B, h / 8, w / 8)``
    (:meth:`location_logits`)."""

    def __init__(self, channels: tuple[int, ...] = DEFAULT_CHANNELS, keep: float = 1.0):
        super().__init__()
        if len(channels) != len(STRIDES):
            raise AnomsynthError(f"the domain net has {len(STRIDES)} convolution layers, got channels {channels}")
        if not 0 < keep <= 1:
            raise AnomsynthError(f"the domain net's keep share is in (0, 1], got {keep}")
        self.channels, self.keep = tuple(int(c) for c in channels), float(keep)
        layers, inputs = [], 3
        for outputs, stride in zip(self.channels, STRIDES):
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
        if not members or len({(m.channels, m.keep) for m in members}) != 1:
            raise AnomsynthError("domain nets are averaged in groups of one or more nets of one shape")
        self.members = nn.ModuleList(members)

    @property
    def channels(self) -> tuple[int, ...]:
        return self.members[0].channels

    @property
    def keep(self) -> float:
        return self.members[0].keep

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(dim=0)


@torch.no_grad()
def net_logit(nets: nn.Module, image: torch.Tensor) -> float:
    """The nets' log-odds for one image (3, h, w) in [0, 1] at the model's size."""
    nets.eval()
    return float(nets(to_model_range(image.float())[None])[0])


def save_domain_net(nets: DomainNets, path: str | Path) -> Path:
    from safetensors.torch import save_file

    path = Path(path)
    save_file({k: v.contiguous() for k, v in nets.state_dict().items()}, str(path),
              metadata={"format": NET_FORMAT, "channels": ",".join(map(str, nets.channels)), "keep": repr(nets.keep),
                        "members": str(len(nets.members))})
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
    nets = DomainNets([DomainNet(channels, float(metadata["keep"])) for _ in range(int(metadata["members"]))])
    try:
        nets.load_state_dict(state)
    except RuntimeError as error:
        raise AnomsynthError(f"domain net {path} does not fit its stated shape: {str(error).splitlines()[0]}") \
            from None
    return nets.eval()
