"""CNN global descriptors: torchvision trunks with GeM or NetVLAD aggregation.

Building blocks for the ``cnn-gem`` and ``checkpoint`` encoders:

* :class:`GeM`: generalised-mean pooling ``(mean_hw x^p)^(1/p)`` with a learnable ``p`` (init 3);
* :class:`NetVLAD`: soft-assignment VLAD layer (1x1 conv to K clusters, softmax, residuals to K
  learnable centroids, intra-normalisation, final L2), written for this project;
* :class:`GlobalNet`: trunk -> aggregator -> optional linear projection -> L2 normalisation, whose
  ``state_dict`` keys are ``backbone.*``, ``aggregator.*`` and ``fc.*``;
* :class:`NetEncoder`: resizes an RGB image (long side ``image_size``), applies the ImageNet mean/std
  and returns the unit-norm descriptor as numpy.

No weights are ever downloaded. ``cnn-gem`` therefore runs with RANDOM weights (seeded) unless a
local torchvision state dict is given: no package in the registry ships torchvision ImageNet
weights for offline use (checked against the PyPI list), so random init is the default and is said
in the log. Random convolutional features still carry some layout/colour similarity, but they are a
weak baseline, not a VPR model.
"""

from __future__ import annotations

import logging
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as nnf
from torch import nn

from pipeline.errors import UserError

__all__ = [
    "BACKBONES",
    "GeM",
    "GlobalNet",
    "NetEncoder",
    "NetVLAD",
    "build_backbone",
    "build_cnn_gem",
    "build_net",
    "torch_load",
]

log = logging.getLogger(__name__)

# torchvision trunks usable here and their output channels
BACKBONES: dict[str, int] = {
    "resnet18": 512,
    "resnet34": 512,
    "resnet50": 2048,
    "resnet101": 2048,
    "resnet152": 2048,
    "vgg16": 512,
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def torch_load(path: str | Path) -> Any:
    """``torch.load(path, map_location='cpu', weights_only=True)``; any failure is a UserError."""
    p = Path(path)
    if not p.is_file():
        raise UserError(p, "checkpoint file not found")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, zipfile.BadZipFile, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(p, f"not a weights-only torch checkpoint ({first})") from None


def build_backbone(name: str) -> Any:
    """Randomly initialised torchvision trunk (no classifier): ``[B x 3 x H x W] -> [B x C x h x w]``."""
    import torchvision

    if name not in BACKBONES:
        raise UserError("backbone", f"unknown backbone '{name}' (known: {', '.join(BACKBONES)})")
    factory = getattr(torchvision.models, name)
    net = factory(weights=None)
    if name.startswith("resnet"):
        return nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4)
    return net.features[:-1]  # vgg16: drop the last max-pool, as NetVLAD does


