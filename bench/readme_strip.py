"""The README's frame strip (issue 29): the shipped ACT and Causal-ACT on one final-evaluation seed, in
`distractors` (ID) and `clean` (OOD), a few frames each, as one small PNG.

    .venv/bin/python bench/readme_strip.py        # -> docs/shipped_policies.png

The seed and its four rollouts are the quickstart's (`run_showcase`, 50 paired episodes: the first seed on which
ACT transfers the cube with the distractors and not without, filmed in all four), so the strip shows what
`causal-act quickstart` films; by default it resumes the quickstart's outputs/quickstart/shipped, whose OOD log
(ood_log.jsonl there) records its looks at the test scene. Nothing is written into models/.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from causal_act.evaluation.showcase import FILM_DIR, filmed_rollouts, run_showcase
from causal_act.visualize.side_by_side import contact_sheet

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "docs" / "shipped_policies.png"
MAX_BYTES = 300_000  # a committed picture stays small


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=5, help="frames a rollout, evenly spaced over the episode")
    ap.add_argument("--scale", type=int, default=1, help="enlargement of the policy's 120 x 160 images")
    ap.add_argument("--colors", type=int, default=None, help="palette colours of the PNG (a smaller file)")
    ap.add_argument("--work", type=Path, default=REPO / "outputs" / "quickstart" / "shipped",
                    help="the evaluations (default the quickstart's part 1, which this then resumes)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    result = run_showcase(args.work, models_dir=REPO / "models", why="the README's frame strip (bench/readme_strip.py)")
    seed, n = result["film"]["seed"], result["seeds"]["count"]
    contact_sheet(filmed_rollouts(args.work / FILM_DIR, seed), args.out, frames=args.frames, scale=args.scale,
                  font_size=13 * args.scale, colors=args.colors,
                  title=f"The shipped policies on the same episode (seed {seed}), with and without the distractors\n"
                        f"(seed {seed} is {result['film']['chosen_by']}, of the quickstart's {n})")
    size = args.out.stat().st_size
    print(f"wrote {args.out} ({size / 1e3:.0f} KB)")
    if size > MAX_BYTES:
        print(f"error: over {MAX_BYTES / 1e3:.0f} KB; use fewer --frames, a smaller --scale or fewer --colors",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
