"""`ImagePipeline`: how the images of a dataset or a policy are made from the simulator (no MuJoCo here).

A dataset stores its pipeline, a checkpoint its training data's (extra["dataset"]["image_pipeline"]), and an
environment renders through one (`causal_act.sim.env.TransferCubeEnv`): the policy must see images made exactly
as in training. This module imports no MuJoCo, so the policy side (`causal_act.policies.loaded`) can check a
pipeline without loading the simulator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from causal_act.sim import constants as C


@dataclass(frozen=True)
class ImagePipeline:
    """How a stored or policy image is made from the simulator: part of every dataset and checkpoint."""

    image_size: tuple[int, int] = C.CAMERA_SIZE  # (H, W) the policy sees
    render_size: tuple[int, int] | None = None  # (H, W) MuJoCo renders; None = image_size
    quality: str = "fast"  # "fast": no shadows / multisampling; "full": gym-aloha's look

    def __post_init__(self):
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        rs = self.image_size if self.render_size is None else tuple(int(v) for v in self.render_size)
        object.__setattr__(self, "render_size", rs)
        h, w = self.image_size[0], self.image_size[1]
        if rs[0] % h or rs[1] % w or rs[0] // h != rs[1] // w:
            raise ValueError(
                f"render_size {rs} must be the same integer multiple of image_size {self.image_size} in H and W"
            )
        if self.quality not in ("fast", "full"):
            raise ValueError(f"quality must be 'fast' or 'full', got '{self.quality}'")

    @property
    def factor(self) -> int:
        return self.render_size[0] // self.image_size[0]

    @property
    def downsample(self) -> str:
        return "area" if self.factor > 1 else "none"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_size"], d["render_size"] = list(self.image_size), list(self.render_size)
        d["downsample"] = self.downsample
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ImagePipeline":
        return cls(image_size=tuple(d["image_size"]), render_size=tuple(d["render_size"]), quality=d["quality"])
