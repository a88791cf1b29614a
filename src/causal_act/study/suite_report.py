"""The shift suite's table (issue 44): every suite row on the ID scene, `clean` and each final shift.

`write_suite(out, cells)` reads the evaluation records the plan names (`cells`: method, train_seed, split, scene,
file) and writes OUT/suite.json (for machines), OUT/suite.md and OUT/suite.png (for people: every row's mean
transfer in every scene, one coloured cell each). A row holds, for the ID scene and
every shift (clean counted as a removal shift), the mean transfer over training seeds, its 95% t-interval over
seeds and the pooled Wilson interval over episodes; `worst_clutter_shift` is the row's lowest clutter-family
mean (removal, move, recolour, unseen, added, near), the number a user's cluttered table is judged by; lighting,
table and camera shifts are reported apart. The random graphs of one density are also pooled into one row
(`SUITE_GROUPS`: a seed's value is the mean over its graphs). Missing cells are listed, never filled.

`budget_comparison` is issue 45's rule, fixed before its results: does the 3,000-episode search's g* (row `se`)
beat the adapted random graphs of both densities, and do the <= 50-episode search (`s48`) and the
demonstration graph (`demo`, no rollout) come within `BUDGET_MARGIN` of it? Each comparison is paired by training
seed on a seed's worst clutter shift (its lowest clutter-family rate) and on ID, with a 95% t-interval over
seeds; "beats" means the interval of the difference lies above 0.
"""

from __future__ import annotations

import json
from pathlib import Path

from causal_act.evaluation.stats import t_interval
from causal_act.seeds import ID_SCENE, OOD_SCENE
from causal_act.sim.suite import SHIFTS
from causal_act.study.methods import SUITE_GROUPS, method_by_name
from causal_act.study.tables import cell
from causal_act.utils.io import atomic_path, write_json_atomic

ID_SPLIT, CLEAN_SPLIT = "id", "ood"
FAMILY = {f"shift-{s.name}": s.family for s in SHIFTS} | {CLEAN_SPLIT: "removal"}
CLUTTER = {f"shift-{s.name}": s.clutter for s in SHIFTS} | {CLEAN_SPLIT: True}
SHIFT_LABEL = {f"shift-{s.name}": s.name for s in SHIFTS} | {CLEAN_SPLIT: OOD_SCENE}


def _records(cells: list[dict]) -> tuple[dict, list[dict]]:
    """{(method, split): [records]} of the files on disk, and the cells missing."""
    found: dict[tuple[str, str], list[dict]] = {}
    missing = []
    for c in cells:
        path = Path(c["file"])
        if path.is_file():
            found.setdefault((c["method"], c["split"]), []).append(json.loads(path.read_text()))
        else:
            missing.append({k: c[k] for k in ("method", "train_seed", "split")})
    return found, missing


def _entry(split: str, cell_: dict) -> dict:
    return {"shift": SHIFT_LABEL.get(split, split), "family": FAMILY.get(split, "id"), "clutter": CLUTTER.get(split),
            "mean": cell_["mean"], "seed_t95": cell_["seed_t95"], "pooled_wilson95": cell_["pooled_wilson95"],
            "per_seed": cell_["per_seed"], "episodes": cell_["episodes"]}


def _row(method: str, alias: str, by_split: dict[str, list[dict]]) -> dict:
    row: dict = {"method": method, "alias": alias}
    seeds = sorted({r["train_seed"] for records in by_split.values() for r in records})
    row["seeds"] = seeds
    shifts = {}
    for split, records in by_split.items():
        entry = _entry(split, cell(records, "transfer"))
        if split == ID_SPLIT:
            row["id"] = entry["mean"]
            row["id_intervals"] = entry
        else:
            shifts[entry["shift"]] = entry
    row["shifts"] = shifts
    clutter = {k: v for k, v in shifts.items() if v["clutter"]}
    if clutter and len(clutter) < sum(CLUTTER.values()):  # a worst over some shifts only would flatter the row
        row["worst_clutter_shift"] = None
        row["worst_clutter_shift_name"] = f"incomplete: {len(clutter)} of {sum(CLUTTER.values())} clutter shifts"
    elif clutter:
        worst = min(clutter, key=lambda k: clutter[k]["mean"])
        row["worst_clutter_shift"] = clutter[worst]["mean"]
        row["worst_clutter_shift_name"] = worst
        row["worst_clutter_shift_intervals"] = clutter[worst]
    return row


def _pooled_records(records_by_method: list[list[dict]]) -> list[dict]:
    """One record per training seed: the mean over the group's graphs (successes and episodes summed)."""
    by_seed: dict[int, list[dict]] = {}
    for records in records_by_method:
        for r in records:
            by_seed.setdefault(r["train_seed"], []).append(r)
    out = []
    for seed, rs in sorted(by_seed.items()):
        k, n = sum(r["transferred"]["successes"] for r in rs), sum(r["transferred"]["n"] for r in rs)
        out.append({"train_seed": seed, "episodes": n, **{key: {"rate": k / n, "successes": k, "n": n}
                                                          for key in ("transferred", "touched", "lifted")}})
    return out


