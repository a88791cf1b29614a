"""Does the search matter? The searched graph g* against the distribution of random graphs, per training seed.

The findings table compares Causal-ACT under g* with the *mean* of the random-graph row. Here, for every training
seed with both OOD evaluations, g*'s OOD transfer is placed among the random graphs' (each evaluated on the same
paired seeds): its percentile is the share of random graphs that transfer less than g*, ties counted half. A
search that matters puts g* high (for example above 0.95 for every seed); one that does not leaves it anywhere.
Beside it, what the search itself said: its leave-one-out R^2 (how well its linear model of return on the
graph's bits predicted held-out iterations) and the fraction of bits g* keeps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from causal_act.study.methods import method_by_name

SEARCHED, RANDOM = method_by_name("causal"), method_by_name("random")


def percentile(value: float, others: list[float]) -> float:
    """Share of ``others`` below ``value``, ties counted half (0.5 when all tie)."""
    a = np.asarray(others, dtype=float)
    return float(((a < value).sum() + 0.5 * (a == value).sum()) / len(a))


def _load(path: Path | None) -> dict | None:
    return json.loads(path.read_text()) if path is not None and path.is_file() else None


def search_vs_random(rows: list[dict], stages_dir: Path) -> list[dict]:
    """One record per training seed that has g*'s and the random graphs' OOD evaluation (``rows``: the tables'
    planned evaluation files: method, train_seed, split, file; ``stages_dir``: the study's stage results)."""
    files = {(r["method"], r["train_seed"], r["split"]): Path(r["file"]) for r in rows}
    out = []
    for seed in sorted({r["train_seed"] for r in rows if r["method"] == SEARCHED.name}):
        best, rand = _load(files.get((SEARCHED.name, seed, "ood"))), _load(files.get((RANDOM.name, seed, "ood")))
        if best is None or rand is None or not rand.get("per_graph"):
            continue
        values = [g["transferred"] for g in rand["per_graph"]]
        search = (_load(stages_dir / f"search-{SEARCHED.alias}_s{seed}.json") or {}).get("result", {})
        diagnostics = search.get("diagnostics", {})
        g_star = best["transferred"]["rate"]
        out.append({
            "train_seed": seed, "episodes": best["episodes"], "episodes_per_random_graph": rand["episodes"],
            "searched_transfer": g_star, "random_graphs": len(values),
            "random_mean": round(float(np.mean(values)), 4), "random_min": min(values), "random_max": max(values),
            "random_values": values, "percentile": round(percentile(g_star, values), 4),
            "search_r2_loo": diagnostics.get("r2_loo"), "kept_fraction": diagnostics.get("best_graph_kept_fraction"),
        })
    return out


def markdown(records: list[dict], preset: str) -> str:
    lines = [f"### Does the search matter? ({preset} preset, OOD transfer in `clean`)", "",
             "| train seed | g* transfer (episodes) | random graphs | random mean [min, max] | percentile of g* "
             "| search LOO R^2 | g* keeps |", "|---|---|---|---|---|---|---|"]
    for r in records:
        r2 = "n/a" if r["search_r2_loo"] is None else f"{r['search_r2_loo']:.2f}"
        kept = "n/a" if r["kept_fraction"] is None else f"{r['kept_fraction']:.1%}"
        lines.append(f"| {r['train_seed']} | {r['searched_transfer']:.3f} ({r['episodes']}) | {r['random_graphs']} "
                     f"x {r['episodes_per_random_graph']} | {r['random_mean']:.3f} [{r['random_min']:.3f}, "
                     f"{r['random_max']:.3f}] | **{r['percentile']:.2f}** | {r2} | {kept} |")
    lines += ["", "Percentile: the share of random graphs (Bernoulli(0.5) per bit, the training distribution) whose "
              "OOD transfer on the same seeds is below g*'s, ties counted half."]
    return "\n".join(lines) + "\n"
