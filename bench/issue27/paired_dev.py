"""Issue 27 round 3's choice rule: the paired difference V - D over the shared development episodes.

    python bench/issue27/paired_dev.py --incumbent DIR_ID DIR_SHIFT [DIR_ID DIR_SHIFT ...] \
        --variant NAME DIR_ID DIR_SHIFT [DIR_ID DIR_SHIFT ...] [--variant ...]

Each DIR is an evaluation folder (its episodes.jsonl), in (ID, shift) pairs, one pair per training seed (round 11
pools three); a variant's folders pair with the incumbent's in order. Per folder and seed the difference of
`transferred` (-1, 0 or +1), pooled over every folder; mean with a 95% t-interval (`evaluation.stats.t_interval`),
and each variant's min(dev ID, dev shift), each pooled over its pairs. Prints a JSON record (the protocol:
docs/journal/causal_act_image_site.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from causal_act.evaluation.stats import t_interval
from causal_act.utils.io import read_jsonl


def transferred(folder: Path) -> dict[int, int]:
    return {r["seed"]: int(bool(r["transferred"])) for r in read_jsonl(folder / "episodes.jsonl")}


def pooled_rates(runs: list[dict[int, int]]) -> list[float]:
    """[ID rate, shift rate], each over every (ID, shift) pair's episodes."""
    return [sum(sum(r.values()) for r in runs[k::2]) / sum(len(r) for r in runs[k::2]) for k in (0, 1)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--incumbent", nargs="+", type=Path, required=True, metavar="DIR")
    p.add_argument("--variant", nargs="+", action="append", required=True, metavar="NAME DIR")
    args = p.parse_args()
    if len(args.incumbent) % 2:
        p.error("--incumbent takes (DIR_ID, DIR_SHIFT) pairs")
    base = [transferred(d) for d in args.incumbent]
    out = {"incumbent": {"dirs": [str(d) for d in args.incumbent], "rates": pooled_rates(base)}, "variants": {}}
    for name, *dirs in args.variant:
        if len(dirs) != len(base):
            p.error(f"--variant {name}: {len(dirs)} folders, the incumbent has {len(base)}")
        runs = [transferred(Path(d)) for d in dirs]
        diffs = []
        for b, v in zip(base, runs):
            if set(b) != set(v):
                raise SystemExit(f"{name}: its seeds are not the incumbent's")
            diffs += [v[s] - b[s] for s in sorted(b)]
        rates = pooled_rates(runs)
        out["variants"][name] = {"dirs": dirs, "rates": rates, "min": min(rates),
                                 "paired_difference": sum(diffs) / len(diffs),
                                 "paired_t95": t_interval(diffs, bounds=(-1.0, 1.0)), "episodes": len(diffs)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
