"""The quickstart's first part: the shipped policies (models/) in the training scene and the OOD test scene.

    result = run_showcase("outputs/quickstart/shipped", episodes=50, workers=2)
    print(result["table"])

ACT and Causal-ACT (under its shipped searched graph) each run the same paired episodes in `distractors` (ID)
and `clean` (OOD): the first seeds of the final-evaluation range, the seeds the committed study evaluated on, so
that the table's 95% Wilson intervals sit beside the committed study's numbers (read from
results/<preset>/table1.json, not written here). Every run is an ordinary `evaluate` (resumable, one folder per
policy and scene, clean runs logged to OUT/ood_log.jsonl rather than the repository's results/ log). Then one
seed is filmed in all four (the first on which ACT transfers the cube with the distractors and not without), and
the four films make one side-by-side MP4 and one contact-sheet PNG.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from tqdm import tqdm

from causal_act.evaluation.evaluate import evaluate, supersede_evaluation_of_another_checkpoint
from causal_act.evaluation.graphs import resolve_graphs
from causal_act.evaluation.ledger import resumed_records
from causal_act.evaluation.model_card import RATES_FILE
from causal_act.evaluation.runner import EPISODES_FILE, VIDEO_DIR
from causal_act.evaluation.shipped import MODELS_DIR, SHIPPED_POLICIES, ShippedPolicy
from causal_act.policies.checkpoint import read_checkpoint_metadata
from causal_act.policies.loaded import checkpoint_identity, load_policy, resolve_checkpoint
from causal_act.seeds import ID_SCENE, OOD_SCENE, SEED_RANGES
from causal_act.utils.io import read_jsonl, write_json_atomic
from causal_act.utils.workers import TaskRunner

DEFAULT_EPISODES = 50  # a scene and policy: ACT's ID and OOD intervals (about 0.88 vs 0.19) do not overlap
SCENES = ((ID_SCENE, "ID"), (OOD_SCENE, "OOD"))
OOD_LOG = "ood_log.jsonl"  # in the showcase's folder: its clean runs are not the study's looks at the test scene
WHY = "quickstart: the shipped policies in the OOD test scene"
FILM_DIR = "film"  # the filmed seed's evaluations (one episode each), apart from the 50-episode ones
VIDEO_FILE = "side_by_side.mp4"
SHEET_FILE = "contact_sheet.png"
TABLE_FILE = "table.md"
RESULT_FILE = "showcase.json"
STUDY_TABLE = "table1.json"  # the committed study's Table 1, in results/<preset>/
STUDY_EXTRAS = "extras.json"  # its rows outside the paper's tables, beside it
CARD_RATES = RATES_FILE  # in a shipped model's folder: its model card's rates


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
    sheet under `out`; return {"table", "rows", "seeds", "film", "video", "sheet"} (also in out/showcase.json).

    The four evaluations are the tasks of `workers` processes (one episode at a time each: a worker's start, its
    imports and environment, costs seconds, so each does whole evaluations rather than a share of every one).
    Then the four rollouts of one seed are filmed (`film_seed`: the first on which ACT transfers the cube with
    the distractors and not without) in out/film/. results_root: where the committed studies are
    (ROOT/<preset>/table1.json; default the results/ folder beside models_dir); a missing one shows n/a.
    first_seed: see `showcase_seeds`. ood_log (default out/ood_log.jsonl) and why: the log of the clean
    evaluations and the reason written there."""
    out = Path(out)
    results_root = Path(models_dir).parent / "results" if results_root is None else Path(results_root)
    ood_log = str(out / OOD_LOG if ood_log is None else ood_log)
    seeds = showcase_seeds(episodes, first_seed)
    paths = {shipped.folder: _shipped_path(shipped, models_dir) for shipped in SHIPPED_POLICIES}

    def jobs(folder: Path, job_seeds: list[int], filmed: int, reason: str) -> list[tuple]:
        return [(str(paths[shipped.folder]), shipped.graph, scene, job_seeds, str(folder / shipped.folder / scene),
                 filmed, ood_log, reason) for shipped in SHIPPED_POLICIES for scene, _ in SCENES]

    evaluations = _set_aside_older_models(jobs(out, seeds, 0, why))
    workers = min(workers, len(evaluations))
    pin = (torch_threads, (1,)) if workers > 1 else (None, ())  # pool workers share the cores: one thread each
    with TaskRunner(workers, *pin) as tasks:
        with EpisodesProgress([Path(job[4]) / EPISODES_FILE for job in evaluations],
                              len(evaluations) * len(seeds), "part 1: shipped policies", progress):
            summaries = {s["out_dir"]: s for s in tasks.run(evaluate_shipped, evaluations)}
        seed, chosen_by = film_seed(summaries, out, seeds)
        if videos:
            film = jobs(out / FILM_DIR, [seed], 1, f"{why}: the film of seed {seed}")
            list(tasks.run(evaluate_shipped, _set_aside_older_models(film)))
    rows = [_row(shipped, paths[shipped.folder], summaries, out, results_root) for shipped in SHIPPED_POLICIES]
    table = showcase_table(rows, seeds)
    result: dict[str, Any] = {"table": table, "rows": rows, "seeds": {"first": seeds[0], "count": len(seeds)},
                              "film": {"seed": seed, "chosen_by": chosen_by}}
    if videos:
        from causal_act.visualize.side_by_side import contact_sheet, grid_video  # Pillow, imageio

        films = filmed_rollouts(out / FILM_DIR, seed)
        title = f"seed {seed}: both policies, both scenes, the same episode\n(seed {seed} is {chosen_by})"
        result["video"] = str(grid_video(films, out / VIDEO_FILE, title=title))
        result["sheet"] = str(contact_sheet(films, out / SHEET_FILE, scale=2, font_size=18, title=title))
    (out / TABLE_FILE).write_text(table + "\n")
    write_json_atomic(out / RESULT_FILE, result)
    return result


