"""What static-object erasing and pasting do to training images (issue 45's lever): docs/augmentation.png.

    .venv/bin/python bench/augment_picture.py --data DATA [--out docs/augmentation.png]

Four frames of recorded demonstrations (episodes 0-3, step 150), each as recorded, with its static objects erased
(`static_erasing=1`), with them pasted (`static_paste=1`: copies at random places, sizes and colours, only where
the still background shows) and with both (the order training uses). Seeded: the same picture each run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from causal_act.data.erasing import ImageErasing  # noqa: E402
from causal_act.data.static_objects import find_static_objects  # noqa: E402
from causal_act.data.training_set import load_demonstrations  # noqa: E402
from causal_act.policies.keys import OBS_IMAGE  # noqa: E402

VARIANTS = (("as recorded", 0.0, 0.0), ("erased (p=1)", 1.0, 0.0), ("pasted (p=1)", 0.0, 1.0),
            ("erased, then pasted", 1.0, 1.0))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True, help="a recorded dataset (`causal-act record`)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "augmentation.png")
    p.add_argument("--step", type=int, default=150)
    args = p.parse_args(argv)
    demos = load_demonstrations(args.data)
    episodes = list(range(min(len(demos.qpos), 50)))
    objects = find_static_objects(demos, episodes)
    frames = np.stack([demos.frame(e, args.step) for e in range(4)])  # (4, H, W, 3) uint8
    batch = {OBS_IMAGE: torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()}
    fig, axes = plt.subplots(len(VARIANTS), len(frames), figsize=(3.2 * len(frames), 2.6 * len(VARIANTS)))
    for row, (title, erase_p, paste_p) in enumerate(VARIANTS):
        torch.manual_seed(row)
        erasing = ImageErasing(static_p=erase_p, static_objects=objects, paste_p=paste_p)
        images = erasing(batch)[OBS_IMAGE].permute(0, 2, 3, 1).numpy()  # (4, H, W, 3) in [0, 1]
        for col, image in enumerate(images):
            ax = axes[row, col]
            ax.imshow(image)
            ax.set_xticks([]), ax.set_yticks([])
            if col == 0:
                ax.set_ylabel(title)
    fig.suptitle(f"{objects.count} static objects found in {len(episodes)} demonstrations ({args.data.name}), "
                 f"{len(objects.compact())} of them compact (what pasting copies); step {args.step} of episodes 0-3")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
