"""The shift suite's table (issue 44): every suite row on the ID scene, `clean` and each final shift.

`write_suite(out, cells)` reads the evaluation records the plan names (`cells`: method, train_seed, split, scene,
file) and writes OUT/suite.json (for machines) and OUT/suite.md (for people). A row holds, for the ID scene and
every shift (clean counted as a removal shift), the mean transfer over training seeds, its 95% t-interval over
seeds and the pooled Wilson interval over episodes; `worst_clutter_shift` is the row's lowest clutter-family
mean (removal, move, recolour, unseen, added, near), the number a user's cluttered table is judged by; lighting,
table and camera shifts are reported apart. The random graphs of one density are also pooled into one row
(`SUITE_GROUPS`: a seed's value is the mean over its graphs). Missing cells are listed, never filled.
"""

from __future__ import annotations

import json
from pathlib import Path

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
    if clutter:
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
            "rows": rows, "missing": missing,
            "note": "mean transfer over training seeds; seed_t95: 95% t-interval over training seeds (None with "
                    "one seed); pooled_wilson95: over all episodes; worst_clutter_shift: the lowest clutter-family "
                    "shift's mean (clean counts as removal)"}


def _fmt(entry: dict | None) -> str:
    if entry is None:
        return ""
    t = entry["seed_t95"]
    return f"{entry['mean']:.2f}" + (f" [{t[0]:.2f}, {t[1]:.2f}]" if t else "")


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
    if suite["missing"]:
        lines += [f"Missing cells (not yet run): {len(suite['missing'])}.", ""]
    return "\n".join(lines)


def write_suite(out: Path, cells: list[dict]) -> dict:
    suite = build_suite(cells)
    write_json_atomic(out / "suite.json", suite)
    with atomic_path(out / "suite.md") as tmp:
        tmp.write_text(markdown(suite))
    return {"rows": len(suite["rows"]), "missing": len(suite["missing"])}