def _set_aside_older_models(jobs: list[tuple]) -> list[tuple]:
    """The jobs, after moving aside each evaluation folder left by an older model of the same name (a shipped
    model since replaced, e.g. by a `git pull`): it would not resume, and nothing written is deleted."""
    for job in jobs:
        ckpt, folder = job[0], job[4]
        moved = supersede_evaluation_of_another_checkpoint(folder, checkpoint_identity(resolve_checkpoint(ckpt)))
        if moved is not None:
            print(f"{folder} held the evaluation of an older {Path(ckpt).name}: moved to {moved}")
    return jobs


def _row(shipped: ShippedPolicy, path: Path, summaries: dict[str, dict], out: Path, results_root: Path) -> dict:
    """A policy's line of the table: this run's rates, its model card's and the committed study's."""
    done = {split: summaries[str(out / shipped.folder / scene)] for scene, split in SCENES}
    meta = read_checkpoint_metadata(path)
    preset = (meta.get("extra") or {}).get("preset")
    return {"policy": shipped.label, "model": str(path), "graph": shipped.graph, "preset": preset,
            # A shipped model whose row is in a study of its own configuration differs from it in nothing.
            "differs_from_preset": {} if shipped.study else preset_differences(meta),
            **{split: s["transferred"] for split, s in done.items()},
            "committed": committed_study(results_root / (shipped.study or str(preset)), shipped.study_row),
            "card": card_rates(path)}


def film_seed(summaries: dict[str, dict], out: Path, seeds: list[int]) -> tuple[int, str]:
    """The seed filmed, and why: the first on which the first shipped policy (ACT) transfers the cube in the
    training scene and not in the test scene (the drop the project is about), else the first seed."""
    first = SHIPPED_POLICIES[0]
    outcomes = {}
    for scene, _ in SCENES:
        summary = summaries[str(out / first.folder / scene)]
        records, _ = resumed_records(out / first.folder / scene / EPISODES_FILE, summary["settings_key"], by="seed")
        outcomes[scene] = {seed: records[seed]["transferred"] for seed in seeds}
    drops = [seed for seed in seeds if outcomes[ID_SCENE][seed] and not outcomes[OOD_SCENE][seed]]
    if not drops:
        return seeds[0], "the first seed"
    return drops[0], f"the first on which {first.label} transfers the cube in {ID_SCENE} but not in {OOD_SCENE}"


def _shipped_path(shipped: ShippedPolicy, models_dir: str | Path) -> Path:
    path = shipped.path(models_dir)
    if not path.is_dir():
        raise FileNotFoundError(f"{path} not found: the shipped models are in the repository's {MODELS_DIR}/ "
                                "folder; run the quickstart from the repository's root")
    return path


def torch_threads(threads: int) -> None:
    """A pool process's worker factory: torch at `threads` threads (no worker object: the tasks get None)."""
    import torch

    torch.set_num_threads(threads)


def evaluate_shipped(_worker: None, ckpt: str, graph_spec: str | None, scene: str, seeds: list[int], out_dir: str,
                     videos: int, ood_log: str, why: str) -> dict:
    """One shipped policy in one scene, here (a task of `run_showcase`): `evaluate` under its graph, one episode
    at a time, silently."""
    policy = load_policy(ckpt)  # checks the weights' sha256
    graph_name, graph = (None, None) if graph_spec is None else resolve_graphs(graph_spec, policy)[0]
    return evaluate(policy, scene, seeds, out_dir, workers=1, videos=videos, graph=graph, graph_name=graph_name,
                    ood_log=ood_log, why=why, progress=False)


class EpisodesProgress:
    """A progress bar over evaluations that run elsewhere (pool workers): a thread counts the lines of their
    episodes.jsonl files, one per finished episode, every `every` seconds (resumed ones included).

        with EpisodesProgress(files, total, "part 1"):
            ...  # run the evaluations
    """

    def __init__(self, files: list[Path], total: int, desc: str, enabled: bool = True, every: float = 0.5):
        self.files, self.every = files, every
        self.bar = tqdm(total=total, desc=desc, unit="ep", disable=not enabled)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="episodes-progress", daemon=True)

    def __enter__(self) -> "EpisodesProgress":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._update()
        self.bar.close()

    def _watch(self) -> None:
        while not self._stop.wait(self.every):
            self._update()

    def _update(self) -> None:
        done = min(self.bar.total, sum(_line_count(f) for f in self.files))
        self.bar.update(done - self.bar.n)


