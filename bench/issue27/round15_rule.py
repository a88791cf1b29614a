"""Issue 27 round 15's rule over training seeds whose per-episode files are not all on this machine.

    python bench/issue27/round15_rule.py results/issue27_dev/r15/s{0,1,2}/l1_vs_m2.json \
        [--check results/issue27_dev/r15/seeds01_l1_vs_m2.json] --out results/issue27_dev/r15/seeds012_l1_vs_m2.json

Each input is `paired_dev.py`'s record for one training seed (M2 the incumbent, L1 the variant, one (ID, shift)
pair of 200 development episodes each). A paired difference takes the values -1, 0 and +1, so a seed's mean m and
95% t-interval over n episodes fix its counts exactly: s = half * sqrt(n) / q, and the discordant pairs
D = (n - 1) s^2 + n m^2 = P + N with P - N = n m (rounded to integers; the interval's 4 decimals leave an error far
below 0.5). The pooled record is then the one `paired_dev.py` would print over every seed's episodes; `--check`
compares the reconstruction with such a record computed from the episodes themselves (seeds 0-1, session 24).
The rule (docs/journal/causal_act_image_site.md, "Round 15"): L1 replaces M2 if its min(pooled dev ID, pooled dev
shift) is above M2's and the pooled paired difference's 95% t-interval lies above 0.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from causal_act.evaluation.stats import T975, Z95, t_interval

VARIANT = "l1"


def counts(record: dict) -> tuple[int, int, int]:
    """(+1 pairs, -1 pairs, episodes) of one seed's paired differences."""
    v = record["variants"][VARIANT]
    n, m = v["episodes"], v["paired_difference"]
    lo, hi = v["paired_t95"]
    q = T975[n - 2] if n - 1 <= len(T975) else Z95
    s = (hi - lo) / 2 * math.sqrt(n) / q
    discordant = round((n - 1) * s * s + n * m * m)
    net = round(n * m)
    if (discordant + net) % 2:
        raise SystemExit(f"counts of {v['dirs']} do not reconstruct (discordant {discordant}, net {net})")
    return (discordant + net) // 2, (discordant - net) // 2, n


def pooled(records: list[dict]) -> dict:
    plus = minus = n = 0
    for r in records:
        p, q, k = counts(r)
        plus, minus, n = plus + p, minus + q, n + k
    diffs = [1] * plus + [-1] * minus + [0] * (n - plus - minus)
    rates = {}
    for name, get in (("m2", lambda r: r["incumbent"]["rates"]), ("l1", lambda r: r["variants"][VARIANT]["rates"])):
        id_shift = [sum(get(r)[k] for r in records) / len(records) for k in (0, 1)]  # equal episodes a seed
        rates[name] = {"dev_id": round(id_shift[0], 4), "dev_shift": round(id_shift[1], 4),
                       "min": round(min(id_shift), 4)}
    t95 = t_interval(diffs, bounds=(-1.0, 1.0))
    return {"seeds": len(records), "episodes": n, "plus": plus, "minus": minus, "rates": rates,
            "paired_difference": round((plus - minus) / n, 4), "paired_t95": t95,
            "l1_replaces_m2": rates["l1"]["min"] > rates["m2"]["min"] and t95[0] > 0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("records", nargs="+", type=Path, help="paired_dev.py's record of one training seed, each")
    p.add_argument("--check", type=Path, help="a pooled paired_dev.py record of some of the same seeds")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    records = [json.loads(f.read_text()) for f in args.records]
    out = {"inputs": [str(f) for f in args.records], **pooled(records)}
    if args.check:
        ref = json.loads(args.check.read_text())["variants"][VARIANT]
        k = len(ref["dirs"]) // 2
        mine = pooled(records[:k])
        ok = (abs(mine["paired_difference"] - ref["paired_difference"]) < 1e-4
              and all(abs(a - b) < 1e-4 for a, b in zip(mine["paired_t95"], ref["paired_t95"])))
        out["check"] = {"against": str(args.check), "first_seeds": k, "matches": ok}
        if not ok:
            raise SystemExit(f"the reconstruction of the first {k} seeds differs from {args.check}: {mine} vs {ref}")
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
