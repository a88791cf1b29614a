"""Dropout's Bernoulli draws on this CPU: torch's `bernoulli_` against the same masks drawn another way (issue 28).

    python bench/dropout_draws.py [--elements 1300000] [--threads 1 2]

On CPUs other than Intel's, torch draws a float `bernoulli_(p)` with its serial default kernel: per element one
`random64()` (two mt19937 words), its low 53 bits as a double in [0, 1), kept where < p. The same masks come from
`int64.random_()` (also one `random64()` an element) masked to 53 bits and compared with ceil(p 2^53), with the
generator left in the same state. This script checks that equality on this CPU (on Intel's, MKL's stream makes
other masks, and it says so) and times both, fastest of seven. Writes bench/results/dropout_draws.json.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch

from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions

P_KEEP = 0.9  # dropout 0.1 draws bernoulli_(1 - 0.1)


def masks_by_random64(out: torch.Tensor, p: float) -> torch.Tensor:
    bits = torch.empty(out.shape, dtype=torch.int64).random_()
    return out.copy_(bits.bitwise_and_((1 << 53) - 1).lt_(math.ceil(p * 2.0**53)))


def fastest(fn, reps: int = 7) -> float:
    best = math.inf
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--elements", type=int, default=1_300_000, help="one Causal-ACT attention dropout's size")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", type=Path, default=Path("bench/results/dropout_draws.json"))
    args = ap.parse_args()
    torch.manual_seed(0)
    reference = torch.empty(args.elements).bernoulli_(P_KEEP)
    after_reference = torch.rand(4)
    torch.manual_seed(0)
    other = masks_by_random64(torch.empty(args.elements), P_KEEP)
    same = torch.equal(reference, other) and torch.equal(torch.rand(4), after_reference)
    rows = []
    x = torch.empty(args.elements)
    for threads in args.threads:
        torch.set_num_threads(threads)
        a, b = fastest(lambda: x.bernoulli_(P_KEEP)), fastest(lambda: masks_by_random64(x, P_KEEP))
        rows.append({"threads": threads, "bernoulli_ns_per_element": round(a / args.elements * 1e9, 2),
                     "random64_ns_per_element": round(b / args.elements * 1e9, 2), "speedup": round(a / b, 2)})
        print(rows[-1])
    result = {"elements": args.elements, "p": P_KEEP, "same_masks_and_generator_state": same, "rows": rows,
              "machine": machine_info(), "versions": package_versions()}
    print("same masks and generator state as bernoulli_:", same)
    write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
