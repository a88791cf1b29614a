"""ACT's image backbone: a torchvision ResNet (BasicBlocks) truncated after a stage, FrozenBatchNorm or
GroupNorm, and the ImageNet ResNet-18 weights it starts from (found on disk, never downloaded)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from pathlib import Path

import torch
import torchvision
from safetensors.torch import load_file
from torch import Tensor, nn

from causal_act.policies.act.configuration import BACKBONE_WEIGHTS_AUTO, ACTConfig

logger = logging.getLogger(__name__)

# The file torchvision itself caches ImageNet ResNet-18 weights under (ResNet18_Weights.IMAGENET1K_V1).
TORCHVISION_RESNET18_FILE = "resnet18-f37072fd.pth"


def torchvision_resnet18_cache_path() -> Path:
    """Where torchvision caches the ImageNet ResNet-18 weights (this module never downloads them)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / TORCHVISION_RESNET18_FILE


def find_backbone_weights(spec: str | None) -> Path | None:
    """The weights file named by `ACTConfig.backbone_weights`, or None when there is none on disk."""
    if spec is None:
        return None
    path = torchvision_resnet18_cache_path() if spec == BACKBONE_WEIGHTS_AUTO else Path(spec).expanduser()
    return path if path.is_file() else None


def resolve_backbone(config: ACTConfig) -> ACTConfig:
    """Decide `backbone_init` (and the matching `norm`) if the config leaves it open (None).

    Found weights -> backbone_init="imagenet", norm="frozen_bn", backbone_weights = the resolved path.
    No weights    -> backbone_init="scratch", norm="group_norm".
    Logs exactly one line saying which. A config whose backbone_init is already set is returned unchanged.
    """
    if config.backbone_init is not None:
        return config
    if not config.uses_image:
        # No image pathway: nothing to initialise. Keep the config self-consistent for the record.
        return config.replace(backbone_init="scratch", norm="group_norm", backbone_weights=None)
    path = find_backbone_weights(config.backbone_weights)
    if path is not None:
        logger.info("ACT backbone: ImageNet ResNet-18 weights from %s, frozen BatchNorm", path)
        return config.replace(backbone_init="imagenet", norm="frozen_bn", backbone_weights=str(path))
    looked_at = (
        "nothing (backbone_weights=None)"
        if config.backbone_weights is None
        else str(torchvision_resnet18_cache_path())
        if config.backbone_weights == BACKBONE_WEIGHTS_AUTO
        else config.backbone_weights
    )
    logger.warning(
        "ACT backbone: no ImageNet weights found (looked at %s); training ResNet-18 from scratch with GroupNorm",
        looked_at,
    )
    return config.replace(backbone_init="scratch", norm="group_norm")


def load_backbone_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Read a torchvision resnet18 state dict from a .safetensors or .pth file (tensors only, no pickles)."""
    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise RuntimeError(f"cannot read backbone weights file {path}: {exc}") from exc
    if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise RuntimeError(f"backbone weights file {path} does not hold a state dict of tensors")
    return dict(state)


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters, all stored as buffers (nothing trains).

    y = (x - running_mean) / sqrt(running_var + eps) * weight + bias, folded into one scale and shift.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        # torchvision BatchNorm state dicts carry a counter this module has no use for.
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()  # (C,)
        shift = self.bias - self.running_mean * scale  # (C,)
        return x * scale.view(1, -1, 1, 1).to(x.dtype) + shift.view(1, -1, 1, 1).to(x.dtype)

    def extra_repr(self) -> str:
        return f"{self.num_features}, eps={self.eps}"


def _group_norm(num_channels: int, max_groups: int = 32) -> nn.GroupNorm:
    """GroupNorm with the largest number of groups <= max_groups that divides the channel count."""
    groups = math.gcd(num_channels, max_groups)
    return nn.GroupNorm(groups, num_channels)


class _ResNetAtWidth(torchvision.models.ResNet):
    """torchvision's ResNet with BasicBlocks and first-stage width w (torchvision fixes w = 64)."""

    def __init__(self, blocks: list[int], width: int, norm_layer) -> None:
        super().__init__(torchvision.models.resnet.BasicBlock, blocks, norm_layer=norm_layer)
        # Rebuild the stem and stages at the new width, then rerun torchvision's initialisation on them.
        self.inplanes = width
        self.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = norm_layer(width)
        self.layer1 = self._make_layer(torchvision.models.resnet.BasicBlock, width, blocks[0])
        for i, name in enumerate(("layer2", "layer3", "layer4"), start=1):
            setattr(self, name, self._make_layer(torchvision.models.resnet.BasicBlock, width * 2**i, blocks[i],
                                                 stride=2))
        self.fc = nn.Identity()
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)


