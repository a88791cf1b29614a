"""A trained policy's model card (README.md) and its machine-readable rates (rates.json), as models/ ships them.

    card = model_card("causal-act-cpu", run, dest, results, graph=True)   # results: [(label, eval summary), ...]
    write_rates(dest, results)

Used by bench/release_model.py (the shipped models) and `causal-act robust` (OUT/policy). ``run`` is the training
run folder (run.json, summary.json), ``dest`` the checkpoint folder the card describes (config.json, and for a
Causal-ACT graph_best.json, search_summary.json); every evaluation summary is `evaluate`'s summary.json.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Sequence
from pathlib import Path

from causal_act.utils.io import file_sha256

README_FILE = "README.md"
RATES_FILE = "rates.json"
RATES = ("touched", "lifted", "transferred")


def rate(entry: dict) -> str:
    lo, hi = entry["wilson95"]
    return f"{entry['rate']:.3f} [{lo:.2f}, {hi:.2f}]"


def train_command(info: dict) -> list[str]:
    """The `causal-act train` command of a run (from its run.json), with DATA, RUN and SOURCE for its paths."""
    tc = info["train_config"]
    command = ["causal-act", "train", "--data", "DATA", "--out", "RUN", "--policy", tc["policy"], "--preset",
               tc["preset"], "--seed", str(tc["seed"]), "--precision", info["plan"]["precision"]]
    anchored = False
    for key, value in (tc.get("overrides") or {}).items():
        if key == "graph_anchor":  # the packed g* the model was adapted to: the card's graph_best.npy
            anchored = True
            continue
        command += ["--set", f"{key}={value if isinstance(value, str) else json.dumps(value)}"]
    if anchored:
        command += ["--graph-anchor", "graph_best.npy"]
    if tc.get("steps"):
        command += ["--steps", str(tc["steps"])]
    if tc.get("init_from"):
        command += ["--init-from", "SOURCE"]
    return command


def model_card(name: str, run: Path, dest: Path, results: list[tuple[str, dict]], graph: bool,
               models_dir: Path | None = None, notes: Sequence[str] = (), location: str | None = None) -> str:
    """The card's markdown. ``models_dir``: shipped models a fine-tuning SOURCE is named by (by weights sha256);
    ``notes``: more bullets under "How it was trained"; ``location``: the folder the card's eval command names
    (default models/NAME)."""
    run, dest = Path(run), Path(dest)
    info = json.loads((run / "run.json").read_text())
    meta = json.loads((dest / "config.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    tc, ds, machine = info["train_config"], info["dataset"], info["machine"]
    seeds = ds["seeds"]
    location = location or f"models/{name}"
    lines = [
        f"# {name}",
        "",
        f"A `{meta['policy_type']}` policy of the `{tc['preset']}` preset ({info['parameters'] / 1e6:.2f} M "
        f"parameters), trained on {ds['episodes']} scripted demonstrations of `{ds['scene']['name']}` (seeds "
        f"{seeds[0]}-{seeds[-1]}; "
        f"{len(ds['train_episodes'])} for training, {len(ds['val_episodes'])} for validation). A normal checkpoint "
        "folder: `causal-act eval --ckpt " + location + " --scene clean" + (" --graph best" if graph else "") + "`.",
        "",
        "## How it was trained",
        "",
        f"- commit `{(info.get('commit') or '?')[:12]}`, `{shlex.join(train_command(info))}` (DATA: `causal-act "
        f"record --scene {ds['scene']['name']} --episodes {ds['episodes']} --preset {tc['preset']}`)",
        f"- {summary['steps']} steps in {summary['train_seconds'] / 60:.1f} min; best validation loss "
        f"{summary['best_val_loss']:.4f} at step {summary['best_step']} (this checkpoint)",
        f"- machine: {machine.get('cpu')}, {machine.get('cores')} cores, CPU flags "
        f"{', '.join(machine.get('cpu_flags') or results[0][1]['machine'].get('cpu_flags') or ['not recorded'])}; "
        f"precision {info['plan']['precision']}, {tc.get('threads') or 'default'} thread(s)",
    ]
    if info.get("init_from"):
        source = info["init_from"]
        shipped = {} if models_dir is None else {
            p.parent.name: p.parent for p in Path(models_dir).glob("*/config.json")
            if json.loads(p.read_text()).get("weights_sha256") == source.get("weights_sha256")}
        lines += [f"- SOURCE: {', '.join(f'`models/{n}`' for n in shipped) or '`' + source['path'] + '`'} "
                  f"(step {source.get('step')}, weights sha256 `{(source.get('weights_sha256') or '?')[:16]}`); "
                  f"zero-initialised: {', '.join(source.get('zeroed') or []) or 'none'}"]
    lines += [f"- {note}" for note in notes]
    if graph:
        g = json.loads((dest / "graph_best.json").read_text())
        kept = f"keeps {g.get('kept_fraction', float('nan')):.1%} of its bits"
        if (dest / "search_summary.json").is_file():
            search = json.loads((dest / "search_summary.json").read_text())
            settings, diag = search.get("settings") or {}, search.get("diagnostics") or {}
            rule = (g.get("meta") or {}).get("rule") or settings.get("rule")
            lines += [f"- graph: `graph_best.npy` (rule `{rule}`), {kept}, from a search in `distractors` (search "
                      f"seeds from 200,000; {diag.get('episodes')} episodes, {settings.get('graphs_per_iteration')} "
                      f"graphs an iteration, keep probability {settings.get('keep_probability')}; leave-one-seed-out "
                      f"R^2 {_number(diag.get('r2_loo'))}); `graph_view.png`, `search_fit.png`"]
        else:  # a fixed graph (the demonstrations', a random one): its sidecar says where it came from
            source = (g.get("meta") or {}).get("source") or "a fixed graph"
            lines += [f"- graph: `graph_best.npy`, {kept}: {source}; no search"]
    lines += ["", "## Measured rates", "",
              "Transfer rate [95% Wilson interval], touched and lifted rates; one episode per seed.", "",
              "| seeds | scene | episodes | transfer | touched | lifted |", "|---|---|---|---|---|---|"]
    for label, s in results:
        lines.append(f"| {label} | `{s['scene']['name']}` | {s['n']} | {rate(s['transferred'])} | "
                     f"{s['touched']['rate']:.2f} | {s['lifted']['rate']:.2f} |")
    lines += ["", "## Files", "", "| file | bytes | sha256 |", "|---|---|---|"]
    for p in sorted(dest.iterdir()):
        if p.is_file() and p.name != README_FILE:
            lines.append(f"| `{p.name}` | {p.stat().st_size:,} | `{file_sha256(p)[:16]}` |")
    lines += ["", "`config.json` carries the weights' full sha256; loading checks it.", ""]
    return "\n".join(lines)


def _number(value) -> str:
    return f"{float('nan') if value is None else value:.2f}"


def rates_record(results: list[tuple[str, dict]]) -> dict:
    """The card's rates, machine-readable (the quickstart prints them beside its own)."""
    return {"evaluations": [
        {"label": label, "scene": s["scene"]["name"], "first_seed": s["seeds"]["first"], "episodes": s["n"],
         **{k: {"rate": s[k]["rate"], "wilson95": s[k]["wilson95"]} for k in RATES}}
        for label, s in results]}


def write_rates(dest: Path, results: list[tuple[str, dict]]) -> None:
    """DEST/rates.json (`rates_record`), in the layout models/ ships."""
    (Path(dest) / RATES_FILE).write_text(json.dumps(rates_record(results), indent=1) + "\n")
