"""Tables 1 and 2 of the paper from the study's evaluation files: markdown, CSV, JSON and bar charts.

A cell is the mean over training seeds of that seed's rate, with two intervals: a 95% t-interval over the
training seeds (the seed-to-seed spread the paper's claims are about; n/a with one seed) and the pooled 95%
Wilson interval over all episodes of all seeds (the episode-level noise alone). The paper's numbers (3 seeds x
50 episodes) sit in the row under ours. A row whose evaluations are missing is shown with what is missing.
"""

from __future__ import annotations

import csv
import io
import json
from datetime import datetime
from pathlib import Path

import numpy as np

from causal_act.evaluation.stats import t_interval, wilson_interval
from causal_act.study.costs import format_duration
from causal_act.study.findings import Term, difference, findings_markdown, judge_findings
from causal_act.study.methods import (
    CONFIGURATIONS,
    EXTRA_METHOD_NAMES,
    EXTRA_METHODS,
    METHOD_NAMES,
    PAPER_CONFIGURATION,
    TABLE1_METHODS,
    search_model,
)
from causal_act.study.search_vs_random import figure as search_vs_random_figure
from causal_act.study.search_vs_random import markdown as search_vs_random_markdown
from causal_act.study.search_vs_random import search_diagnostics, search_vs_random
from causal_act.study.stage import KINDS, STAGES_DIR
from causal_act.study.targets import judge_targets, targets_markdown
from causal_act.utils.io import atomic_path, write_json_atomic

METRICS = ("touched", "lifted", "transfer")  # the paper's column names
EVAL_KEYS = {"touched": "touched", "lifted": "lifted", "transfer": "transferred"}  # in evaluation summaries
SPLITS = ("ood", "id")
SPLIT_TITLES = {"ood": "OOD (clean)", "id": "ID (training scene)"}
PAPER_SEEDS, PAPER_EPISODES = 3, 50
# Tables 1 and 2 of the paper: (touched, lifted, transfer); ID only for ACT and Causal-ACT.
PAPER: dict[str, dict[str, tuple[float, float, float]]] = {
    "ACT": {"ood": (0.87, 0.54, 0.23), "id": (0.99, 0.96, 0.89)},
    "Causal-ACT": {"ood": (0.88, 0.84, 0.82), "id": (0.96, 0.96, 0.96)},
    "ACT + DR (k=inf)": {"ood": (0.75, 0.59, 0.34)},
    "ACT + DR (k=6)": {"ood": (0.87, 0.70, 0.48)},
    "ACT + DR (k=3)": {"ood": (0.98, 0.91, 0.61)},
    "ACT + DR (k=0)": {"ood": (1.00, 0.98, 0.91)},
    "Causal-ACT (random graph)": {"ood": (0.91, 0.82, 0.48)},
    "Causal-ACT (full graph)": {"ood": (0.10, 0.08, 0.02)},
}
NOISE_NOTE = ("Cells: mean over training seeds, t[...] = 95% t-interval over training seeds (n/a with one "
              "seed), W[...] = pooled 95% Wilson interval over all episodes (episode-level noise only).")


def cell(evals: list[dict], metric: str) -> dict:
    """One table cell from the evaluation records of one method and split (one per training seed)."""
    key = EVAL_KEYS[metric]
    rates = [e[key]["rate"] for e in evals]
    k, n = sum(e[key]["successes"] for e in evals), sum(e[key]["n"] for e in evals)
    lo, hi = wilson_interval(k, n)
    return {"mean": round(sum(rates) / len(rates), 4), "seed_t95": t_interval(rates),
            "pooled_wilson95": [round(lo, 4), round(hi, 4)], "successes": k, "episodes": n,
            "per_seed": {str(e["train_seed"]): e[key]["rate"] for e in evals},
            "per_seed_counts": {str(e["train_seed"]): [e[key]["successes"], e[key]["n"]] for e in evals}}


