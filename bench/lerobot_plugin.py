"""The LeRobot plugin checked with the real library (issue 47, items 1 to 5): a venv with lerobot==0.4.4, our
package and plugins/lerobot_policy_causal_act; lerobot-train and lerobot-eval themselves.

    python3 bench/lerobot_plugin.py --build --data data/distractors_120x160 [--train-steps 300] [--episodes 10]

`--build` makes the venv (`--venv`, default /tmp/lerobot-venv): `pip install lerobot==0.4.4` (it brings its own
torch < 2.11, a CUDA build of several GB), then `pip install -e .[test]` and `pip install -e
plugins/lerobot_policy_causal_act` into it (item 1: the package installs beside LeRobot's torch; `pip check`).
Then, every command run by that venv, from a scratch folder (`--work`):

1. our tests at the low end of the torch range: `pytest` on the key test files (`TESTS`) and the plugin's tests,
   LeRobot present (so test_with_lerobot.py runs);
2. `causal-act export --format lerobot` of the first `--dataset-episodes` episodes of the recording;
3. `lerobot-train --policy.type=causal_act` on it for `--train-steps` steps (the cpu preset's network, the
   issue-27 settings: token graphs that blank image patches, added to the image tokens, static objects erased with
   probability 0.8), on the CPU at one thread: its steps per second;
4. `lerobot-eval --env.type=causal_act` in `distractors` and `clean` on seeds 300000.. (`--episodes` each) of
   (a) models/causal-act-cpu exported with `causal-act export --format lerobot-policy --graph best` and (b) the
   LeRobot-trained checkpoint, beside `causal-act eval` of the same folders on the same seeds (item 3): the rates
   and how many seeds agree;
5. the round trip of item 4: bench/lerobot_plugin_worker.py loads each folder with LeRobot and compares one chunk
   of its actions (through the processors and `select_action`) on every 20th recorded frame with causal-act's
   (the folder read by causal-act, and the original checkpoint); `causal-act search` runs on the LeRobot-trained
   folder.

Result: bench/results/lerobot_plugin.json (the commands as run, the numbers, the machine and its load). Every
evaluation in `clean` is logged to bench/results/lerobot_plugin_ood_log.jsonl.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "plugins" / "lerobot_policy_causal_act"
WORKER = ROOT / "bench" / "lerobot_plugin_worker.py"
LEROBOT = "lerobot==0.4.4"
TESTS = ["tests/test_act_model.py", "tests/test_causal_act.py", "tests/test_pinned.py", "tests/test_onnx.py",
         "tests/test_lerobot_format.py", "plugins/lerobot_policy_causal_act/tests"]
TRAIN_FLAGS = ["--policy.graph_granularity=token", "--policy.graph_encoding=add", "--policy.graph_site=image",
               "--policy.graph_sampling=per_sample", "--policy.static_erasing=0.8"]
SEED = 300_000  # the first final-evaluation seed
OOD_LOG = ROOT / "bench" / "results" / "lerobot_plugin_ood_log.jsonl"
WHY = "issue 47 bench: lerobot-eval of the plugin beside causal-act eval on the same seeds"


def run(cmd: list[str], log: Path, timeout: int = 3600, env: dict | None = None,
        check: bool = True) -> tuple[float, str]:
    """Run `cmd` (its output to `log`); (seconds, output). RuntimeError with the output's tail on failure."""
    env = {**{k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}, "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1", **(env or {})}
    print("$", " ".join(cmd), flush=True)
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    seconds = time.perf_counter() - start
    out = proc.stdout + proc.stderr
    log.write_text(out)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {proc.returncode}), see {log}:\n{out[-3000:]}")
    return seconds, out


def build(venv: Path, log_dir: Path) -> list[str]:
    commands = [f"python3 -m venv {venv} && {venv}/bin/pip install {LEROBOT}"]
    if not (venv / "bin" / "lerobot-train").exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        run([str(venv / "bin" / "pip"), "install", LEROBOT], log_dir / "pip_lerobot.log", timeout=5400)
    else:
        commands[0] += " (done before this run)"
    pip = [str(venv / "bin" / "pip"), "install", "--quiet"]
    run([*pip, "-e", f"{ROOT}[test]"], log_dir / "pip_causal_act.log")
    run([*pip, "--no-deps", "-e", str(PLUGIN)], log_dir / "pip_plugin.log")
    commands += [f"{venv}/bin/pip install -e '.[test]'", f"{venv}/bin/pip install -e plugins/lerobot_policy_causal_act"]
    return commands


def versions(python: str, log_dir: Path) -> dict:
    code = ("import json, torch, torchvision, lerobot, numpy, causal_act; print(json.dumps({"
            "'torch': torch.__version__, 'torchvision': torchvision.__version__, 'lerobot': lerobot.__version__, "
            "'numpy': numpy.__version__}))")
    _, out = run([python, "-c", code], log_dir / "versions.log")
    return json.loads(out.strip().splitlines()[-1])


