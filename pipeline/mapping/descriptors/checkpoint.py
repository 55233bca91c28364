"""User-supplied VPR checkpoints (CosPlace/MegaLoc/NetVLAD-style), loaded without unpickling code.

Checkpoint format (version 1): a file written by ``torch.save(payload, path)`` where ``payload`` is
a plain dict of strings, numbers, lists and tensors, so that it loads with
``torch.load(path, weights_only=True)`` (nothing else is ever used to read it):

================ ========== ===================================================================
key              type       meaning
================ ========== ===================================================================
``arch``         str        ``resnet-gem`` (trunk + GeM [+ linear], CosPlace-like) or ``netvlad``
                            (trunk + NetVLAD layer [+ linear])
``state_dict``   dict       weights of :class:`~pipeline.mapping.descriptors.cnn.GlobalNet`: keys
                            ``backbone.*`` (torchvision trunk as an ``nn.Sequential``),
                            ``aggregator.*`` (``p`` for GeM; ``assignment.*``, ``centroids`` for
                            NetVLAD) and ``fc.*`` when a projection is present
``dim``          int        output dimension D (a projection ``fc`` exists when D differs from the
                            aggregator's own size)
``image_size``   int        long side the images are resized to before the network, px
``backbone``     str        optional, torchvision trunk name (default ``resnet50``; see ``BACKBONES``)
``num_clusters`` int        optional, NetVLAD clusters K (default 64)
``mean``/``std`` list[3]    optional input normalisation (default ImageNet)
``format``       str        optional, ``"ulvn-vpr/1"``
================ ========== ===================================================================

Converting a published model means renaming its state-dict keys to these names once, offline, with
:func:`save_checkpoint`. DINOv2-backbone models (MegaLoc, SALAD) need a ViT trunk that torchvision
does not provide and are not supported yet: their ``arch`` is refused with a clear message.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from pipeline.errors import UserError

from .cnn import BACKBONES, IMAGENET_MEAN, IMAGENET_STD, GlobalNet, build_net, torch_load

__all__ = ["ARCHS", "FORMAT", "load_checkpoint", "save_checkpoint"]

log = logging.getLogger(__name__)

FORMAT = "ulvn-vpr/1"
ARCHS = ("resnet-gem", "netvlad")


def _field(payload: dict[str, Any], key: str, kind: type, path: Path) -> Any:
    if key not in payload:
        raise UserError(path, f"checkpoint lacks the '{key}' entry (format {FORMAT})")
    value = payload[key]
    if kind is int and isinstance(value, torch.Tensor) and value.numel() == 1:
        value = int(value.item())
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise UserError(path, f"checkpoint entry '{key}' must be a {kind.__name__}, got {type(value).__name__}")
    return value


def load_checkpoint(path: str | Path) -> tuple[GlobalNet, dict[str, Any]]:
    """Build the network of a checkpoint and load its weights (strict).

    Returns ``(model, meta)`` with ``meta = {"arch", "backbone", "dim", "image_size", "norm":
    {"mean", "std"}}``. A missing/corrupt file, a missing entry, an unknown arch or weights that do
    not fit the architecture raise :class:`~pipeline.errors.UserError`.
    """
    p = Path(path)
    payload = torch_load(p)
    if not isinstance(payload, dict):
        raise UserError(p, f"checkpoint must hold a dict (format {FORMAT}), got {type(payload).__name__}")
    arch = _field(payload, "arch", str, p)
    if arch not in ARCHS:
        raise UserError(p, f"unsupported arch '{arch}' (supported: {', '.join(ARCHS)})")
    state = _field(payload, "state_dict", dict, p)
    dim = _field(payload, "dim", int, p)
    image_size = _field(payload, "image_size", int, p)
    backbone = payload.get("backbone", "resnet50")
    if backbone not in BACKBONES:
        raise UserError(p, f"unknown backbone '{backbone}' (known: {', '.join(BACKBONES)})")
    num_clusters = int(payload.get("num_clusters", 64))
    if dim <= 0 or image_size <= 0 or num_clusters <= 0:
        raise UserError(p, "checkpoint 'dim', 'image_size' and 'num_clusters' must be positive")
    model = build_net(arch, backbone, dim=dim, num_clusters=num_clusters)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = "; ".join(lines[1:3]) if len(lines) > 1 else lines[0] if lines else "mismatch"
        raise UserError(p, f"weights do not fit arch '{arch}' with backbone '{backbone}' ({detail[:300]})") from None
    mean = tuple(float(v) for v in payload.get("mean", IMAGENET_MEAN))
    std = tuple(float(v) for v in payload.get("std", IMAGENET_STD))
    if len(mean) != 3 or len(std) != 3:
        raise UserError(p, "checkpoint 'mean' and 'std' must have 3 values")
    log.info("checkpoint %s: %s on %s, D = %d, images at %d px", p.name, arch, backbone, dim, image_size)
    meta = {
        "arch": arch,
        "backbone": backbone,
        "dim": dim,
        "image_size": image_size,
        "norm": {"mean": mean, "std": std},
    }
    return model.eval(), meta


def save_checkpoint(
    path: str | Path,
    model: GlobalNet,
    *,
    arch: str,
    backbone: str,
    image_size: int,
    num_clusters: int | None = None,
) -> Path:
    """Write ``model`` in the checkpoint format above (plain dict of tensors, weights-only loadable)."""
    payload: dict[str, Any] = {
        "format": FORMAT,
        "arch": arch,
        "backbone": backbone,
        "dim": int(model.out_dim),
        "image_size": int(image_size),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    if num_clusters is not None:
        payload["num_clusters"] = int(num_clusters)
    torch.save(payload, Path(path))
    return Path(path)