def build_rows(rows: list[dict], methods=METHOD_NAMES, splits=SPLITS) -> list[dict]:
    """Table rows from the planned evaluation files (``rows``: method, train_seed, split, file; a row marked
    ``stale`` counts as missing: its file measured another model than the one the row will have)."""
    out = []
    for method in methods:
        planned = [r for r in rows if r["method"] == method]
        row: dict = {"method": method, "seeds": [], "missing": []}
        for split in splits:
            wanted = [r for r in planned if r["split"] == split]
            if not wanted:
                continue
            found = []
            for r in wanted:
                path = Path(r["file"])
                if path.is_file() and not r.get("stale"):
                    found.append(json.loads(path.read_text()))
                else:
                    row["missing"].append({"train_seed": r["train_seed"], "split": split})
            if found:
                cells = {m: cell(found, m) for m in METRICS}
                row[split] = {m: c["mean"] for m, c in cells.items()}
                row[f"{split}_intervals"] = cells
                row[f"{split}_seeds"] = [e["train_seed"] for e in found]
                row[f"{split}_episodes_per_seed"] = sorted({e["episodes"] for e in found})
            else:
                row[split] = None
        row["seeds"] = sorted({s for split in splits for s in row.get(f"{split}_seeds", [])})
        paper = PAPER.get(method, {})
        row["paper"] = {split: dict(zip(METRICS, paper[split])) for split in splits if split in paper}
        out.append(row)
    return out


def _fmt(row: dict, split: str, metric: str) -> str:
    cells = row.get(f"{split}_intervals")
    if not cells:
        return "missing"
    c = cells[metric]
    t = "[n/a]" if c["seed_t95"] is None else f"[{c['seed_t95'][0]:.2f}, {c['seed_t95'][1]:.2f}]"
    w = c["pooled_wilson95"]
    return f"**{c['mean']:.2f}** t{t} W[{w[0]:.2f}, {w[1]:.2f}]"


def markdown(rows: list[dict], splits: tuple[str, ...], title: str) -> str:
    head = ["method", "seeds x episodes"] + [f"{s.upper()} {m}" for s in splits for m in METRICS]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        eps = sorted({e for s in splits for e in row.get(f"{s}_episodes_per_seed", [])})
        size = f"{len(row['seeds'])} x {'/'.join(map(str, eps)) or '0'}"
        lines.append("| " + " | ".join([row["method"], size] + [_fmt(row, s, m) for s in splits for m in METRICS])
                     + " |")
        paper = row["paper"]
        if not paper:  # a row outside the paper's tables
            continue
        lines.append("| " + " | ".join(["*paper*", f"{PAPER_SEEDS} x {PAPER_EPISODES}"] + [
            f"{paper[s][m]:.2f}" if s in paper else "" for s in splits for m in METRICS]) + " |")
    lines += ["", NOISE_NOTE]
    missing = [f"{r['method']}: " + ", ".join(f"seed {m['train_seed']} {m['split'].upper()}" for m in r["missing"])
               for r in rows if r["missing"]]
    if missing:
        lines += ["", "Missing evaluations (not yet run): " + "; ".join(missing) + "."]
    return "\n".join(lines) + "\n"