class ResNetBackbone(nn.Module):
    """A torchvision ResNet (BasicBlocks) truncated after `backbone_layer`; submodule names match torchvision.

    resnet18 at width 64 is torchvision's resnet18 (ImageNet weights load into it); other depths or widths are
    assembled from torchvision's own BasicBlock the way `torchvision.models.ResNet` does it, with stage widths
    (w, 2w, 4w, 8w) for `backbone_width` w.
    """

    def __init__(self, config: ACTConfig) -> None:
        super().__init__()
        norm_layer = FrozenBatchNorm2d if config.norm == "frozen_bn" else _group_norm
        self.stage_names = ["layer1", "layer2", "layer3", "layer4"][
            : ["layer1", "layer2", "layer3", "layer4"].index(config.backbone_layer) + 1
        ]
        w, blocks = config.backbone_width, {"resnet18": [2] * 4, "resnet10": [1] * 4}[config.backbone]
        if (config.backbone, w) == ("resnet18", 64):
            resnet = torchvision.models.resnet18(weights=None, norm_layer=norm_layer)
        else:  # torchvision's ResNet at another width: its own BasicBlock and initialisation
            resnet = _ResNetAtWidth(blocks, w, norm_layer)
        self.conv1, self.bn1, self.relu, self.maxpool = resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool
        for name in self.stage_names:
            setattr(self, name, getattr(resnet, name))
        self.out_channels = config.backbone_channels

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (B, w, H/4, W/4)
        for name in self.stage_names:
            x = getattr(self, name)(x)
        return x  # (B, C, H/stride, W/stride)

    def load_torchvision_weights(self, path: str | Path) -> None:
        """Load a torchvision resnet18 state dict, ignoring the classifier and the stages not kept."""
        state = load_backbone_state_dict(path)
        own = self.state_dict()
        kept = {k: v for k, v in state.items() if k.split(".")[0] in ("conv1", "bn1", *self.stage_names)}
        kept = {k: v for k, v in kept.items() if not k.endswith("num_batches_tracked")}
        missing = sorted(set(own) - set(kept))
        if missing:
            raise RuntimeError(f"backbone weights file {path} lacks key(s) {missing[:5]} (of {len(missing)})")
        for k, v in kept.items():
            if k in own and own[k].shape != v.shape:
                raise RuntimeError(
                    f"backbone weights file {path}: key {k!r} has shape {tuple(v.shape)}, "
                    f"the model expects {tuple(own[k].shape)}"
                )
        self.load_state_dict(kept, strict=True)



def load_imagenet_weights(backbone: ResNetBackbone, config: ACTConfig) -> None:
    """Load the ImageNet weights `config.backbone_weights` names into ``backbone``; FileNotFoundError if none."""
    path = find_backbone_weights(config.backbone_weights)
    if path is None:
        raise FileNotFoundError(
            "ACTConfig.backbone_init='imagenet' but no weights file was found for "
            f"backbone_weights={config.backbone_weights!r}"
        )
    backbone.load_torchvision_weights(path)