def pytest_counts(out: str) -> dict:
    line = [ln for ln in out.splitlines() if re.search(r"\d+ passed", ln)][-1]
    return {k: int(v) for v, k in re.findall(r"(\d+) (passed|failed|skipped|errors?)", line)}


def lerobot_eval(bin_dir: Path, folder: Path, scene: str, episodes: int, out: Path, log_dir: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [str(bin_dir / "lerobot-eval"), f"--policy.path={folder}", "--env.type=causal_act", f"--env.scene={scene}",
           f"--eval.n_episodes={episodes}", "--eval.batch_size=1", f"--seed={SEED}", "--policy.device=cpu",
           f"--output_dir={out}"]
    seconds, _ = run(cmd, log_dir / f"lerobot_eval_{out.name}.log")
    info = json.loads((out / "eval_info.json").read_text())
    successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
    if scene == "clean":
        _log_ood(folder, "lerobot-eval", episodes)
    return {"command": " ".join(cmd), "seconds": round(seconds, 1), "pc_success": info["overall"]["pc_success"],
            "successes": successes}


def causal_act_eval(bin_dir: Path, folder: Path, graph: str, scene: str, episodes: int, out: Path,
                    log_dir: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [str(bin_dir / "causal-act"), "eval", "--ckpt", str(folder), "--scene", scene, "--graph", graph,
           "--episodes", str(episodes), "--seed-start", str(SEED), "--workers", "1", "--videos", "0",
           "--out", str(out), "--ood-log", str(OOD_LOG), "--why", WHY]
    seconds, _ = run(cmd, log_dir / f"causal_act_eval_{out.name}.log")
    summary = json.loads((out / "summary.json").read_text())
    records = {r["seed"]: r for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())}
    successes = [bool(records[s]["transferred"]) for s in range(SEED, SEED + episodes)]
    return {"command": " ".join(cmd), "seconds": round(seconds, 1), "transferred": summary["transferred"],
            "successes": successes}


def _log_ood(folder: Path, tool: str, episodes: int) -> None:
    from datetime import datetime, timezone

    OOD_LOG.parent.mkdir(parents=True, exist_ok=True)
    with OOD_LOG.open("a") as f:
        f.write(json.dumps({"time": datetime.now(timezone.utc).isoformat(timespec="seconds"), "tool": tool,
                            "ckpt": str(folder), "scene": "clean", "seeds": [SEED, SEED + episodes - 1],
                            "why": WHY}) + "\n")


def compare(lerobot: dict, ours: dict) -> dict:
    a, b = lerobot["successes"], ours["successes"]
    return {"lerobot_eval_rate": sum(a) / len(a), "causal_act_eval_rate": sum(b) / len(b),
            "seeds_agreeing": sum(x == y for x, y in zip(a, b)), "episodes": len(a)}


def worker(python: str, log: Path, *argv: str) -> dict:
    _, out = run([python, str(WORKER), *argv], log)
    return json.loads([ln for ln in out.splitlines() if ln.startswith("LEROBOT_WORKER ")][-1].split(" ", 1)[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a recording at the cpu preset's 120 x 160")
    parser.add_argument("--venv", type=Path, default=Path("/tmp/lerobot-venv"))
    parser.add_argument("--build", action="store_true", help="make the venv (LeRobot first if it is missing)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/lerobot-plugin-bench"))
    parser.add_argument("--dataset-episodes", type=int, default=6)
    parser.add_argument("--train-steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes a scene and policy")
    parser.add_argument("--skip-tests", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "lerobot_plugin.json")
    args = parser.parse_args()

    from causal_act.utils.provenance import git_commit, machine_info

    work = args.work
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    bin_dir = args.venv / "bin"
    python = str(bin_dir / "python")
    result: dict = {"what": "the lerobot_policy_causal_act plugin in LeRobot 0.4.4: tests, lerobot-train, "
                            "lerobot-eval beside causal-act eval, weights both ways",
                    "load_average_start": os.getloadavg(), "machine": machine_info(), "commit": git_commit()}
    result["install"] = build(args.venv, logs) if args.build else []
    _, check = run([str(bin_dir / "pip"), "check"], logs / "pip_check.log")
    result["pip_check"] = check.strip().splitlines()[-1]
    result["venv_versions"] = versions(python, logs)
    print(result["venv_versions"], flush=True)

    if not args.skip_tests:  # item 1: the low end of the torch range
        seconds, out = run([python, "-m", "pytest", *TESTS, "-q", "-p", "no:cacheprovider"], logs / "pytest.log",
                           env={"CAUSAL_ACT_TEST_THREADS": "1"}, check=False)
        result["tests"] = {"files": TESTS, "torch": result["venv_versions"]["torch"], "seconds": round(seconds),
                           **pytest_counts(out), "failures": re.findall(r"^FAILED (\S+)", out, re.M)}
        print(result["tests"], flush=True)

    # the dataset: the recording's first episodes, exported
    rec = work / "rec"
    shutil.rmtree(rec, ignore_errors=True)
    rec.mkdir(parents=True)
    from causal_act.data.hdf5 import episode_files

    for i, path in enumerate(episode_files(args.data)[: args.dataset_episodes]):
        shutil.copy(path, rec / f"episode_{i}.hdf5")
    dataset = work / "dataset"
    shutil.rmtree(dataset, ignore_errors=True)
    export = [str(bin_dir / "causal-act"), "export", "--format", "lerobot", "--data", str(rec), "--out", str(dataset)]
    run(export, logs / "export_dataset.log")

    # lerobot-train
    train_dir = work / "train"
    shutil.rmtree(train_dir, ignore_errors=True)
    train = [str(bin_dir / "lerobot-train"), "--dataset.repo_id=causal_act/cube_transfer", f"--dataset.root={dataset}",
             "--dataset.video_backend=pyav", "--policy.type=causal_act", "--policy.device=cpu",
             "--policy.push_to_hub=false", *TRAIN_FLAGS, f"--steps={args.train_steps}",
             f"--batch_size={args.batch_size}", "--num_workers=0", f"--save_freq={args.train_steps}",
             "--log_freq=50", "--eval_freq=0", f"--output_dir={train_dir}", "--wandb.enable=false", "--seed=0"]
    seconds, out = run(train, logs / "lerobot_train.log", timeout=7200)
    updates = [float(v) for v in re.findall(r"updt_s:([\d.]+)", out)]
    data_s = [float(v) for v in re.findall(r"data_s:([\d.]+)", out)]
    losses = [float(v) for v in re.findall(r" loss:([\d.]+)", out)]
    trained = train_dir / "checkpoints" / "last" / "pretrained_model"
    trained_config = json.loads((trained / "config.json").read_text())
    result["lerobot_train"] = {
        "command": " ".join(train), "steps": args.train_steps, "batch_size": args.batch_size,
        "wall_seconds": round(seconds, 1), "steps_per_second_wall": round(args.train_steps / seconds, 3),
        "mean_update_s": round(sum(updates) / len(updates), 4) if updates else None,
        "mean_data_s": round(sum(data_s) / len(data_s), 4) if data_s else None,
        "steps_per_second_logged": round(1 / (sum(updates) / len(updates) + sum(data_s) / len(data_s)), 3)
        if updates and data_s else None,
        "loss_first_last_logged": [losses[0], losses[-1]] if losses else None,
        "checkpoint": str(trained), "network_config": json.loads(trained_config["network_config"]),
    }
    print(result["lerobot_train"]["steps_per_second_logged"], "steps/s", flush=True)

    # the shipped model as a LeRobot folder
    shipped = work / "causal-act-cpu_lerobot"
    export_policy = [str(bin_dir / "causal-act"), "export", "--format", "lerobot-policy", "--ckpt",
                     str(ROOT / "models" / "causal-act-cpu"), "--graph", "best", "--out", str(shipped)]
    run(export_policy, logs / "export_policy.log")

    # item 4: the round trips
    result["round_trip"] = {
        "export_command": " ".join(export_policy),
        "shipped_causal_act_cpu": worker(python, logs / "worker_shipped.log", "actions", "--folder", str(shipped),
                                         "--rec", str(rec), "--ckpt", str(ROOT / "models" / "causal-act-cpu"),
                                         "--graph", "best"),
        "lerobot_trained": worker(python, logs / "worker_trained.log", "actions", "--folder", str(trained),
                                  "--rec", str(rec)),
    }
    search = [str(bin_dir / "causal-act"), "search", "--ckpt", str(trained), "--iterations", "3", "--workers", "1",
              "--out", str(work / "search")]
    seconds, _ = run(search, logs / "causal_act_search.log")
    result["round_trip"]["causal_act_search_on_lerobot_trained"] = {
        "command": " ".join(search), "seconds": round(seconds, 1),
        "summary_written": (work / "search" / "search_summary.json").is_file()}
    print(result["round_trip"], flush=True)

    # item 3: lerobot-eval beside causal-act eval, same seeds
    evals = {}
    for name, folder, graph in (("shipped_causal_act_cpu", shipped, "best"), ("lerobot_trained", trained, "full")):
        for scene in ("distractors", "clean"):
            lr = lerobot_eval(bin_dir, folder, scene, args.episodes, work / f"le_{name}_{scene}", logs)
            ca = causal_act_eval(bin_dir, folder, graph, scene, args.episodes, work / f"ca_{name}_{scene}", logs)
            evals[f"{name}/{scene}"] = {"lerobot_eval": lr, "causal_act_eval": ca, **compare(lr, ca)}
            print(name, scene, compare(lr, ca), flush=True)
    result["evaluations"] = evals
    result["load_average_end"] = os.getloadavg()
    from causal_act.utils.io import write_json_atomic

    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
