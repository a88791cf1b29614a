"""The README's frame strip (issue 29): the shipped ACT and Causal-ACT on one final-evaluation seed, in
`distractors` (ID) and `clean` (OOD), a few frames each, as one small PNG.

    .venv/bin/python bench/readme_strip.py                  # seed 300000 -> docs/shipped_policies.png
    .venv/bin/python bench/readme_strip.py --seed 300002    # another seed (say which in the README)

Each of the four rollouts is the quickstart's (`run_showcase` at one episode, filmed), so the strip shows what
`causal-act quickstart` films on that seed; the clean rollouts are logged in results/ood_log.jsonl like every
look at the test scene. The evaluations go to --work (default /tmp/readme_strip), never into models/.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from causal_act.evaluation.showcase import filmed_rollouts, run_showcase
from causal_act.seeds import SEED_RANGES
from causal_act.visualize.side_by_side import contact_sheet

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "docs" / "shipped_policies.png"
MAX_BYTES = 300_000  # a committed picture stays small


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=SEED_RANGES["eval"][0], help="the final-evaluation seed shown")
    ap.add_argument("--frames", type=int, default=5, help="frames a rollout, evenly spaced over the episode")
    ap.add_argument("--scale", type=int, default=2, help="enlargement of the policy's 120 x 160 images")
    ap.add_argument("--colors", type=int, default=128, help="palette colours of the PNG (a smaller file)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/readme_strip"), help="the four evaluations")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    run_showcase(args.work, episodes=1, workers=2, models_dir=REPO / "models", first_seed=args.seed,
                 ood_log=REPO / "results" / "ood_log.jsonl", why="the README's frame strip (bench/readme_strip.py)")
    films = filmed_rollouts(args.work, args.seed)
    contact_sheet(films, args.out, frames=args.frames, scale=args.scale, font_size=13 * args.scale,
                  colors=args.colors, title=f"seed {args.seed}: the shipped ACT and Causal-ACT, same episode, "
                                           "with and without the distractors")
    size = args.out.stat().st_size
    print(f"wrote {args.out} ({size / 1e3:.0f} KB)")
    if size > MAX_BYTES:
        print(f"error: over {MAX_BYTES / 1e3:.0f} KB; use fewer --frames, a smaller --scale or fewer --colors",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