class GeM(nn.Module):
    """Generalised-mean pooling: ``[B x C x h x w] -> [B x C]``, learnable exponent ``p``."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: Any) -> Any:
        pooled = x.clamp(min=self.eps).pow(self.p).mean(dim=(-2, -1))
        return pooled.pow(1.0 / self.p)


class NetVLAD(nn.Module):
    """NetVLAD layer: ``[B x C x h x w] -> [B x K*C]`` (unit norm).

    Local features are L2-normalised over channels, softly assigned to K clusters by a 1x1
    convolution + softmax, and their residuals to K learnable centroids are summed with those
    weights; each cluster's sum is L2-normalised (intra-normalisation), then the whole vector.
    """

    def __init__(self, num_clusters: int, dim: int) -> None:
        super().__init__()
        self.num_clusters = num_clusters
        self.dim = dim
        self.assignment = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(torch.randn(num_clusters, dim) * 0.1)

    def forward(self, x: Any) -> Any:
        b = x.shape[0]
        x = nnf.normalize(x, dim=1)
        weights = nnf.softmax(self.assignment(x).flatten(2), dim=1)  # B x K x N
        feats = x.flatten(2)  # B x C x N
        summed = weights @ feats.transpose(1, 2)  # B x K x C: sum_n a_kn x_n
        residual = summed - weights.sum(-1, keepdim=True) * self.centroids[None]
        residual = nnf.normalize(residual, dim=2)
        return nnf.normalize(residual.reshape(b, -1), dim=1)


class GlobalNet(nn.Module):
    """Trunk -> aggregator -> optional projection -> L2: ``[B x 3 x H x W] -> [B x dim]``."""

    def __init__(self, backbone: str, aggregator: str, dim: int | None = None, num_clusters: int = 64) -> None:
        super().__init__()
        self.backbone = build_backbone(backbone)
        channels = BACKBONES[backbone]
        if aggregator == "gem":
            self.aggregator: Any = GeM()
            agg_dim = channels
        elif aggregator == "netvlad":
            self.aggregator = NetVLAD(num_clusters, channels)
            agg_dim = num_clusters * channels
        else:
            raise UserError("aggregator", f"unknown aggregator '{aggregator}' (known: gem, netvlad)")
        self.fc = nn.Linear(agg_dim, dim) if dim is not None and dim != agg_dim else None
        self.out_dim = int(dim if dim is not None else agg_dim)

    def forward(self, x: Any) -> Any:
        y = self.aggregator(self.backbone(x))
        if self.fc is not None:
            y = self.fc(y)
        return nnf.normalize(y, dim=1)


def build_net(arch: str, backbone: str, dim: int | None = None, num_clusters: int = 64) -> GlobalNet:
    """Model for a checkpoint ``arch``: ``resnet-gem`` (CosPlace-style) or ``netvlad``."""
    aggregators = {"resnet-gem": "gem", "netvlad": "netvlad"}
    if arch not in aggregators:
        raise UserError("arch", f"unsupported arch '{arch}' (supported: {', '.join(aggregators)})")
    return GlobalNet(backbone, aggregators[arch], dim=dim, num_clusters=num_clusters)


def build_cnn_gem(arch: str, weights: str | Path | None = None, seed: int = 0) -> GlobalNet:
    """``cnn-gem`` encoder model: torchvision ``arch`` + GeM, output ``[C]`` (512 for resnet18).

    ``weights``: optional local torchvision state dict of ``arch`` (e.g. ImageNet weights saved
    from ``torchvision.models.resnet18(weights=...)`` on a machine that has them), loaded with
    ``torch.load(weights_only=True)``; its classifier keys are ignored. Without it the trunk is
    randomly initialised with ``seed`` and a warning says so.
    """
    if arch not in BACKBONES:
        raise UserError("descriptors.cnn_arch", f"unknown architecture '{arch}' (known: {', '.join(BACKBONES)})")
    torch.manual_seed(seed)
    net = GlobalNet(arch, "gem")
    if not weights:
        log.warning(
            "cnn-gem: %s has RANDOM weights (no ImageNet weights are available offline); "
            "give descriptors.checkpoint = a local torchvision state dict for meaningful descriptors",
            arch,
        )
        return net.eval()
    state = torch_load(weights)
    if not isinstance(state, dict):
        raise UserError(weights, "expected a torchvision state dict (a mapping of tensors)")
    state = state.get("state_dict", state)
    trunk = _torchvision_to_trunk(arch, state)
    result = net.backbone.load_state_dict(trunk, strict=False)
    if result.missing_keys:
        raise UserError(weights, f"not a {arch} state dict: {len(result.missing_keys)} trunk weights missing")
    log.info("cnn-gem: %s weights loaded from %s", arch, weights)
    return net.eval()


def _torchvision_to_trunk(arch: str, state: dict[str, Any]) -> dict[str, Any]:
    """Rename torchvision keys (``layer1.0.conv1.weight``) to the Sequential trunk's (``4.0.conv1.weight``)."""
    if not arch.startswith("resnet"):
        return {k[len("features.") :]: v for k, v in state.items() if k.startswith("features.")}
    names = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"]
    out = {}
    for key, value in state.items():
        head, _, rest = key.partition(".")
        if head in names:
            out[f"{names.index(head)}.{rest}"] = value
    return out


class NetEncoder:
    """Numpy front-end of a :class:`GlobalNet`: ``encode(rgb [H x W x 3] uint8) -> [dim] float32``."""

    def __init__(
        self,
        model: GlobalNet,
        image_size: int,
        device: str = "cpu",
        mean: tuple[float, ...] = IMAGENET_MEAN,
        std: tuple[float, ...] = IMAGENET_STD,
    ) -> None:
        from pipeline.mapping.features.extract import setup_torch, torch_device

        setup_torch()
        self.device = torch_device(device)
        self.model = model.eval().to(self.device)
        self.image_size = int(image_size)
        self.mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1).to(self.device)
        self.std = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1).to(self.device)
        self.dim = int(model.out_dim)

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        from pipeline.mapping.features.image import resize_long_side

        image = resize_long_side(np.ascontiguousarray(rgb[..., :3]), self.image_size)
        x = (
            torch.from_numpy(np.require(image, np.uint8, ["C", "W"])).to(self.device).permute(2, 0, 1)[None].float()
            / 255.0
        )
        x = (x - self.mean) / self.std
        with torch.no_grad():
            y = self.model(x)[0]
        return y.detach().cpu().numpy().astype(np.float32)
