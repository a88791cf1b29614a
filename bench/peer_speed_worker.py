"""One variant of bench/peer_speed.py: time training steps of one policy in this process, print one JSON line.

Run by bench/peer_speed.py, not by hand. It must run under two interpreters, so it imports nothing at module
level but the standard library and torch, and nothing of causal_act or lerobot until asked to:

- `--impl causal_act`: this project's ACTPolicy from whichever `causal_act` is importable (the main venv's
  editable install, or the code of an older commit through PYTHONPATH=WORKTREE/src), preset `--preset`.
- `--impl lerobot`: LeRobot's ACTPolicy (its own venv) at the configuration `--config` (JSON of our ACTConfig's
  to_dict), with a torchvision ResNet of our shape swapped in for its backbone (see `build_lerobot`).

Both time the same loop: forward + loss, zero_grad(set_to_none=True), backward, optimizer.step(), fp32, on one
synthetic batch built from a fixed seed, after `--warmup` untimed steps; each step's time is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch


def timed_steps(step, steps: int, warmup: int) -> list[float]:
    times = []
    for i in range(warmup + steps):
        start = time.perf_counter()
        step()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


def count_flops(loss_fn, model) -> int:
    """FLOPs of one forward + backward (torch's FlopCounterMode: matmuls and convolutions)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        loss_fn().backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops()


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------------------------------------
# causal_act
# ----------------------------------------------------------------------------------------------------------
def build_causal_act(args):
    import causal_act
    from causal_act.policies import keys as K
    from causal_act.policies.factory import make_policy, policy_config

    cfg = policy_config("act", args.preset, {"batch_size": args.batch_size})
    torch.manual_seed(0)
    model = make_policy("act", cfg)
    model.set_normalization({k: {"mean": [0.0] * 14, "std": [1.0] * 14} for k in (K.OBS_QPOS, K.ACTION)})
    if args.channels_last:
        model = model.to(memory_format=torch.channels_last)
    model.train()
    g = torch.Generator().manual_seed(0)
    h, w = cfg.image_size
    b = args.batch_size
    batch = {  # what the trainer's sampler gives: uint8 images, the model normalises them itself
        K.OBS_QPOS: torch.randn(b, cfg.state_dim, generator=g),
        K.OBS_IMAGE: torch.randint(0, 256, (b, 3, h, w), generator=g, dtype=torch.uint8),
        K.ACTION: torch.randn(b, cfg.chunk_size, cfg.action_dim, generator=g),
        K.ACTION_IS_PAD: torch.zeros(b, cfg.chunk_size, dtype=torch.bool),
    }
    try:  # the trainer's optimizer (its commit's AdamW settings)
        from causal_act.training.optim import make_optimizer
    except ImportError:  # code before issue 46: the policy made it
        opt = model.make_optimizer()
    else:
        opt = make_optimizer(model)
    info = {"code": os.path.dirname(os.path.dirname(os.path.abspath(causal_act.__file__))),
            "config": cfg.to_dict(), "parameters": model.num_parameters(),
            "backbone_parameters": n_params(getattr(model, "network", model).backbone),  # older code: no network
            "optimizer": {k: v for k, v in opt.defaults.items() if k in ("fused", "foreach")}}
    return model, (lambda: model.compute_loss(batch)[0]), opt, info


# ----------------------------------------------------------------------------------------------------------
# LeRobot
# ----------------------------------------------------------------------------------------------------------
class _FeatureMap(torch.nn.Module):
    """Our backbone (causal_act's ResNetBackbone) with the output LeRobot's ACT reads: {"feature_map": (B, C, h, w)}."""

    def __init__(self, c: dict):
        super().__init__()
        from causal_act.policies.act.configuration import ACTConfig
        try:
            from causal_act.policies.act.backbone import ResNetBackbone
        except ImportError:  # code before issue 46's split
            from causal_act.policies.act.modeling import ResNetBackbone

        self.body = ResNetBackbone(ACTConfig.from_dict(c))

    def forward(self, x):
        return {"feature_map": self.body(x)}


def lerobot_config(c: dict, batch_size: int):
    """LeRobot's ACTConfig at our configuration `c` (our field -> theirs)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig

    h, w = c["image_size"]
    return ACTConfig(
        input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(c["state_dim"],)),
                        "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(c["action_dim"],))},
        chunk_size=c["chunk_size"], n_action_steps=c["chunk_size"],
        vision_backbone="resnet18",  # replaced by our shape in build_lerobot
        pretrained_backbone_weights=None,  # from scratch, as ours (and nothing to download)
        replace_final_stride_with_dilation=False,
        pre_norm=c["pre_norm"], dim_model=c["hidden_dim"], n_heads=c["n_heads"],
        dim_feedforward=c["dim_feedforward"], feedforward_activation=c["activation"],
        n_encoder_layers=c["n_encoder_layers"], n_decoder_layers=c["n_decoder_layers"],
        use_vae=c["use_vae"], latent_dim=c["latent_dim"], n_vae_encoder_layers=c["n_vae_encoder_layers"],
        dropout=c["dropout"], kl_weight=c["kl_weight"],
        optimizer_lr=c["lr"], optimizer_lr_backbone=c["lr_backbone"], optimizer_weight_decay=c["weight_decay"],
        device="cpu",
    )


def build_lerobot(args):
    """LeRobot's ACTPolicy at our configuration. LeRobot's ACT always takes torchvision's `vision_backbone` up to
    layer4 with FrozenBatchNorm2d; ours is ResNet-18/10 at width w up to `backbone_layer` with GroupNorm. So, after
    building its policy, its `model.backbone` is replaced by ours (causal_act's ResNetBackbone, ending at our
    layer; the LeRobot variants run with PYTHONPATH=main's src for that), and the 1x1 projection of the image
    features (`encoder_img_feat_input_proj`) is rebuilt for that channel count. Everything else (CVAE encoder,
    transformer, heads, loss, param groups, its own optimizer preset) is LeRobot's."""
    import lerobot
    from lerobot.policies.act.modeling_act import ACTPolicy
    from torch import nn

    c = json.loads(args.config)
    if c["loss"] != "l1" or c["use_all_decoder_layers"] or c["input_mode"] != "image":
        raise SystemExit(f"LeRobot's ACT has L1 loss, uses every decoder layer it builds and takes images: {c}")
    lcfg = lerobot_config(c, args.batch_size)
    torch.manual_seed(0)
    policy = ACTPolicy(lcfg)
    channels = c["backbone_width"] * {"layer3": 4, "layer4": 8}[c["backbone_layer"]]
    policy.model.backbone = _FeatureMap(c)
    policy.model.encoder_img_feat_input_proj = nn.Conv2d(channels, c["hidden_dim"], kernel_size=1)
    policy.train()
    g = torch.Generator().manual_seed(0)
    h, w = c["image_size"]
    b = args.batch_size
    batch = {  # what LeRobot's pre-processor hands the policy: float images, already normalised
        "observation.state": torch.randn(b, c["state_dim"], generator=g),
        "observation.images.top": torch.randn(b, 3, h, w, generator=g),
        "action": torch.randn(b, c["chunk_size"], c["action_dim"], generator=g),
        "action_is_pad": torch.zeros(b, c["chunk_size"], dtype=torch.bool),
    }
    # LeRobot's own optimizer: AdamW with the backbone's lr group (its training script also clips the gradient
    # norm at grad_clip_norm; our trainer does not, so neither variant clips here).
    opt = lcfg.get_optimizer_preset().build(policy.get_optim_params())
    info = {"code": os.path.dirname(os.path.abspath(lerobot.__file__)), "config": c,
            "lerobot_config": {k: (v if isinstance(v, (int, float, str, bool, type(None))) else str(v))
                               for k, v in vars(lcfg).items()},
            "parameters": n_params(policy), "backbone_parameters": n_params(policy.model.backbone),
            "optimizer": {k: v for k, v in opt.defaults.items() if k in ("fused", "foreach")}}
    return policy, (lambda: policy.forward(dict(batch))[0]), opt, info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--impl", choices=("causal_act", "lerobot"), required=True)
    ap.add_argument("--preset", help="causal_act: preset name in that code")
    ap.add_argument("--config", help="lerobot: JSON of our ACTConfig.to_dict()")
    ap.add_argument("--channels-last", type=int, default=0, help="causal_act: model in channels_last")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--flops", action="store_true", help="also count the FLOPs of one step (after the timing)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    model, loss_fn, opt, info = (build_causal_act if args.impl == "causal_act" else build_lerobot)(args)
    build_s = time.perf_counter() - start

    def step():
        loss = loss_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    times = timed_steps(step, args.steps, args.warmup)
    info.update(step_s=times, build_s=round(build_s, 2), threads=torch.get_num_threads(), torch=torch.__version__,
                python=platform.python_version(), executable=sys.executable,
                cpu_capability=torch.backends.cpu.get_cpu_capability(),
                channels_last=bool(args.channels_last) if args.impl == "causal_act" else False)
    if args.flops:
        info["flops"] = count_flops(loss_fn, model)
    print("PEER_SPEED_RESULT " + json.dumps(info), flush=True)


if __name__ == "__main__":
    main()