def _line_count(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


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
    them) from study_dir/table1.json, or extras.json for a row outside the paper's tables; None when the files
    or the row are missing."""
    row, source = None, study_dir / STUDY_TABLE
    for source in (study_dir / STUDY_TABLE, study_dir / STUDY_EXTRAS):
        try:
            table = json.loads(source.read_text())
        except (OSError, ValueError):
            continue
        row = next((r for r in table.get("rows", []) if r.get("method") == method), None)
        if row is not None:
            break
    if row is None:
        return None
    cells = {}
    for split in ("id", "ood"):
        interval = (row.get(f"{split}_intervals") or {}).get("transfer") or {}
        cells[split.upper()] = {"rate": (row.get(split) or {}).get("transfer"), "t95": interval.get("seed_t95"),
                                "seeds": len(row.get(f"{split}_seeds") or []),
                                "episodes": (row.get(f"{split}_episodes_per_seed") or [None])[0]}
    return {"file": str(source), "method": method, **cells}


def card_rates(model: Path) -> dict | None:
    """The shipped model's own final-seed transfer rates from its rates.json (written with its model card,
    `model_card.write_rates`): {"ID": {...}, "OOD": {...}} with rate, wilson95 and episodes; None without one."""
    try:
        evaluations = json.loads((Path(model) / CARD_RATES).read_text())["evaluations"]
    except (OSError, ValueError, KeyError):
        return None
    final = {e["scene"]: e for e in evaluations if e["first_seed"] == SEED_RANGES["eval"][0]}
    if ID_SCENE not in final or OOD_SCENE not in final:
        return None
    return {split: {**final[scene]["transferred"], "episodes": final[scene]["episodes"]} for scene, split in SCENES}


def preset_differences(meta: dict) -> dict[str, list]:
    """The config fields in which a checkpoint (its config.json, parsed) differs from its preset's config, as
    {field: [checkpoint's value, preset's value]}: what sets a shipped model apart from the committed study's row
    of its preset. {} for a checkpoint without a preset or of an unknown one."""
    from causal_act.policies.factory import policy_config

    try:
        preset = json.loads(json.dumps(policy_config(meta["policy_type"], (meta.get("extra") or {})["preset"])
                                       .to_dict()))
    except (KeyError, ValueError):
        return {}
    return {k: [v, preset.get(k)] for k, v in meta["config"].items() if preset.get(k) != v}


def _rate(rate: float | None, interval: list[float] | None) -> str:
    if rate is None:
        return "n/a"
    return f"{rate:.2f}" + ("" if interval is None else f" [{interval[0]:.2f}, {interval[1]:.2f}]")


def showcase_table(rows: list[dict], seeds: list[int]) -> str:
    """Markdown: each policy's ID and OOD transfer rates beside the committed study's."""
    lines = ["| policy | ID transfer (`distractors`) | OOD transfer (`clean`) | model card ID | model card OOD | "
             "committed study ID | committed study OOD |", "|---|---|---|---|---|---|---|"]
    sources = []
    for row in rows:
        committed, card = row["committed"] or {}, row.get("card") or {}
        cells = [_rate(row[s]["rate"], row[s]["wilson95"]) for s in ("ID", "OOD")]
        cells += [_rate((card.get(s) or {}).get("rate"), (card.get(s) or {}).get("wilson95")) for s in ("ID", "OOD")]
        cells += [_rate((committed.get(s) or {}).get("rate"), (committed.get(s) or {}).get("t95"))
                  for s in ("ID", "OOD")]
        graph = {None: "", "best": ", searched graph"}.get(row["graph"], f", graph {row['graph']}")
        lines.append(f"| {row['policy']} (`{row['model']}`{graph}) | " + " | ".join(cells) + " |")
        if committed:
            ident = committed["ID"]
            sources.append(f"{committed['file']} row {committed['method']!r} ({ident['seeds']} training seeds x "
                           f"{ident['episodes']} episodes)")
    n = len(seeds)
    lines += ["", f"This run: {n} paired episodes a scene (seeds {seeds[0]}..{seeds[-1]}, the same in both scenes "
                  "and for both policies), 95% Wilson intervals over episodes. Model card: the same model on the "
                  "200 final seeds from 300000 (its README.md), Wilson intervals."]
    if sources:
        lines.append("Committed study: mean over training seeds, 95% t-interval over them, from "
                     + "; ".join(dict.fromkeys(sources)) + f", on seeds from {seeds[0]}.")
    for row in rows:
        if row.get("differs_from_preset") and row["committed"]:
            fields = ", ".join(f"{k} {v!r} (study: {p!r})" for k, (v, p) in row["differs_from_preset"].items())
            lines.append(f"The shipped {row['policy']} is not the configuration of the study's row: {fields}; "
                         f"its own rates are in {row['model']}/README.md.")
    return "\n".join(lines)
