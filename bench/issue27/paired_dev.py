"""Issue 27 round 3's choice rule: the paired difference V - D over the shared development episodes.

    python bench/issue27/paired_dev.py --incumbent DIR_ID DIR_SHIFT --variant NAME DIR_ID DIR_SHIFT [...]

Each DIR is an evaluation folder (its episodes.jsonl); per seed and scene the difference of `transferred`
(-1, 0 or +1), pooled over both scenes; mean with a 95% t-interval (`evaluation.stats.t_interval`), and each
variant's min(dev ID, dev shift). Prints a JSON record (the protocol: docs/journal/causal_act_image_site.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from causal_act.evaluation.stats import t_interval
from causal_act.utils.io import read_jsonl


def transferred(folder: Path) -> dict[int, int]:
    return {r["seed"]: int(bool(r["transferred"])) for r in read_jsonl(folder / "episodes.jsonl")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--incumbent", nargs=2, type=Path, required=True, metavar=("DIR_ID", "DIR_SHIFT"))
    p.add_argument("--variant", nargs=3, action="append", required=True, metavar=("NAME", "DIR_ID", "DIR_SHIFT"))
    args = p.parse_args()
    base = [transferred(d) for d in args.incumbent]
    out = {"incumbent": {"dirs": [str(d) for d in args.incumbent],
                         "rates": [sum(b.values()) / len(b) for b in base]}, "variants": {}}
    for name, *dirs in args.variant:
        runs = [transferred(Path(d)) for d in dirs]
        diffs = []
        for b, v in zip(base, runs):
            if set(b) != set(v):
                raise SystemExit(f"{name}: its seeds are not the incumbent's")
            diffs += [v[s] - b[s] for s in sorted(b)]
        rates = [sum(v.values()) / len(v) for v in runs]
        out["variants"][name] = {"dirs": dirs, "rates": rates, "min": min(rates),
                                 "paired_difference": sum(diffs) / len(diffs),
                                 "paired_t95": t_interval(diffs, bounds=(-1.0, 1.0)), "episodes": len(diffs)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