def csv_text(rows: list[dict], splits: tuple[str, ...]) -> str:
    """Long format: one line per (method, source, split, metric)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "source", "split", "metric", "mean", "seed_t95_lo", "seed_t95_hi", "wilson95_lo",
                "wilson95_hi", "train_seeds", "episodes"])
    for row in rows:
        for split in splits:
            for m in METRICS:
                c = (row.get(f"{split}_intervals") or {}).get(m)
                if c is None:
                    w.writerow([row["method"], "ours", split, m, "", "", "", "", "", "", ""])
                else:
                    t = c["seed_t95"] or ["", ""]
                    w.writerow([row["method"], "ours", split, m, c["mean"], t[0], t[1], *c["pooled_wilson95"],
                                " ".join(map(str, row[f"{split}_seeds"])), c["episodes"]])
                if split in row["paper"]:
                    w.writerow([row["method"], "paper", split, m, row["paper"][split][m], "", "", "", "",
                                PAPER_SEEDS, PAPER_SEEDS * PAPER_EPISODES])
    return buf.getvalue()


def bar_chart(path: Path, rows: list[dict], splits: tuple[str, ...], title: str) -> None:
    """Ours as bars with the pooled Wilson interval (and the seed interval as a thick line), the paper as x."""
    import matplotlib  # only for the figure: slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(splits), figsize=(max(6, 1.6 * len(rows)) * len(splits), 4), squeeze=False)
    width = 0.8 / len(METRICS)
    colors = ("#9ecae1", "#4292c6", "#08519c")
    for ax, split in zip(axes[0], splits):
        shown = [r for r in rows if split in r["paper"] or r.get(f"{split}_intervals")]
        x = np.arange(len(shown))
        for j, (m, color) in enumerate(zip(METRICS, colors)):
            xs = x + (j - 1) * width
            for xi, row in zip(xs, shown):
                c = (row.get(f"{split}_intervals") or {}).get(m)
                if c is not None:
                    lo, hi = c["pooled_wilson95"]
                    ax.bar(xi, c["mean"], width, color=color, label=m if xi == xs[0] else None)
                    ax.errorbar(xi, c["mean"], yerr=[[c["mean"] - lo], [hi - c["mean"]]], color="k", capsize=2, lw=0.8)
                    if c["seed_t95"] is not None:
                        ax.vlines(xi, *c["seed_t95"], color="tab:orange", lw=3, alpha=0.8)
                if split in row["paper"]:
                    ax.plot(xi, row["paper"][split][m], "kx", ms=7, label="paper" if (j, xi) == (0, xs[0]) else None)
        for xi, row in zip(x, shown):
            if not row.get(f"{split}_intervals"):
                ax.text(xi, 0.02, "missing", ha="center", va="bottom", fontsize=8, color="tab:red")
        ax.set_xticks(x, [r["method"].replace(" (", "\n(") for r in shown], fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success rate")
        ax.set_title(SPLIT_TITLES[split])
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title + " (bars: ours with pooled Wilson 95%; orange: t-interval over seeds; x: paper)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def stage_times(out: Path) -> list[dict]:
    """Time of every finished stage (from OUT/stages/*.json), with the machine and threads it ran on.

    ``wall_seconds`` is the stage's last run. A training stage also has ``train_seconds``, the training's own
    time summed over every piece of it: a killed training continues from RUN/last (another session, or a run
    trained elsewhere and copied in), so its last stage run alone can be seconds long. ``jobs`` (stages run at
    once) is recorded from this version on; older records have only ``threads`` (cores / jobs).
    """
    times = []
    for path in sorted((out / STAGES_DIR).glob("*.json")):
        rec = json.loads(path.read_text())
        train_seconds = (rec.get("result") or {}).get("train_seconds") if rec.get("kind") == "train" else None
        times.append({"stage": rec.get("stage", path.stem), "kind": rec.get("kind"),
                      "wall_seconds": rec.get("wall_seconds"), "train_seconds": train_seconds,
                      "machine": (rec.get("machine") or {}).get("cpu"), "jobs": rec.get("jobs"),
                      "threads": rec.get("threads"), "started": rec.get("started"), "finished": rec.get("finished")})
    return times


STAGE_TIME_FIELDS = ["stage", "kind", "wall_seconds", "train_seconds", "machine", "jobs", "threads", "started",
                     "finished"]


def _stage_seconds(t: dict) -> float:
    return t["train_seconds"] or t["wall_seconds"] or 0.0


def _elapsed_seconds(times: list[dict]) -> float:
    """Wall clock during which at least one stage's last run was running (the union of [started, finished])."""
    spans = sorted((datetime.fromisoformat(t["started"]), datetime.fromisoformat(t["finished"]))
                   for t in times if t.get("started") and t.get("finished"))
    total, end = 0.0, None
    for a, b in spans:
        if end is None or a > end:
            total, end = total + (b - a).total_seconds(), b
        elif b > end:
            total, end = total + (b - end).total_seconds(), b
    return total


def stage_times_markdown(times: list[dict]) -> str:
    """Time per kind of stage (how many, the total, the longest), per machine, and every stage."""
    lines = ["| stage kind | stages | total time | longest |", "|---|---|---|---|"]
    total = 0.0
    for kind in KINDS:
        walls = [_stage_seconds(t) for t in times if t["kind"] == kind]
        if walls:
            total += sum(walls)
            lines.append(f"| {kind} | {len(walls)} | {format_duration(sum(walls))} | {format_duration(max(walls))} |")
    lines.append(f"| all | {len(times)} | {format_duration(total)} | |")
    lines.append("\ntrain: each training's own time, summed over its resumed pieces (RUN's `train_seconds`); "
                 "the other kinds: the stage's wall time. The total is stage time, not elapsed time: with "
                 f"`--jobs 2` two stages run at once. Elapsed while the stages' last runs ran: "
                 f"{format_duration(_elapsed_seconds(times))} (a training resumed over several sessions counts "
                 "only its last piece there).")
    machines = sorted({t.get("machine") or "not recorded" for t in times})
    lines += ["", "| machine | stages | stage time |", "|---|---|---|"]
    for m in machines:
        mine = [t for t in times if (t.get("machine") or "not recorded") == m]
        lines.append(f"| {m} | {len(mine)} | {format_duration(sum(_stage_seconds(t) for t in mine))} |")
    lines += ["", "| stage | time | jobs x threads | machine | finished |", "|---|---|---|---|---|"]
    for t in sorted(times, key=lambda t: t.get("finished") or ""):
        layout = f"{t.get('jobs') or '?'} x {t.get('threads') or '?'}"
        lines.append(f"| {t['stage']} | {format_duration(_stage_seconds(t))} | {layout} | {t.get('machine') or '?'} "
                     f"| {(t.get('finished') or '?')[:16].replace('T', ' ')} |")
    lines.append("\njobs x threads (of the stage's last run): stages run at once x torch threads per stage (`?`: not "
                 "recorded, older records; on 2 cores, 1 thread means `--jobs 2`).")
    return "\n".join(lines) + "\n"


def extra_comparisons(extras: list[dict], paper_rows: list[dict]) -> list[dict]:
    """Each extra row against the rows it is read against (its ``compare_to``), split by split: the transfer
    difference on the training seeds both have (``findings.difference``: per seed, seed and episode
    intervals). No verdict: these rows answer questions the paper does not ask."""
    by_name = {r["method"]: r for r in paper_rows + extras}
    out = []
    for spec in EXTRA_METHODS:
        if spec.name not in by_name:
            continue
        for other in spec.compare_to:
            for split in SPLITS:
                stat = difference(by_name, Term(spec.name, split), Term(other, split))
                out.append({"row": spec.name, "against": other, "split": split, **stat})
    return out


def comparisons_markdown(comparisons: list[dict]) -> str:
    if not comparisons:
        return ""
    lines = ["", "Paired differences of transfer rates (this row minus the other, on the training seeds both "
             "have and the same evaluation seeds):", "",
             "| row | minus | split | seeds | difference | per seed | seed 95% | episode 95% |", "|" + "---|" * 8]
    for c in comparisons:
        if c["ours"] is None:
            cells = ["not run yet", "", "", ""]
        else:
            seed = "n/a" if c["seed_t95"] is None else "[{:+.2f}, {:+.2f}]".format(*c["seed_t95"])
            cells = [f"{c['ours']:+.3f}", " / ".join(f"{d:+.3f}" for d in c["per_seed"]), seed,
                     "[{:+.2f}, {:+.2f}]".format(*c["episode95"])]
        seeds = " ".join(map(str, c.get("paired_seeds", [])))
        lines.append("| " + " | ".join([c["row"], c["against"], c["split"].upper(), seeds, *cells]) + " |")
    lines += ["", "Episode 95%: Newcombe's interval of the difference of the pooled rates (conservative: the rows "
              "share their evaluation seeds); seed 95%: a t-interval over training seeds (n/a with one)."]
    return "\n".join(lines) + "\n"


def write_tables(out: Path, rows: list[dict], preset: str) -> dict:
    """Write table1/table2 (.md, .csv, .json, .png), findings (.md, .json) and stage_times.csv under ``out``."""
    out = Path(out)
    written = []
    result = {}
    for name, methods, splits, title in (
        ("table1", TABLE1_METHODS, ("ood", "id"), f"Table 1 ({preset} preset): ACT and Causal-ACT"),
        ("table2", METHOD_NAMES, ("ood",), f"Table 2 ({preset} preset): out-of-distribution success, all methods"),
    ):
        table = build_rows(rows, methods, splits)
        for suffix, text in ((".md", markdown(table, splits, title)), (".csv", csv_text(table, splits))):
            with atomic_path(out / f"{name}{suffix}") as tmp:
                tmp.write_text(text)
        write_json_atomic(out / f"{name}.json", {"preset": preset, "note": NOISE_NOTE, "rows": table})
        bar_chart(out / f"{name}.png", table, splits, title)
        written += [str(out / f"{name}{s}") for s in (".md", ".csv", ".json", ".png")]
        result[name] = table
    paper_rows = build_rows(rows, METHOD_NAMES, SPLITS)
    extras = [r for r in build_rows(rows, EXTRA_METHOD_NAMES, SPLITS) if r["seeds"]]  # written once one exists
    if extras:
        title = f"Rows outside the paper's tables ({preset} preset)"
        comparisons = extra_comparisons(extras, paper_rows)
        with atomic_path(out / "extras.md") as tmp:
            tmp.write_text(markdown(extras, ("ood", "id"), title) + comparisons_markdown(comparisons))
        write_json_atomic(out / "extras.json", {"preset": preset, "note": NOISE_NOTE, "rows": extras,
                                                "comparisons": comparisons})
        written += [str(out / "extras.md"), str(out / "extras.json")]
    by_name = {r["method"]: r for r in paper_rows + extras}
    targets, other_findings = [], []
    for c in CONFIGURATIONS:
        searched = search_vs_random(rows, out / STAGES_DIR, c.searched, c.random)
        r2 = {seed: search_diagnostics(out / STAGES_DIR, search_model(c.searched.model), seed).get("r2_loo")
              for seed in (by_name.get(c.searched.name) or {}).get("seeds", [])}
        judged = judge_targets(by_name, c.searched.name, searched, r2)
        if judged:
            targets.append((c.searched.name, judged))
        if c != PAPER_CONFIGURATION and by_name.get(c.searched.name):  # the paper's findings, read on its rows
            other_findings.append((c, judge_findings(paper_rows + extras, c.searched.name, c.random.name,
                                                     c.full.name)))
        if searched:
            with atomic_path(out / f"{c.stem}.md") as tmp:
                tmp.write_text(search_vs_random_markdown(searched, preset, c.searched.name))
            write_json_atomic(out / f"{c.stem}.json", {"preset": preset, "seeds": searched})
            search_vs_random_figure(searched, out / f"{c.stem}.png", preset)
            written += [str(out / f"{c.stem}{ext}") for ext in (".md", ".json", ".png")]
    if targets:
        with atomic_path(out / "targets.md") as tmp:
            tmp.write_text(targets_markdown(targets, preset))
        write_json_atomic(out / "targets.json", {"preset": preset, "configurations": dict(targets)})
        written += [str(out / "targets.md"), str(out / "targets.json")]
    findings = judge_findings(paper_rows)
    text = findings_markdown(findings, preset)
    for c, judged in other_findings:
        text += "\n" + findings_markdown(judged, preset, f"{c.searched.name} as Causal-ACT, {c.random.name} and "
                                                        f"{c.full.name} as its random and full graphs")
    with atomic_path(out / "findings.md") as tmp:
        tmp.write_text(text)
    write_json_atomic(out / "findings.json", {"preset": preset, "findings": findings, "configurations": {
        c.searched.name: judged for c, judged in other_findings}})
    written += [str(out / "findings.md"), str(out / "findings.json")]
    times = stage_times(out)
    with atomic_path(out / "stage_times.csv") as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=STAGE_TIME_FIELDS)
            w.writeheader()
            w.writerows(times)
    with atomic_path(out / "stage_times.md") as tmp:
        tmp.write_text(stage_times_markdown(times))
    written += [str(out / "stage_times.csv"), str(out / "stage_times.md")]
    return {"files": written, "rows_with_missing_evals": [r["method"] for t in result.values() for r in t
                                                          if r["missing"]]}
