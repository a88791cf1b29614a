"""Issue 27's targets for a configuration of Causal-ACT, tested on the study's rows, whatever comes out.

A configuration is a searched row (g*, ID and OOD), its random-graph row and its search. The targets and their
rules were fixed in the issue and written here before training seeds 1 and 2 of the round-2 configuration ran:

- ``ood``: OOD (``clean``) transfer of g* at least 0.80 (the paper's 0.82; above DR k=0's 0.77);
- ``id``: ID transfer of g* at least 0.88 (the frozen ACT's);
- ``gap`` (stretch): OOD transfer within 0.05 of its own ID transfer;
- ``r2``: the search's leave-one-out R^2 at least 0.3, on every training seed;
- ``percentile``: g* above at least 19 of 20 random graphs (percentile >= 0.95), OOD, on every training seed.

A rate target is ``met`` when the mean over training seeds reaches it; beside it the interval verdict of
``findings.verdict`` (the seed t-interval with two or more seeds, else the episode interval), which says whether
the seeds *show* it. A per-seed target is met when every seed that has it (R^2: a search; the percentile: its
random graphs too) reaches it.
"""

from __future__ import annotations

from causal_act.study.findings import Term, difference, rate, verdict

OOD_TARGET, ID_TARGET, GAP_STRETCH, R2_TARGET, PERCENTILE_TARGET = 0.80, 0.88, 0.05, 0.3, 0.95


def judge_targets(rows: dict[str, dict], searched: str, per_seed: list[dict], r2: dict[int, float]) -> list[dict]:
    """The targets of the configuration whose g* row is ``searched`` (``rows``: table rows by method, both
    splits; ``per_seed``: its ``search_vs_random`` records; ``r2``: its searches' leave-one-out R^2 by training
    seed). Empty when the row has not been evaluated."""
    if searched not in rows or not rows[searched]["seeds"]:
        return []
    out = []

    def add(key: str, target: str, stat: dict, met: bool | None, shown: str | None = None) -> None:
        out.append({"key": key, "target": target, **stat, "met": met, "interval_verdict": shown})

    for split, threshold in (("ood", OOD_TARGET), ("id", ID_TARGET)):
        stat = rate(rows, Term(searched, split))
        add(split, f"{split.upper()} transfer >= {threshold}", stat,
            None if stat["ours"] is None else stat["ours"] >= threshold, verdict(stat, threshold))
    gap = difference(rows, Term(searched, "ood"), Term(searched, "id"))
    add("gap", f"stretch: OOD within {GAP_STRETCH} of ID", gap,
        None if gap["ours"] is None else gap["ours"] >= -GAP_STRETCH, verdict(gap, -GAP_STRETCH))
    percentiles = {r["train_seed"]: r["percentile"] for r in per_seed}
    for key, values, threshold, target in (
            ("r2", r2, R2_TARGET, f"search leave-one-out R^2 >= {R2_TARGET} on every seed"),
            ("percentile", percentiles, PERCENTILE_TARGET,
             f"g* above >= {PERCENTILE_TARGET:.0%} of random graphs (OOD) on every seed")):
        values = {seed: v for seed, v in sorted(values.items()) if v is not None}
        add(key, target, {"ours": min(values.values()) if values else None, "per_seed": values},
            all(v >= threshold for v in values.values()) if values else None)
    return out


def targets_markdown(configurations: list[tuple[str, list[dict]]], preset: str) -> str:
    """One table per configuration that has results."""

    def iv(v):
        return "n/a" if v is None else f"[{v[0]:.2f}, {v[1]:.2f}]"

    lines = [f"### Issue 27's targets ({preset} preset, transfer rate; rules in `causal_act/study/targets.py`)", ""]
    for name, targets in configurations:
        seeds = sorted({int(s) for t in targets for s in t.get("paired_seeds", [])})
        lines += [f"**{name}** (training seeds {' '.join(map(str, seeds)) or '-'})", "",
                  "| target | ours | per seed | seed 95% | episode 95% | met (mean) | interval verdict |",
                  "|---|---|---|---|---|---|---|"]
        for t in targets:
            per_seed = t.get("per_seed")
            per_seed = " / ".join(f"{v:.3f}" for v in (per_seed.values() if isinstance(per_seed, dict)
                                                      else per_seed or []))
            ours = "missing" if t["ours"] is None else f"{t['ours']:.3f}"
            met = "n/a" if t["met"] is None else ("**yes**" if t["met"] else "**no**")
            lines.append(f"| {t['target']} | {ours} | {per_seed} | {iv(t.get('seed_t95'))} | "
                         f"{iv(t.get('episode95'))} | {met} | {t['interval_verdict'] or ''} |")
        lines.append("")
    lines.append("Per-seed targets show the lowest seed in `ours`. Interval verdict: holds / contradicted / not shown "
                 "against the threshold (`findings.verdict`).")
    return "\n".join(lines) + "\n"
