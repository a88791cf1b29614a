"""Configuration of the Action Chunking Transformer (ACT) policy.

`ACTConfig` holds the architecture, the input pipeline and the optimisation hyperparameters. It is a plain
dataclass that validates itself on construction and round-trips through JSON (`to_dict` / `from_dict`), so a
checkpoint's config.json fully describes how to rebuild the model.

`act_preset(name)` builds the model fields of a preset; the presets themselves (``"paper"``, ``"cpu"``,
``"cpu-6k"``, ``"cpu-3k"``: model, graph settings, schedule and study costs in one record each) are in
`causal_act.presets`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from causal_act.presets import get_preset
from causal_act.sim.constants import ACTION_DIM, CAMERA_SIZE, STATE_DIM  # no MuJoCo: the task's facts

# Valid values of the enumerated fields.
# resnet10: torchvision's ResNet with one BasicBlock per stage (half of ResNet-18's convolutions; no ImageNet weights)
BACKBONES = ("resnet18", "resnet10")
BACKBONE_LAYERS = ("layer3", "layer4")
BACKBONE_INITS = ("imagenet", "scratch")
NORMS = ("frozen_bn", "group_norm")
LOSSES = ("l1", "mse")
INPUT_MODES = ("image", "blind", "oracle")
ACTIVATIONS = ("relu", "gelu")
BACKBONE_WEIGHTS_AUTO = "auto"

# Number of values in the oracle's cube pose: position xyz + quaternion (w, x, y, z).
CUBE_POSE_DIM = 7


@dataclass
class ACTConfig:
    """Hyperparameters of an ACT policy.

    Input pipeline:
        image_size: (H, W) of the top-camera images the model is fed. Images of another size are rejected.
        input_mode: "image" = qpos + top image (ACT); "blind" = qpos only; "oracle" = qpos + the true cube
            pose (7 values), no image. The oracle and blind variants bound what vision can add.
        state_dim: size of the qpos vector (14 for bimanual ALOHA: 2 x (6 joints + gripper)).
        action_dim: size of one action (14, joint-position targets).

    Vision backbone:
        backbone: "resnet18" (ACT) or "resnet10" (torchvision's ResNet with one BasicBlock per stage instead of
            two: about half the convolution cost; trains from scratch only, as no ImageNet weights exist for it).
        backbone_width: channels of the first stage (64 in every torchvision ResNet); the stages have
            (w, 2w, 4w, 8w). ImageNet weights need 64 and resnet18; a narrower backbone trains from scratch.
        backbone_layer: last ResNet stage kept. "layer4" (ACT; stride 32, 512 channels, 15x20 at 480x640) or
            "layer3" (stride 16, 256 channels: a finer feature grid).
        backbone_weights: where ImageNet weights come from: a path to a torchvision resnet18 state dict
            (.pth or .safetensors), "auto" (only torchvision's local cache
            `torch.hub.get_dir()/checkpoints/resnet18-f37072fd.pth`; nothing is downloaded), or None.
        backbone_init: "imagenet" or "scratch". None = not decided yet: the model resolves it at build time from
            `backbone_weights` (found -> "imagenet" with frozen BatchNorm, else "scratch" with GroupNorm) and
            records the outcome in its config.
        norm: normalisation layers of the backbone. "frozen_bn" (BatchNorm with fixed ImageNet statistics,
            buffers only; goes with "imagenet") or "group_norm" (trainable; goes with "scratch").

    Transformer:
        hidden_dim: width D of all transformer tokens (and of the projected image features).
        n_heads: attention heads; must divide hidden_dim.
        dim_feedforward: hidden size of the feed-forward blocks.
        n_encoder_layers: layers of the main (observation) transformer encoder.
        n_vae_encoder_layers: layers of the CVAE encoder (ACT uses the same number as the main encoder).
        n_decoder_layers: layers of the transformer decoder that are built.
        use_all_decoder_layers: False reproduces ACT's known bug: all decoder layers are built (and counted),
            but only the first layer's output (after the final LayerNorm) is used, so layers 1.. never affect
            the output. True runs the whole stack.
        dropout: dropout in attention and feed-forward blocks.
        pre_norm: LayerNorm before (True) or after (False, ACT) each residual block.
        activation: feed-forward activation, "relu" (ACT) or "gelu".

    CVAE:
        use_vae: if True a CVAE encoder infers a style latent z from (qpos, action chunk) at training time;
            z = 0 at inference. If False z is always 0 and there is no KL term.
        latent_dim: size of z.
        kl_weight: beta, the weight of the KL term in the loss.

    Training:
        chunk_size: number of future actions predicted per query.
        loss: reconstruction loss over the chunk, "l1" (ACT's code) or "mse" (the paper's Eq. 2).
        lr: learning rate of everything except the backbone (AdamW).
        lr_backbone: learning rate of the ResNet backbone.
        weight_decay: AdamW weight decay.
        betas: AdamW (beta1, beta2).
        batch_size: training minibatch size.
        image_erasing: Random Erasing (Zhong et al. 2020) of each training image, in train mode only: this
            many rectangles per image (0: none, ACT), placed uniformly, each filled with the patch beside it
            (the local background; `data.erasing.erase_rectangles`), so the policy learns that a small thing
            appearing or going is not a reason to act otherwise.
        image_erasing_size: (smallest, largest) side of an erased rectangle in pixels of `image_size`, each
            side drawn uniformly from it.
        static_erasing: probability that each static object of the demonstrations (a small detail that lies in
            the same pixels of every frame: `data.static_objects`) is replaced by what lies around it in a
            training image (0: never, ACT). The trainer finds the objects in the training episodes' frames;
            train mode only (`data.erasing.ImageErasing`).
        static_paste: probability that each static object of the demonstrations is also copied, in a training
            image, to a place, size and colour drawn at random, where the image shows the still background (never
            over the arms or the cube; `data.erasing.paste_static_objects`), so that things appearing anywhere,
            near the task too, are no reason to act otherwise (0: never). Train mode only.
        static_paste_margin: with static_paste, each copy's colour is kept at least this RGB distance (colours in
            [0, 1]) from the colours of what the demonstrations' resets place anew (the target cube:
            `data.static_objects.placed_colours`), so no copy looks like it (0: any colour).
        brightness_jitter: each training image multiplied by a factor drawn from [1 - a, 1 + a], after the
            erasing and pasting (`data.erasing.jitter_brightness`): a dimmer or brighter light is no reason to act
            otherwise (0: never). Train mode only.
    """

    # Input pipeline.
    image_size: tuple[int, int] = CAMERA_SIZE
    input_mode: str = "image"
    state_dim: int = STATE_DIM
    action_dim: int = ACTION_DIM

    # Vision backbone.
    backbone: str = "resnet18"
    backbone_layer: str = "layer4"
    backbone_width: int = 64
    backbone_weights: str | None = BACKBONE_WEIGHTS_AUTO
    backbone_init: str | None = None
    norm: str = "frozen_bn"

    # Transformer.
    hidden_dim: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_vae_encoder_layers: int = 4
    n_decoder_layers: int = 7
    use_all_decoder_layers: bool = False
    dropout: float = 0.1
    pre_norm: bool = False
    activation: str = "relu"

    # CVAE.
    use_vae: bool = True
    latent_dim: int = 32
    kl_weight: float = 10.0

    # Training.
    chunk_size: int = 100
    loss: str = "l1"
    lr: float = 1e-5
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    betas: tuple[float, float] = field(default=(0.9, 0.999))
    batch_size: int = 8
    image_erasing: int = 0
    image_erasing_size: tuple[int, int] = field(default=(4, 12))
    static_erasing: float = 0.0
    static_paste: float = 0.0
    static_paste_margin: float = 0.0
    brightness_jitter: float = 0.0

    def __post_init__(self) -> None:
        # JSON gives lists; store tuples so that configs compare equal after a round trip.
        if isinstance(self.image_size, list):
            self.image_size = tuple(self.image_size)
        if isinstance(self.betas, list):
            self.betas = tuple(self.betas)
        if isinstance(self.image_erasing_size, list):
            self.image_erasing_size = tuple(self.image_erasing_size)
        self.validate()

    # ------------------------------------------------------------------------------------------------------
    # Validation.
    # ------------------------------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ValueError naming the offending field if any value is invalid."""
        if (
            not isinstance(self.image_size, tuple)
            or len(self.image_size) != 2
            or not all(_is_int(v) and v >= 32 for v in self.image_size)
        ):
            raise ValueError(f"ACTConfig.image_size must be (H, W), two ints >= 32; got {self.image_size!r}")
        _check_choice("input_mode", self.input_mode, INPUT_MODES)
        _check_choice("backbone", self.backbone, BACKBONES)
        _check_choice("backbone_layer", self.backbone_layer, BACKBONE_LAYERS)
        if self.backbone_init is not None:
            _check_choice("backbone_init", self.backbone_init, BACKBONE_INITS)
        _check_choice("norm", self.norm, NORMS)
        _check_choice("loss", self.loss, LOSSES)
        _check_choice("activation", self.activation, ACTIVATIONS)
        if self.backbone_weights is not None and (
            not isinstance(self.backbone_weights, str) or not self.backbone_weights
        ):
            raise ValueError(
                "ACTConfig.backbone_weights must be None, 'auto' or a file path; "
                f"got {self.backbone_weights!r}"
            )

        for name in ("state_dim", "action_dim", "hidden_dim", "n_heads", "dim_feedforward",
                     "n_encoder_layers", "n_decoder_layers", "latent_dim", "chunk_size", "batch_size"):
            _check_int(name, getattr(self, name), minimum=1)
        _check_int("n_vae_encoder_layers", self.n_vae_encoder_layers, minimum=1 if self.use_vae else 0)
        if self.hidden_dim % self.n_heads != 0:
            raise ValueError(
                f"ACTConfig.hidden_dim ({self.hidden_dim}) must be divisible by n_heads ({self.n_heads})"
            )
        if self.hidden_dim % 4 != 0:
            # The 2D sine embedding splits D into y and x halves of sin/cos pairs.
            raise ValueError(f"ACTConfig.hidden_dim must be a multiple of 4; got {self.hidden_dim}")

        for name in ("use_all_decoder_layers", "pre_norm", "use_vae"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"ACTConfig.{name} must be a bool; got {getattr(self, name)!r}")

        _check_float("dropout", self.dropout, minimum=0.0, maximum=1.0, max_inclusive=False)
        _check_float("kl_weight", self.kl_weight, minimum=0.0)
        _check_float("lr", self.lr, minimum=0.0, min_inclusive=False)
        _check_float("lr_backbone", self.lr_backbone, minimum=0.0)
        _check_float("weight_decay", self.weight_decay, minimum=0.0)
        if not isinstance(self.betas, tuple) or len(self.betas) != 2:
            raise ValueError(f"ACTConfig.betas must be a pair (beta1, beta2); got {self.betas!r}")
        for i, b in enumerate(self.betas):
            if not _is_number(b) or not 0.0 <= b < 1.0:
                raise ValueError(f"ACTConfig.betas[{i}] must be in [0, 1); got {b!r}")

        _check_int("image_erasing", self.image_erasing, minimum=0)
        size = self.image_erasing_size
        if (not isinstance(size, tuple) or len(size) != 2 or not all(_is_int(v) for v in size)
                or not 1 <= size[0] <= size[1] <= min(self.image_size)):
            raise ValueError("ACTConfig.image_erasing_size must be (smallest, largest) side in pixels, ints with "
                             f"1 <= smallest <= largest <= {min(self.image_size)}; got {size!r}")

        if not _is_number(self.static_erasing) or not 0.0 <= self.static_erasing <= 1.0:
            raise ValueError(f"ACTConfig.static_erasing must be a probability in [0, 1]; got {self.static_erasing!r}")
        if not _is_number(self.static_paste) or not 0.0 <= self.static_paste <= 1.0:
            raise ValueError(f"ACTConfig.static_paste must be a probability in [0, 1]; got {self.static_paste!r}")
        if not _is_number(self.static_paste_margin) or not 0.0 <= self.static_paste_margin <= math.sqrt(3):
            raise ValueError("ACTConfig.static_paste_margin must be an RGB distance in [0, sqrt(3)]; got "
                             f"{self.static_paste_margin!r}")
        if not _is_number(self.brightness_jitter) or not 0.0 <= self.brightness_jitter < 1.0:
            raise ValueError(f"ACTConfig.brightness_jitter must be in [0, 1); got {self.brightness_jitter!r}")

        _check_int("backbone_width", self.backbone_width, minimum=8)
        if self.backbone_width % 8 != 0:
            raise ValueError(
                f"ACTConfig.backbone_width must be a multiple of 8 (GroupNorm groups); got {self.backbone_width}"
            )
        if (self.backbone != "resnet18" or self.backbone_width != 64) and self.backbone_init == "imagenet":
            raise ValueError(
                f"ACTConfig.backbone={self.backbone!r} at width {self.backbone_width} has no ImageNet weights; "
                "use backbone_init='scratch'"
            )
        # The backbone's initialisation decides its normalisation layers (see the class docstring).
        if self.backbone_init == "imagenet" and self.norm != "frozen_bn":
            raise ValueError(
                "ACTConfig.norm must be 'frozen_bn' when backbone_init='imagenet' "
                f"(ImageNet BatchNorm statistics are frozen); got norm={self.norm!r}"
            )
        if self.backbone_init == "scratch" and self.norm != "group_norm":
            raise ValueError(
                "ACTConfig.norm must be 'group_norm' when backbone_init='scratch' "
                f"(a frozen BatchNorm without ImageNet statistics normalises nothing); got norm={self.norm!r}"
            )

    # ------------------------------------------------------------------------------------------------------
    # Derived quantities.
    # ------------------------------------------------------------------------------------------------------
    @property
    def uses_image(self) -> bool:
        return self.input_mode == "image"

    @property
    def backbone_channels(self) -> int:
        """Channels of the ResNet stage the backbone ends at (256 / 512 for layer3 / layer4 at width 64)."""
        return self.backbone_width * {"layer3": 4, "layer4": 8}[self.backbone_layer]

    @property
    def backbone_stride(self) -> int:
        return {"layer3": 16, "layer4": 32}[self.backbone_layer]

    def feature_grid(self) -> tuple[int, int]:
        """(H', W') of the backbone feature map for `image_size` (exact ResNet arithmetic)."""
        # Stem: conv 7x7 stride 2 pad 3, then max-pool 3x3 stride 2 pad 1; each later stage halves once
        # (3x3 stride-2 conv, pad 1). All of them map n -> floor((n - 1) / 2) + 1.
        n_halvings = int(math.log2(self.backbone_stride))
        h, w = self.image_size
        for _ in range(n_halvings):
            h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
        return h, w

    # ------------------------------------------------------------------------------------------------------
    # Serialisation.
    # ------------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of all fields (tuples become lists)."""
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, tuple):
                out[k] = list(v)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ACTConfig":
        """Build a config from `to_dict` output. Unknown keys are an error; missing keys take defaults."""
        if not isinstance(data, dict):
            raise ValueError(f"ACTConfig.from_dict expects a dict; got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"ACTConfig.from_dict: unknown key(s) {unknown}; valid keys are {sorted(known)}")
        return cls(**data)

    def replace(self, **changes: Any) -> "ACTConfig":
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------------------------------------
# Presets: the records are in causal_act/presets.py (model, graph settings, schedule and study costs together).
# ----------------------------------------------------------------------------------------------------------
def act_preset(name: str) -> ACTConfig:
    """A fresh `ACTConfig` for a named preset (`causal_act.presets.PRESET_NAMES`)."""
    return ACTConfig(**get_preset(name).act)


# ----------------------------------------------------------------------------------------------------------
# Validation helpers.
# ----------------------------------------------------------------------------------------------------------
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"ACTConfig.{name} must be one of {list(choices)}; got {value!r}")


def _check_int(name: str, value: Any, minimum: int) -> None:
    if not _is_int(value) or value < minimum:
        raise ValueError(f"ACTConfig.{name} must be an int >= {minimum}; got {value!r}")


def _check_float(
    name: str,
    value: Any,
    minimum: float | None = None,
    maximum: float | None = None,
    min_inclusive: bool = True,
    max_inclusive: bool = True,
) -> None:
    ok = _is_number(value)
    if ok and minimum is not None:
        ok = value >= minimum if min_inclusive else value > minimum
    if ok and maximum is not None:
        ok = value <= maximum if max_inclusive else value < maximum
    if not ok:
        lo = "" if minimum is None else ("[" if min_inclusive else "(") + f"{minimum}"
        hi = "" if maximum is None else f"{maximum}" + ("]" if max_inclusive else ")")
        rng = f"in {lo}, {hi}" if maximum is not None else f"{'>=' if min_inclusive else '>'} {minimum}"
        raise ValueError(f"ACTConfig.{name} must be a finite number {rng}; got {value!r}")