BUDGET_MARGIN = 0.03  # issue 45: a cheap graph "comes within 0.03" of the 3,000-episode one
SEARCHED, CHEAP = "se", ("s48", "demo")  # aliases: g* + erasing; the 48-episode search's and the demonstrations'


def _seed_values(row: dict) -> dict[str, dict[str, float]]:
    """{seed: {"worst_clutter": its lowest clutter-shift rate, "id": its ID rate}} for the seeds with every
    clutter shift and ID measured."""
    clutter = [v for v in row["shifts"].values() if v["clutter"]]
    ids = row.get("id_intervals", {}).get("per_seed", {})
    out = {}
    for seed in ids:
        rates = [v["per_seed"].get(seed) for v in clutter]
        if rates and None not in rates and len(clutter) == sum(CLUTTER.values()):
            out[seed] = {"worst_clutter": min(rates), "id": ids[seed]}
    return out


def _paired(a: dict, b: dict, key: str) -> dict:
    seeds = sorted(set(a) & set(b), key=int)
    diffs = [a[s][key] - b[s][key] for s in seeds]
    return {"seeds": [int(s) for s in seeds], "mean": round(sum(diffs) / len(diffs), 4) if diffs else None,
            "t95": t_interval(diffs, bounds=(-1.0, 1.0))}


def budget_comparison(rows: list[dict]) -> dict:
    """Issue 45's comparison of the searched graph, the cheap ones and the adapted random graphs (module doc)."""
    by_alias = {r["alias"]: _seed_values(r) for r in rows}
    searched = by_alias.get(SEARCHED)
    if not searched:
        return {"verdict": f"not measured yet: row {SEARCHED!r} has no complete seed"}
    out: dict = {"margin": BUDGET_MARGIN, "searched": SEARCHED, "versus_random": {}, "cheap": {}}
    for group, aliases in SUITE_GROUPS.items():
        random = by_alias.get("+".join(aliases))
        if random:
            cmp = {key: _paired(searched, random, key) for key in ("worst_clutter", "id")}
            t = cmp["worst_clutter"]["t95"]
            out["versus_random"][group] = {**cmp, "beats": bool(t and t[0] > 0)}
    for alias in CHEAP:
        cheap = by_alias.get(alias)
        if cheap:
            cmp = {key: _paired(cheap, searched, key) for key in ("worst_clutter", "id")}
            out["cheap"][alias] = {**cmp, "within": all(c["mean"] is not None and c["mean"] >= -BUDGET_MARGIN
                                                        for c in cmp.values())}
    seeds = min((len(v["worst_clutter"]["seeds"]) for v in out["versus_random"].values()), default=0)
    if len(out["versus_random"]) < len(SUITE_GROUPS) or seeds < 2:
        out["verdict"] = "not enough seeds yet (the rule needs both random groups on at least two seeds)"
    elif all(v["beats"] for v in out["versus_random"].values()):
        within = [a for a, v in out["cheap"].items() if v["within"]]
        out["verdict"] = (f"the search is worth it, and {' and '.join(within)} come(s) within {BUDGET_MARGIN}"
                          if within else "the search is worth it, but no cheap graph comes within the margin")
    else:
        out["verdict"] = "the choice of graph does not matter here: the recommended configuration needs no search"
    return out


def build_suite(cells: list[dict]) -> dict:
    found, missing = _records(cells)
    methods = list(dict.fromkeys(c["method"] for c in cells))
    rows = []
    for method in methods:
        by_split = {split: recs for (m, split), recs in found.items() if m == method}
        if by_split:
            rows.append(_row(method, method_by_name(method).alias, by_split))
    for group, aliases in SUITE_GROUPS.items():
        members = [method_by_name(a).name for a in aliases]
        if not any(m in methods for m in members):
            continue
        splits = {split for (m, split) in found if m in members}
        by_split = {split: _pooled_records([found.get((m, split), []) for m in members]) for split in splits}
        complete = all(len({r["train_seed"] for r in found.get((m, split), [])}) > 0
                       for m in members for split in splits)
        if by_split:
            rows.append({**_row(group, "+".join(aliases), by_split), "pooled_from": members,
                         "complete": complete})
    return {"id_scene": ID_SCENE, "clutter_families": sorted({s.family for s in SHIFTS if s.clutter} | {"removal"}),
            "rows": rows, "budget": budget_comparison(rows), "missing": missing,
            "note": "mean transfer over training seeds; seed_t95: 95% t-interval over training seeds (None with "
                    "one seed); pooled_wilson95: over all episodes; worst_clutter_shift: the lowest clutter-family "
                    "shift's mean (clean counts as removal)"}


def _fmt(entry: dict | None) -> str:
    if entry is None:
        return ""
    t = entry["seed_t95"]
    return f"{entry['mean']:.2f}" + (f" [{t[0]:.2f}, {t[1]:.2f}]" if t else "")


def _fmt_diff(d: dict) -> str:
    if d["mean"] is None:
        return "no common seed"
    t = d["t95"]
    return f"{d['mean']:+.2f}" + (f" [{t[0]:+.2f}, {t[1]:+.2f}]" if t else "") + f", {len(d['seeds'])} seed(s)"


