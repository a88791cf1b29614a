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

from causal_act.study.methods import PAPER_CONFIGURATION, search_model
from causal_act.utils.io import atomic_path

SEARCHED, RANDOM = PAPER_CONFIGURATION.searched, PAPER_CONFIGURATION.random


def percentile(value: float, others: list[float]) -> float:
    """Share of ``others`` below ``value``, ties counted half (0.5 when all tie)."""
    a = np.asarray(others, dtype=float)
    return float(((a < value).sum() + 0.5 * (a == value).sum()) / len(a))


def _load(path: Path | None) -> dict | None:
    return json.loads(path.read_text()) if path is not None and path.is_file() else None


def search_diagnostics(stages_dir: Path, model: str, seed: int) -> dict:
    """What the search of ``model``'s training seed ``seed`` said of its own fit ({} before it ran)."""
    return ((_load(stages_dir / f"search-{model}_s{seed}.json") or {}).get("result") or {}).get("diagnostics", {})


def search_vs_random(rows: list[dict], stages_dir: Path, searched=SEARCHED, random=RANDOM) -> list[dict]:
    """One record per training seed that has g*'s and the random graphs' OOD evaluation (``rows``: the tables'
    planned evaluation files: method, train_seed, split, file; ``stages_dir``: the study's stage results;
    ``searched`` / ``random``: the two rows of one configuration, the paper's by default)."""
    files = {(r["method"], r["train_seed"], r["split"]): Path(r["file"]) for r in rows}
    out = []
    for seed in sorted({r["train_seed"] for r in rows if r["method"] == searched.name}):
        best, rand = _load(files.get((searched.name, seed, "ood"))), _load(files.get((random.name, seed, "ood")))
        if best is None or rand is None or not rand.get("per_graph"):
            continue
        values = [g["transferred"] for g in rand["per_graph"]]
        diagnostics = search_diagnostics(stages_dir, search_model(searched.model), seed)
        g_star = best["transferred"]["rate"]
        out.append({
            "train_seed": seed, "episodes": best["episodes"], "episodes_per_random_graph": rand["episodes"],
            "searched_transfer": g_star, "random_graphs": len(values),
            "random_mean": round(float(np.mean(values)), 4), "random_min": min(values), "random_max": max(values),
            "random_values": values, "percentile": round(percentile(g_star, values), 4),
            "search_r2_loo": diagnostics.get("r2_loo"), "kept_fraction": diagnostics.get("best_graph_kept_fraction"),
        })
    return out


def markdown(records: list[dict], preset: str, row: str = SEARCHED.name) -> str:
    lines = [f"### Does the search matter? {row} ({preset} preset, OOD transfer in `clean`)", "",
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


def figure(records: list[dict], path: Path, preset: str) -> None:
    """One column per training seed: every random graph's OOD transfer as a dot (jittered sideways), their mean
    as a bar, g*'s as a red diamond with its percentile."""
    import matplotlib  # only for the figure: slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(4.0, 1.4 * len(records) + 1.5), 3.6))
    jitter = np.random.default_rng(0)  # only spreads the dots sideways
    for x, r in enumerate(records):
        values = np.asarray(r["random_values"], dtype=float)
        ax.scatter(x + jitter.uniform(-0.18, 0.18, len(values)), values, s=14, color="#6baed6",
                   label="random graphs" if x == 0 else None, zorder=2)
        ax.hlines(r["random_mean"], x - 0.25, x + 0.25, color="#08519c", lw=2,
                  label="random mean" if x == 0 else None, zorder=3)
        ax.plot(x, r["searched_transfer"], "D", color="tab:red", ms=8, label="searched g*" if x == 0 else None,
                zorder=4)
        ax.annotate(f"{r['percentile']:.2f}", (x, r["searched_transfer"]), xytext=(10, -3),
                    textcoords="offset points", fontsize=8, color="tab:red")
    ax.set_xticks(range(len(records)), [f"seed {r['train_seed']}" for r in records])
    ax.set_xlim(-0.6, len(records) - 0.4)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("OOD transfer (clean)")
    ax.set_title(f"Does the search matter? ({preset})\nred: g* and its percentile among random graphs", fontsize=8)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
