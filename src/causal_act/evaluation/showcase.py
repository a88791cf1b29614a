"""The quickstart's first part: the shipped policies (models/) in the training scene and the OOD test scene.

    result = run_showcase("outputs/quickstart/shipped", episodes=50, workers=2)
    print(result["table"])

ACT and Causal-ACT (under its shipped searched graph) each run the same paired episodes in `distractors` (ID)
and `clean` (OOD): the first seeds of the final-evaluation range, the seeds the committed study evaluated on, so
that the table's 95% Wilson intervals sit beside the committed study's numbers (read from
results/<preset>/table1.json, not written here). Every run is an ordinary `evaluate` (resumable, one folder per
policy and scene, clean runs logged to OUT/ood_log.jsonl rather than the repository's results/ log). The first
seed of each is filmed, and the four films make one side-by-side MP4 and one contact-sheet PNG.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tqdm import tqdm

from causal_act.evaluation.graphs import resolve_graphs
from causal_act.evaluation.rollout import EPISODES_FILE, VIDEO_DIR, evaluate, load_policy
from causal_act.evaluation.shipped import MODELS_DIR, SHIPPED_POLICIES, ShippedPolicy
from causal_act.seeds import ID_SCENE, OOD_SCENE, SEED_RANGES
from causal_act.utils.io import read_jsonl, write_json_atomic

DEFAULT_EPISODES = 50  # a scene and policy: ACT's ID and OOD intervals (about 0.88 vs 0.19) do not overlap
SCENES = ((ID_SCENE, "ID"), (OOD_SCENE, "OOD"))
OOD_LOG = "ood_log.jsonl"  # in the showcase's folder: its clean runs are not the study's looks at the test scene
WHY = "quickstart: the shipped policies in the OOD test scene"
VIDEO_FILE = "side_by_side.mp4"
SHEET_FILE = "contact_sheet.png"
TABLE_FILE = "table.md"
RESULT_FILE = "showcase.json"
STUDY_TABLE = "table1.json"  # the committed study's Table 1, in results/<preset>/


def showcase_seeds(episodes: int, first: int | None = None) -> list[int]:
    """`episodes` final-evaluation seeds from `first` (default the range's first: the committed study's first
    paired episodes)."""
    lo, hi = SEED_RANGES["eval"]
    first = lo if first is None else first
    if episodes < 1 or not lo <= first <= first + episodes <= hi:
        raise ValueError(f"{episodes} episodes from seed {first} leave the final-evaluation seeds {lo}..{hi - 1}")
    return list(range(first, first + episodes))


def run_showcase(out: str | Path, episodes: int = DEFAULT_EPISODES, workers: int = 2,
                 models_dir: str | Path = MODELS_DIR, results_root: str | Path | None = None, videos: bool = True,
                 first_seed: int | None = None, ood_log: str | Path | None = None, why: str = WHY,
                 progress: bool = True) -> dict[str, Any]:
    """Evaluate every shipped policy in both scenes on the same seeds; write the table, the MP4 and the contact
    sheet under `out`; return {"table", "rows", "seeds", "video", "sheet"} (also in out/showcase.json).

    results_root: where the committed studies are (ROOT/<preset>/table1.json; default the results/ folder beside
    models_dir); a missing one shows n/a. first_seed: see `showcase_seeds`. ood_log (default out/ood_log.jsonl)
    and why: the log of the clean evaluations and the reason written there."""
    out = Path(out)
    results_root = Path(models_dir).parent / "results" if results_root is None else Path(results_root)
    ood_log = out / OOD_LOG if ood_log is None else ood_log
    seeds = showcase_seeds(episodes, first_seed)
    policies = [(shipped, _load_shipped(shipped, models_dir)) for shipped in SHIPPED_POLICIES]
    bar = tqdm(total=len(policies) * len(SCENES) * len(seeds), desc="part 1: shipped policies", unit="ep",
               disable=not progress)
    rows = []
    with bar:
        for shipped, policy in policies:
            graphs = [(None, None)] if shipped.graph is None else resolve_graphs(shipped.graph, policy)
            graph_name, graph = graphs[0]
            rates = {}
            for scene, split in SCENES:
                bar.set_description(f"part 1: {shipped.label} in {scene}")
                summary = evaluate(policy, scene, seeds, out / shipped.folder / scene, workers=workers,
                                   videos=1 if videos else 0, graph=graph, graph_name=graph_name,
                                   ood_log=ood_log, why=why, progress=bar if progress else False)
                rates[split] = summary["transferred"]
            preset = policy.extra.get("preset")
            rows.append({"policy": shipped.label, "model": str(shipped.path(models_dir)), "graph": graph_name,
                         "preset": preset, **rates,
                         "committed": committed_study(results_root / str(preset), shipped.study_row)})
    table = showcase_table(rows, seeds)
    result: dict[str, Any] = {"table": table, "rows": rows, "seeds": {"first": seeds[0], "count": len(seeds)}}
    if videos:
        from causal_act.visualize.side_by_side import contact_sheet, grid_video  # Pillow, imageio

        films = filmed_rollouts(out, seeds[0])
        result["video"] = str(grid_video(films, out / VIDEO_FILE))
        result["sheet"] = str(contact_sheet(films, out / SHEET_FILE, scale=2, font_size=18, title=(
            f"seed {seeds[0]}: the same episode for both policies in both scenes")))
    (out / TABLE_FILE).write_text(table + "\n")
    write_json_atomic(out / RESULT_FILE, result)
    return result


def _load_shipped(shipped: ShippedPolicy, models_dir: str | Path):
    path = shipped.path(models_dir)
    if not path.is_dir():
        raise FileNotFoundError(f"{path} not found: the shipped models are in the repository's {MODELS_DIR}/ "
                                "folder; run the quickstart from the repository's root")
    return load_policy(path)  # checks the weights' sha256


def filmed_rollouts(out: str | Path, seed: int) -> list:
    """The `Rollout` of the filmed `seed` of every shipped policy and scene in a showcase folder `out` (policies
    in `SHIPPED_POLICIES` order, the training scene first)."""
    from causal_act.visualize.side_by_side import Rollout  # Pillow, imageio: only for the pictures

    films = []
    for shipped in SHIPPED_POLICIES:
        for scene, split in SCENES:
            folder = Path(out) / shipped.folder / scene
            record = next(r for r in read_jsonl(folder / EPISODES_FILE) if r["seed"] == seed and r.get("video"))
            films.append(Rollout(shipped.label, f"{scene} ({split})", int(record["max_reward"]),
                                 folder / VIDEO_DIR / Path(record["video"]).name))
    return films


def committed_study(study_dir: Path, method: str) -> dict | None:
    """The committed study's transfer rates of row `method` (mean over training seeds, 95% t-interval over
    them) from study_dir/table1.json, or None when the file or the row is missing."""
    try:
        table = json.loads((study_dir / STUDY_TABLE).read_text())
    except (OSError, ValueError):
        return None
    row = next((r for r in table.get("rows", []) if r.get("method") == method), None)
    if row is None:
        return None
    cells = {}
    for split in ("id", "ood"):
        interval = (row.get(f"{split}_intervals") or {}).get("transfer") or {}
        cells[split.upper()] = {"rate": (row.get(split) or {}).get("transfer"), "t95": interval.get("seed_t95"),
                                "seeds": len(row.get(f"{split}_seeds") or []),
                                "episodes": (row.get(f"{split}_episodes_per_seed") or [None])[0]}
    return {"file": str(study_dir / STUDY_TABLE), "method": method, **cells}


def _rate(rate: float | None, interval: list[float] | None) -> str:
    if rate is None:
        return "n/a"
    return f"{rate:.2f}" + ("" if interval is None else f" [{interval[0]:.2f}, {interval[1]:.2f}]")


def showcase_table(rows: list[dict], seeds: list[int]) -> str:
    """Markdown: each policy's ID and OOD transfer rates beside the committed study's."""
    lines = ["| policy | ID transfer (`distractors`) | OOD transfer (`clean`) | committed study ID | "
             "committed study OOD |", "|---|---|---|---|---|"]
    sources = []
    for row in rows:
        committed = row["committed"] or {}
        cells = [_rate(row[s]["rate"], row[s]["wilson95"]) for s in ("ID", "OOD")]
        cells += [_rate((committed.get(s) or {}).get("rate"), (committed.get(s) or {}).get("t95"))
                  for s in ("ID", "OOD")]
        graph = "" if row["graph"] is None else f", {row['graph']} graph"
        lines.append(f"| {row['policy']} (`{row['model']}`{graph}) | " + " | ".join(cells) + " |")
        if committed:
            ident = committed["ID"]
            sources.append(f"{committed['file']} row {committed['method']!r} ({ident['seeds']} training seeds x "
                           f"{ident['episodes']} episodes)")
    n = len(seeds)
    lines += ["", f"This run: {n} paired episodes a scene (seeds {seeds[0]}..{seeds[-1]}, the same in both scenes "
                  "and for both policies), 95% Wilson intervals over episodes."]
    if sources:
        lines.append("Committed study: mean over training seeds, 95% t-interval over them, from "
                     + "; ".join(dict.fromkeys(sources)) + f", on seeds from {seeds[0]}.")
    return "\n".join(lines)