def markdown(suite: dict) -> str:
    rows = suite["rows"]
    clutter = [f"shift-{s.name}" for s in SHIFTS if s.clutter]
    other = [f"shift-{s.name}" for s in SHIFTS if not s.clutter]
    lines = ["# The shift suite: transfer on the final split", "",
             "Mean transfer over training seeds [95% t-interval over seeds]; each row on the same final seeds in "
             "every scene (docs/suite.md). Worst: the row's lowest clutter shift (clean counts as removal).", ""]
    for title, splits in (("Clutter shifts", [CLEAN_SPLIT, *clutter]), ("Lighting, table and camera", other)):
        names = [SHIFT_LABEL[s] for s in splits]
        lines += [f"## {title}", "", "| method | seeds | ID | " + " | ".join(names) +
                  (" | worst |" if title.startswith("Clutter") else " |"),
                  "|---" * (len(names) + 3 + title.startswith("Clutter")) + "|"]
        for r in rows:
            cells = [_fmt(r["shifts"].get(n)) for n in names]
            worst = (f" | {_fmt(r.get('worst_clutter_shift_intervals'))} ({r.get('worst_clutter_shift_name', '')})"
                     if title.startswith("Clutter") else "")
            lines.append(f"| {r['method']} | {len(r['seeds'])} | {_fmt(r.get('id_intervals'))} | "
                         + " | ".join(cells) + worst + " |")
        lines.append("")
    budget = suite.get("budget", {})
    lines += ["## The graph's search, at a real robot's budget (issue 45)", "",
              "Paired by training seed, on a seed's worst clutter shift [95% t-interval over seeds]: "
              f"verdict: **{budget.get('verdict', 'not measured')}**.", ""]
    for group, v in budget.get("versus_random", {}).items():
        lines.append(f"- g* (3,000 episodes) minus {group}: {_fmt_diff(v['worst_clutter'])} "
                     f"(ID {_fmt_diff(v['id'])}); beats: {v['beats']}")
    for alias, v in budget.get("cheap", {}).items():
        lines.append(f"- {alias} minus g* (3,000 episodes): {_fmt_diff(v['worst_clutter'])} "
                     f"(ID {_fmt_diff(v['id'])}); within {budget['margin']}: {v['within']}")
    lines.append("")
    if suite["missing"]:
        lines += [f"Missing cells (not yet run): {len(suite['missing'])}.", ""]
    return "\n".join(lines)


def heatmap(path: Path, suite: dict) -> None:
    """Every row's mean transfer on the ID scene, `clean` and each shift (clutter shifts, then lighting, table and
    camera), one cell each, coloured from red (0) to green (1) and written in; a blank cell is not yet run."""
    import matplotlib  # only for the figure: slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = suite["rows"]
    splits = [CLEAN_SPLIT, *(f"shift-{s.name}" for s in SHIFTS if s.clutter),
              *(f"shift-{s.name}" for s in SHIFTS if not s.clutter)]
    columns = ["ID", *(SHIFT_LABEL[s] for s in splits)]
    values = np.full((len(rows), len(columns)), np.nan)  # (rows, 1 + shifts)
    for i, r in enumerate(rows):
        entries = [r.get("id_intervals"), *(r["shifts"].get(SHIFT_LABEL[s]) for s in splits)]
        values[i] = [e["mean"] if e else np.nan for e in entries]
    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * len(columns) + 4.5, 0.9 + 0.32 * len(rows)))
    ax.imshow(np.ma.masked_invalid(values), cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    for (i, j), v in np.ndenumerate(values):
        if not np.isnan(v):
            ax.text(j, i, f"{v:.2f}"[1:] if v < 1 else "1.0", ha="center", va="center", fontsize=6.5)
    ax.set_xticks(range(len(columns)), columns, rotation=60, ha="right", fontsize=7)
    def label(r: dict) -> str:  # the alias first (it tells the rows apart), then the name as far as it fits
        alias = r["alias"] if "pooled_from" not in r else r["alias"].split("_")[0] + " pooled"
        name = r["method"] if len(r["method"]) <= 64 else r["method"][:63] + "..."
        return f"{alias} ({len(r['seeds'])}): {name}"

    ax.set_yticks(range(len(rows)), [label(r) for r in rows], fontsize=6.5)
    clutter_end = 1 + 1 + sum(1 for s in SHIFTS if s.clutter)  # ID, clean, the clutter shifts
    for x in (0.5, clutter_end - 0.5):  # ID | clutter | lighting, table, camera
        ax.axvline(x, color="k", lw=1.2)
    ax.set_title("mean transfer on the final split (row: alias (training seeds): method); "
                 "ID | clutter | light, table, camera",
                 fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def write_suite(out: Path, cells: list[dict]) -> dict:
    suite = build_suite(cells)
    write_json_atomic(out / "suite.json", suite)
    with atomic_path(out / "suite.md") as tmp:
        tmp.write_text(markdown(suite))
    if suite["rows"]:
        heatmap(out / "suite.png", suite)
    return {"rows": len(suite["rows"]), "missing": len(suite["missing"])}
