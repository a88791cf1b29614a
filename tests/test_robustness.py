"""Nothing lost, nothing silently wrong: kills at any point of a checkpoint write, workers that outlive their
parent, damaged and non-finite data, damaged checkpoints, scene files that cannot be simulated (issue 13).

The training runs here are tiny blind policies on small synthetic episodes (a few milliseconds per step)."""

from __future__ import annotations

import ctypes.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch
from safetensors.torch import load_file

from causal_act._gl import GL_LIBRARIES
from causal_act.cli.main import main
from causal_act.data.hdf5 import DatasetError, Episode, write_episode
from causal_act.data.training_set import load_demonstrations, split_episodes
from causal_act.evaluation.evaluate import evaluate, supersede_evaluation_of_another_checkpoint
from causal_act.policies.act import ACTConfig, ACTPolicy
from causal_act.policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from causal_act.policies.keys import ACTION, OBS_QPOS
from causal_act.policies.loaded import load_policy
from causal_act.sim.pipeline import ImagePipeline
from causal_act.sim.scene import SceneWarning, load_scene
from causal_act.training.trainer import TrainConfig, train
from causal_act.utils.io import TMP_SUFFIX, atomic_path, read_jsonl

from conftest import SMALL, as_saved_before_the_checksums
from test_evaluation import EVAL, make_checkpoint, tiny_config
from test_models import write_tiny_models

torch.set_num_threads(1)  # the machine is shared; one thread per test process

BLIND = {"input_mode": "blind", "hidden_dim": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
         "n_vae_encoder_layers": 1, "chunk_size": 10}
STEPS = 30


def _episode(seed: int, steps: int = STEPS) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(qpos=rng.normal(size=(steps, 14)), qvel=rng.normal(size=(steps, 14)),
                   action=rng.normal(size=(steps, 14)),
                   images={"top": rng.integers(0, 255, (steps, *SMALL, 3), dtype=np.uint8)},
                   attrs={"seed": seed, "scene": {"name": "distractors"}, "success": True})


def _dataset(folder: Path, episodes: int = 3) -> Path:
    for i in range(episodes):
        write_episode(folder / f"episode_{i}.hdf5", _episode(i))
    return folder


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return _dataset(tmp_path_factory.mktemp("robust_ds"))


def _cfg(data, out, **kw):
    base = dict(data=data, out=out, overrides=dict(BLIND), steps=6, val_every=3, ckpt_every=3, threads=1,
                snapshot_steps=(3,), precision="fp32", channels_last=False)  # no timed choices: runs compared
    base.update(kw)
    return TrainConfig(**base)


def _same_tensors(a: Path, b: Path) -> bool:
    ta, tb = load_file(a), load_file(b)
    return ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)


def _losses(run: Path) -> list[tuple]:
    """(step, kind, loss) of every metrics line, timings left out."""
    return [(r["step"], "val" if "val_loss" in r else "train", r.get("val_loss", r.get("loss")))
            for r in read_jsonl(run / "metrics.jsonl")]


# --------------------------------------------------------------------------------------------------------------
# 1. A checkpoint set appears whole or not at all; a kill at any point of its writing resumes exactly or refuses.
# --------------------------------------------------------------------------------------------------------------
def test_kill_at_every_point_of_a_checkpoint_write_resumes_exactly_or_refuses(dataset, tmp_path, monkeypatch):
    straight = tmp_path / "straight"
    train(_cfg(dataset, straight), progress=False)

    # Record what a SIGKILL would leave on disk after every file operation inside the run folder: the run is
    # copied after each write, rename and removal (and, for a write, once more with that file torn in half).
    run, snaps = tmp_path / "run", []

    def snapshot(torn: Path | None = None) -> None:
        dst = tmp_path / "snaps" / f"{len(snaps):03d}"
        shutil.copytree(run, dst, symlinks=True)
        if torn is not None:
            copy = dst / torn.relative_to(run)
            copy.write_bytes(copy.read_bytes()[: copy.stat().st_size // 2])
        snaps.append(dst)

    def inside(path) -> bool:
        return Path(path).resolve().is_relative_to(run.resolve())

    def after(op, path_of, torn_variant=False):
        def wrapped(*args, **kwargs):
            result = op(*args, **kwargs)
            path = Path(path_of(args))
            if inside(path):
                snapshot()
                if torn_variant and path.is_file() and path.stat().st_size > 1:
                    snapshot(torn=path)
            return result
        return wrapped

    monkeypatch.setattr(os, "replace", after(os.replace, lambda a: a[1]))
    monkeypatch.setattr(shutil, "rmtree", after(shutil.rmtree, lambda a: a[0]))
    monkeypatch.setattr(Path, "write_text", after(Path.write_text, lambda a: a[0], torn_variant=True))
    monkeypatch.setattr(safetensors.torch, "save_file", after(safetensors.torch.save_file, lambda a: a[1],
                                                              torn_variant=True))
    train(_cfg(dataset, run), progress=False)
    monkeypatch.undo()
    assert _same_tensors(run / "last" / "model.safetensors", straight / "last" / "model.safetensors")
    assert len(snaps) > 30  # every checkpoint set (best, snapshot, last at step 3; best, last at step 6) and more

    outcomes = {"resumed": 0, "refused": 0}
    for snap in snaps:
        try:
            train(_cfg(dataset, snap, resume=True), progress=False)
            outcomes["resumed"] += 1
        except ValueError as exc:  # nothing to resume yet: a clear refusal, and a fresh start works
            assert "has no last checkpoint to continue" in str(exc), (snap, exc)
            train(_cfg(dataset, snap), progress=False)
            outcomes["refused"] += 1
        for part in ("last/model.safetensors", "last/optimizer.safetensors", "best/model.safetensors",
                     "snapshots/step_3/model.safetensors"):
            assert _same_tensors(snap / part, straight / part), f"{snap}: {part} differs from the uninterrupted run"
        assert _losses(snap) == _losses(straight), f"{snap}: metrics.jsonl differs from the uninterrupted run"
        assert not list(snap.rglob("*.partial")) and not list(snap.rglob("*.old")), snap
    assert outcomes["resumed"] > 10 and outcomes["refused"] > 0, outcomes


def test_resume_refuses_a_set_whose_parts_disagree(dataset, tmp_path):
    early, late = tmp_path / "early", tmp_path / "late"
    train(_cfg(dataset, early, steps=3), progress=False)
    train(_cfg(dataset, late), progress=False)
    # What the old writer left after a kill between its files: the state of step 3 beside the weights of step 6.
    for name in ("trainer_state.json", "optimizer.safetensors"):
        shutil.copyfile(early / "last" / name, late / "last" / name)
    with pytest.raises(ValueError, match=r"trainer_state.json is at step 3 but .*config.json \(extra.step\) at "
                                         r"step 6.*other weights"):
        train(_cfg(dataset, late, steps=9, resume=True), progress=False)
    # A damaged optimizer file is refused too, and so is a resume with another training seed.
    train(_cfg(dataset, late / "b"), progress=False)
    opt = late / "b" / "last" / "optimizer.safetensors"
    damaged = bytearray(opt.read_bytes())
    damaged[-1] ^= 0xFF
    opt.write_bytes(bytes(damaged))
    with pytest.raises(RuntimeError, match="optimizer.safetensors does not match the checksum"):
        train(_cfg(dataset, late / "b", steps=9, resume=True), progress=False)
    with pytest.raises(ValueError, match="train_seed 0, this command asks for 1"):
        train(_cfg(dataset, early, steps=9, seed=1, resume=True), progress=False)
    (early / "last" / "trainer_state.json").write_text("{torn")
    with pytest.raises(RuntimeError, match=r"trainer_state.json is missing or not valid JSON"):
        train(_cfg(dataset, early, steps=9, resume=True), progress=False)


# --------------------------------------------------------------------------------------------------------------
# 3. metrics.jsonl keeps one line per step and kind across a kill and a resume.
# --------------------------------------------------------------------------------------------------------------
def test_metrics_one_line_per_step_after_resume(dataset, tmp_path, monkeypatch):
    from causal_act.data.training_set import ChunkSampler

    kw = dict(val_every=2, ckpt_every=3, snapshot_steps=())
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    train(_cfg(dataset, straight, **kw), progress=False)
    original, calls = ChunkSampler.sample_indices, {"n": 0}

    def dying(self, batch_size, rng):
        calls["n"] += 1
        if calls["n"] == 5:  # in step 5: the step-4 validation line is logged, the last checkpoint is of step 3
            raise KeyboardInterrupt
        return original(self, batch_size, rng)

    monkeypatch.setattr(ChunkSampler, "sample_indices", dying)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(dataset, killed, **kw), progress=False)
    monkeypatch.setattr(ChunkSampler, "sample_indices", original)
    assert (4, "val") in [(s, k) for s, k, _ in _losses(killed)]
    train(_cfg(dataset, killed, resume=True, **kw), progress=False)
    lines = _losses(killed)
    assert len({(s, k) for s, k, _ in lines}) == len(lines), f"repeated lines: {lines}"
    assert lines == _losses(straight)


# --------------------------------------------------------------------------------------------------------------
# 2. Spawned workers end when their parent is killed (eval, record and search use the same pool).
# --------------------------------------------------------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has ended (nobody may reap it in a container)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _kill_parent_and_check_children(cmd: list[str], spawned: int, cwd: Path, wait_s: float = 900) -> None:
    parent = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + wait_s
        while True:
            kids = [p for p in _children(parent.pid) if "multiprocessing" in _cmdline(p)]
            workers = [p for p in kids if "spawn_main" in _cmdline(p)]
            if len(workers) >= spawned and len(kids) > len(workers):  # and the resource tracker
                break
            if parent.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"{cmd} started {len(workers)} of {spawned} workers: "
                                     f"{parent.stderr.read().decode()[-2000:] if parent.poll() is not None else ''}")
            time.sleep(0.2)
        time.sleep(1.0)  # let them get into their work
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [f"{p}: {_cmdline(p)[:120]}" for p in kids if _alive(p)]
    for p in kids:  # never leave them behind, whatever the outcome
        if _alive(p):
            os.kill(p, signal.SIGKILL)
    assert not left, f"still running 10 s after their parent was killed: {left}"


def test_two_writers_of_one_file_at_once_both_succeed(tmp_path):
    """Two stages writing the same file at the same moment (the study's ID and OOD evaluations of one model
    both copy its searched graph into the run folder): both renames succeed and the file is whole."""
    target, both_written, errors = tmp_path / "graph_best.npy", threading.Barrier(2), []

    def write(text: str) -> None:
        try:
            with atomic_path(target) as tmp:
                tmp.write_text(text)
                both_written.wait(timeout=10)  # both temporary files exist before either is renamed
        except Exception as e:  # noqa: BLE001 - the test reports what a writer raised
            errors.append(e)

    writers = [threading.Thread(target=write, args=(t,)) for t in ("a" * 1000, "b" * 1000)]
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    assert errors == []
    assert target.read_text() in ("a" * 1000, "b" * 1000)
    assert [p.name for p in tmp_path.iterdir()] == ["graph_best.npy"]  # no temporary file left


def test_a_write_removes_what_killed_writers_left_and_keeps_a_live_writers_file(tmp_path):
    target = tmp_path / "run.json"
    dead = tmp_path / f"run.json.999999999-1{TMP_SUFFIX}"  # beyond any pid: its writer is gone
    legacy = tmp_path / f"run.json{TMP_SUFFIX}"  # the single temporary name of earlier versions
    live = tmp_path / f"run.json.{os.getppid()}-1{TMP_SUFFIX}"  # a running process's write in progress
    other = tmp_path / f"run.jsonl.999999999-1{TMP_SUFFIX}"  # another file's
    for f in (dead, legacy, live, other):
        f.write_text("half")
    with atomic_path(target) as tmp:
        tmp.write_text("{}")
    assert target.read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["run.json", live.name, other.name])


def test_pool_workers_end_with_their_parent(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent("""
        import time
        from causal_act.utils.workers import worker_pool

        if __name__ == "__main__":
            pool = worker_pool(2)
            for _ in range(2):
                pool.submit(time.sleep, 600)
            time.sleep(600)
    """))
    _kill_parent_and_check_children([sys.executable, str(script)], 2, tmp_path)


def _product(worker, a: int, b: int) -> int:
    """A task: its process's worker (None: the TaskRunner has no factory), then its arguments."""
    assert worker is None
    return a * b


def _total(worker, a: int, b: int) -> int:
    assert worker is None
    return a + b


@pytest.mark.parametrize("workers", [1, 2])
def test_task_runner_runs_every_task_and_stops_when_told(workers):
    """The one episode loop of evaluate / run_search / record_dataset: here or in a pool, same results."""
    import itertools

    from causal_act.utils.workers import TaskRunner

    with TaskRunner(workers) as tasks:
        assert sorted(tasks.run(_product, [(i, i) for i in range(5)])) == [0, 1, 4, 9, 16]
    got: list[int] = []
    with TaskRunner(workers) as tasks:  # an endless supply, ended by `more` (a recording's enough successes)
        for result in tasks.run(_total, ((i, 0) for i in itertools.count()), more=lambda n: len(got) + n < 3):
            got.append(result)
    assert len(got) == 3 and len(set(got)) == 3


class _Worker:
    """A process's worker that says when it is built and closed."""

    def __init__(self, calls: list) -> None:
        self.calls = calls
        calls.append("init")

    def close(self) -> None:
        self.calls.append("close")


def test_task_runner_builds_and_releases_the_worker_here():
    from causal_act.utils.workers import TaskRunner

    calls = []
    with TaskRunner(1, _Worker, (calls,)) as tasks:
        assert calls == ["init"]
        assert list(tasks.run(lambda worker, s: (isinstance(worker, _Worker), len(s)), [("ab",)])) == [(True, 2)]
    assert calls == ["init", "close"]
    with pytest.raises(ValueError, match="workers"):
        TaskRunner(0)


def test_watchdog_alone_ends_an_orphan(tmp_path):
    """Where the kernel's parent-death signal is missing, the watchdog thread ends the orphan."""
    child = tmp_path / "child.py"
    child.write_text(textwrap.dedent("""
        import os, sys, threading, time
        from causal_act.utils import workers

        threading.Thread(target=workers._watch, args=(os.getppid(),), daemon=True).start()
        print("armed", flush=True)
        time.sleep(600)
    """))
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import subprocess, sys, time
        p = subprocess.Popen([sys.executable, {str(child)!r}], stdout=subprocess.PIPE)
        p.stdout.readline()
        print(p.pid, flush=True)
        time.sleep(600)
    """)], stdout=subprocess.PIPE)
    orphan = int(parent.stdout.readline())
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while _alive(orphan) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = _alive(orphan)
    if alive:
        os.kill(orphan, signal.SIGKILL)
    assert not alive, "the orphan outlived its parent by 10 s"


TINY_IMAGE = dict(image_size=SMALL, backbone_weights=None, backbone_init="scratch", norm="group_norm",
                  hidden_dim=32, n_heads=4, dim_feedforward=64, n_encoder_layers=1, n_vae_encoder_layers=1,
                  n_decoder_layers=1, chunk_size=100)


def _checkpoint(directory: Path, policy: str = "act") -> Path:
    if policy == "act":
        model = ACTPolicy(ACTConfig(**TINY_IMAGE))
    else:
        from causal_act.policies.causal_act import CausalACTConfig, CausalACTPolicy

        model = CausalACTPolicy(CausalACTConfig(**TINY_IMAGE, graph_granularity="token"))
    model.set_normalization({OBS_QPOS: {"mean": torch.zeros(14), "std": torch.ones(14)},
                             ACTION: {"mean": torch.zeros(14), "std": torch.full((14,), 0.05)}})
    extra = {"dataset": {"scene": {"name": "distractors"}, "seeds": [0, 1, 2],
                         "image_pipeline": ImagePipeline(SMALL).to_dict()}, "step": 7, "train_seed": 3}
    return save_checkpoint(directory, model, extra=extra)


@pytest.mark.parametrize("command", ["record", "eval", "search"])
def test_killed_command_leaves_no_workers(command, tmp_path):
    cli = [sys.executable, "-m", "causal_act.cli.main"]
    if command == "record":
        args = ["record", "--scene", "distractors", "--episodes", "4", "--workers", "2", "--image-size", "48x64",
                "--out", str(tmp_path / "data")]
    elif command == "eval":
        args = ["eval", "--ckpt", str(_checkpoint(tmp_path / "act")), "--scene", "distractors", "--episodes", "4",
                "--workers", "2", "--videos", "0", "--out", str(tmp_path / "eval")]
    else:
        args = ["search", "--ckpt", str(_checkpoint(tmp_path / "causal", "causal_act")), "--iterations", "2",
                "--episodes-per-iteration", "2", "--workers", "2", "--out", str(tmp_path / "search")]
    _kill_parent_and_check_children(cli + args, 2, tmp_path)


# --------------------------------------------------------------------------------------------------------------
# 4-5. Damaged and non-finite data: the reader's error, naming the file and the key, comes first.
# --------------------------------------------------------------------------------------------------------------
def test_truncated_episode_in_train_names_the_file(tmp_path, capsys):
    data = _dataset(tmp_path / "data")
    bad = data / "episode_1.hdf5"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 3])
    with pytest.raises(DatasetError, match=re.escape(f"{bad}: not a readable HDF5 file")):
        load_demonstrations(data)
    with pytest.raises(DatasetError, match=re.escape(str(bad))):
        load_demonstrations(data, in_memory=False)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "2"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err


@pytest.mark.parametrize("key, value, held_out", [
    ("action", np.nan, True), ("action", np.inf, False), ("qpos", -np.inf, False), ("qpos", np.nan, True),
    ("qvel", np.nan, False),
])
def test_non_finite_values_are_refused_with_file_and_key(tmp_path, key, value, held_out):
    data = _dataset(tmp_path / "data")
    _, val = split_episodes(3)
    index = val[0] if held_out else next(i for i in range(3) if i not in val)
    ep = _episode(index)
    getattr(ep, key)[7, 2] = value
    path = data / f"episode_{index}.hdf5"
    write_episode(path, ep)
    h5key = {"action": "/action"}.get(key, f"/observations/{key}")
    message = f"{path}: key '{h5key}' holds 1 non-finite value(s) (NaN or Inf), the first at step 7, column 2"
    with pytest.raises(DatasetError, match=re.escape(message)):
        train(_cfg(data, tmp_path / "run"), progress=False)
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------------------------------------------
# 6. Checkpoints: a checksum of the weights, finite weights, no unknown top-level keys.
# --------------------------------------------------------------------------------------------------------------
def _small_model() -> ACTPolicy:
    model = ACTPolicy(ACTConfig(**BLIND))
    model.set_normalization({OBS_QPOS: {"mean": torch.zeros(14), "std": torch.ones(14)},
                             ACTION: {"mean": torch.zeros(14), "std": torch.ones(14)}})
    return model


def _small_checkpoint(directory: Path) -> Path:
    return save_checkpoint(directory, _small_model(), extra={"step": 1})


def test_overwritten_weights_are_refused(tmp_path):
    ckpt = _small_checkpoint(tmp_path / "ckpt")
    load_checkpoint(ckpt)  # intact: loads
    weights = ckpt / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 4096] = os.urandom(4096)  # inside the tensors: the header still parses
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=re.escape(f"{weights} does not match the checksum 'weights_sha256'")):
        load_checkpoint(ckpt)
    assert main(["eval", "--ckpt", str(ckpt), "--scene", "distractors", "--episodes", "1", "--workers", "1"]) == 2


def test_non_finite_weights_are_refused(tmp_path):
    model = _small_model()
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] = float("nan")
    ckpt = save_checkpoint(tmp_path / "nan", model, extra={"step": 1})  # a diverged model, checksum and all
    with pytest.raises(CheckpointError, match=r"model.safetensors: key .* holds 1 non-finite value\(s\)"):
        load_checkpoint(ckpt)


def test_unknown_top_level_key_is_refused_and_old_checkpoints_load(tmp_path):
    ckpt = _small_checkpoint(tmp_path / "ckpt")
    config = ckpt / "config.json"
    meta = json.loads(config.read_text())
    config.write_text(json.dumps({**meta, "extr": {"step": 2}}))
    with pytest.raises(CheckpointError, match=r"config.json: unknown top-level key\(s\) \['extr'\]"):
        load_checkpoint(ckpt)
    config.write_text(json.dumps({**meta, "policy_type": "gpt"}))
    with pytest.raises(CheckpointError, match=re.escape(f"checkpoint file {config}: unknown policy_type 'gpt'")):
        load_checkpoint(ckpt)
    config.write_text(json.dumps(as_saved_before_the_checksums(meta)))  # as written before the checksum existed
    _, _, extra = load_checkpoint(ckpt)
    assert extra == {"step": 1}


def test_a_graph_of_the_wrong_shape_is_named(tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "causal", "causal_act")
    np.save(tmp_path / "wrong.npy", np.ones((3, 3), np.uint8))
    assert main(["eval", "--ckpt", str(ckpt), "--scene", "distractors", "--episodes", "1", "--workers", "1",
                 "--out", str(tmp_path / "ev"), "--graph", str(tmp_path / "wrong.npy")]) == 2
    assert "graph 'wrong.npy': graph of shape (3, 3)" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------------------
# 7. Scene files: refuse what cannot be simulated, warn about a deliberate break of a built-in rule.
# --------------------------------------------------------------------------------------------------------------
def _scene_file(tmp_path, distractors, **top) -> Path:
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"name": "mine", "distractors": distractors, **top}))
    return path


@pytest.mark.parametrize("distractors, top, message", [
    ([{"pos": [5, 5]}], {}, r"distractors\[0\]: at \[5.0, 5.0\] \(size 0.04\) it is off the table"),
    ([{"pos": [0.6, 0.8]}], {}, r"distractors\[0\]: .* it is off the table"),  # the centre is on, an edge is not
    ([{"pos": [0.1, 0.5]}], {}, r"distractors\[0\]: .* overlaps the target cube's sampling square"),
    ([{"pos": [0.3, 0.8]}, {"pos": [0.33, 0.8]}], {}, r"distractors\[1\]: .* overlaps distractors\[0\]"),
    ([{"pos": [-0.2, 0.8], "color": "red"}], {}, r"distractors\[0\]: 'color' must be \[r, g, b\]"),
    ([{"pos": [-0.2, 0.8], "color": [1, 0, 2]}], {}, r"distractors\[0\]: 'color' must be .* in \[0, 1\]"),
    ([{"pos": ["a", 0]}], {}, r"distractors\[0\]: 'pos' must be \[x, y\] in metres, got \['a', 0\]"),
    ([{"pos": [float("nan"), 0.8]}], {}, r"distractors\[0\]: 'pos' must be \[x, y\]"),
    ([{"pos": [-0.2, 0.8], "size": "big"}], {}, r"distractors\[0\]: 'size' .* must be a number"),
    ([{"pos": [-0.2, 0.8], "size": 0}], {}, r"distractors\[0\]: 'size' .* in \(0, 0.2\], got 0.0"),
    ([{"pos": [-0.2, 0.8], "color": [0, 0, 1], "rgba": [0, 0, 1, 1]}], {}, r"distractors\[0\]: give 'color' or"),
    ([{"size": 0.04}], {}, r"distractors\[0\]: missing key 'pos'"),
    (["cube"], {}, r"distractors\[0\]: a distractor is an object"),
    (5, {}, r"'distractors' must be a list of objects"),
    ([], {"physical": "no"}, r"'physical' must be true or false"),
    ([], {"name": 3}, r"'name' must be a non-empty string"),
])
def test_scene_file_that_cannot_be_used_names_file_index_and_field(tmp_path, distractors, top, message):
    path = _scene_file(tmp_path, distractors, **top)
    with pytest.raises(ValueError, match=message) as err:
        load_scene(str(path))
    assert str(path) in str(err.value)


@pytest.mark.parametrize("distractor, rule", [
    ({"pos": [-0.2, 0.8], "color": [1, 0.1, 0.1]}, r"hue is \d+ degrees from the target's red; the built-in"),
    ({"pos": [-0.5, 0.5]}, "outside the strips of the built-in scenes"),
])
def test_deliberate_shift_is_allowed_with_a_warning(tmp_path, distractor, rule):
    path = _scene_file(tmp_path, [distractor])
    with pytest.warns(SceneWarning, match=rule) as caught:
        scene = load_scene(str(path))
    assert str(path) in str(caught[0].message) and "distractors[0]" in str(caught[0].message)
    assert len(scene.distractors) == 1


def test_close_distractors_warn_and_built_in_scenes_pass_strictly(tmp_path):
    path = _scene_file(tmp_path, [{"pos": [0.3, 0.8]}, {"pos": [0.345, 0.8]}])  # 5 mm apart
    with pytest.warns(SceneWarning, match=r"distractors\[1\]: it is less than 1 cm from distractors\[0\]"):
        load_scene(str(path))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shipped scenes follow every rule
        assert len(load_scene("distractors").distractors) == 6 and load_scene("clean").distractors == ()


def test_table_bounds_match_the_model():
    import mujoco

    from causal_act.sim import constants as C
    from causal_act.sim.model import build_model

    model = build_model(None).model
    table = model.geom(C.TABLE_GEOM)
    mesh = model.geom_dataid[table.id]
    verts = model.mesh_vert[model.mesh_vertadr[mesh] : model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    world = verts @ data.geom_xmat[table.id].reshape(3, 3).T + data.geom_xpos[table.id]
    np.testing.assert_allclose(world[:, :2].min(0), [C.TABLE_X_RANGE[0], C.TABLE_Y_RANGE[0]], atol=1e-3)
    np.testing.assert_allclose(world[:, :2].max(0), [C.TABLE_X_RANGE[1], C.TABLE_Y_RANGE[1]], atol=1e-3)
    assert abs(world[:, 2].max()) < 1e-3  # the table top is at z = 0


# ---------------------------------------------------------------------------------------------------------
# Issue 25: the first command works on a fresh headless machine; no bad input loses, mixes or silently
# changes a result.

CLI = str(Path(sys.executable).with_name("causal-act"))


def _headless_env() -> dict:
    """This process's environment as a fresh headless machine has it: no GL backend chosen, no display."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")}
    return env | {"OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}


def test_show_and_quickstart_render_in_a_fresh_headless_process(tmp_path):
    """`causal-act show` (its modules import mujoco through expert/ik.py before sim/) and quickstart's first
    part (rollouts of the shipped models, here tiny ones), each in a fresh process with MUJOCO_GL and
    PYOPENGL_PLATFORM unset."""
    png = tmp_path / "clean.png"
    show = subprocess.run([CLI, "show", "--scene", "clean", "--out", str(png), "--image-size", "48x64"],
                          env=_headless_env(), capture_output=True, text=True, cwd=tmp_path)
    assert show.returncode == 0, show.stderr
    assert png.stat().st_size > 1000 and "mujoco was imported before" not in show.stderr
    # quickstart's first part at one episode, without its study (the study's stages are tested in test_study.py)
    models = write_tiny_models(tmp_path)
    quick = subprocess.run([CLI, "quickstart", "--out", str(tmp_path / "qs"), "--models", str(models), "--episodes",
                            "1", "--workers", "2", "--no-videos", "--no-pipeline"], env=_headless_env(),
                           capture_output=True, text=True, cwd=tmp_path)
    assert quick.returncode == 0 and "| Causal-ACT (" in quick.stdout, quick.stderr
    assert "mujoco was imported before" not in quick.stderr


def test_record_renders_in_a_fresh_headless_process(tmp_path):
    """`causal-act record` in a fresh process with MUJOCO_GL unset, and again after a module of the package that
    imports mujoco before anything in sim/ does (expert/ik.py, as `show` does): the backend does not depend on
    the import order inside the package."""
    argv = ["record", "--scene", "distractors", "--episodes", "1", "--image-size", "24x32"]
    result = subprocess.run([CLI, *argv, "--out", str(tmp_path / "ds")], env=_headless_env(), capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "ds" / "episode_0.hdf5").is_file()
    code = textwrap.dedent("""
        import sys
        import causal_act.expert.ik  # imports mujoco first
        from causal_act.cli.main import main
        sys.exit(main(sys.argv[1:]))
    """)
    result = subprocess.run([sys.executable, "-c", code, *argv, "--out", str(tmp_path / "ik_first")],
                            env=_headless_env(), capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "ik_first" / "episode_0.hdf5").is_file() and "mujoco was imported before" not in result.stderr


def test_gl_error_says_what_was_tried_and_blames_no_present_package(tmp_path):
    """mujoco imported before causal_act, MUJOCO_GL unset: the error names the backend tried, what MuJoCo
    bound, and the fix, and does not tell the user to install the libraries that were found."""
    code = textwrap.dedent("""
        import mujoco, warnings
        warnings.simplefilter("ignore")
        from causal_act.sim.env import TransferCubeEnv
        from causal_act.sim.rendering import make_renderer, RenderingUnavailable
        env = TransferCubeEnv("clean", cameras=())
        try:
            make_renderer(env.model, 24, 32)
        except RenderingUnavailable as exc:
            print(exc)
    """)
    result = subprocess.run([sys.executable, "-c", code], env=_headless_env(), capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    if not any(ctypes.util.find_library(library) for library in GL_LIBRARIES.values()):
        pytest.skip("no EGL or OSMesa library on this machine")
    message = result.stdout
    assert "Could not create a MuJoCo renderer: tried MUJOCO_GL=" in message
    assert "mujoco was imported before" in message and "apt-get" not in message


UNWRITABLE = "/proc/1/causal_act_out"  # not writable, even for root (os.access says so for /proc/1)


def _options_cases(tmp: Path) -> list[tuple[list[str], str]]:
    """(argv, the option the error must name) for every bad option value of issue 25."""
    a_file = tmp / "a_file"
    train = ["train", "--data", str(tmp / "data"), "--out", str(tmp / "run")]
    record = ["record", "--scene", "clean", "--episodes", "1", "--out", str(tmp / "ds")]
    evaluate = ["eval", "--ckpt", str(tmp / "run"), "--scene", "clean", "--episodes", "1"]
    search = ["search", "--ckpt", str(tmp / "run")]
    show = ["show", "--scene", "clean"]
    cases = [
        (train + ["--val-every", "0"], "--val-every"), (train + ["--steps", "0"], "--steps"),
        (train + ["--steps", "-4"], "--steps"), (train + ["--threads", "0"], "--threads"),
        (train + ["--ckpt-every", "-1"], "--ckpt-every"), (train + ["--snapshots", "10", "-1"], "--snapshots"),
        (train + ["--seed", "-1"], "--seed"), (record + ["--workers", "0"], "--workers"),
        (record + ["--seed-start", "-5"], "--seed-start"), (evaluate + ["--videos", "-1"], "--videos"),
        (["reproduce", "--seeds", "0", "-1", "--dry-run"], "--seeds"), (show + ["--seed", "-1"], "--seed"),
        (evaluate + ["--ood-log", str(tmp)], "--ood-log"),
    ]
    for argv in (train, record, evaluate + ["--out", str(tmp / "ev")], search + ["--out", str(tmp / "se")],
                 show + ["--out", str(tmp / "x.png")]):
        at = argv.index("--out") + 1
        cases.append((argv[:at] + [UNWRITABLE] + argv[at + 1:], "--out"))  # unwritable
        inside_a_file = str(a_file / "x.png") if argv[0] == "show" else str(a_file)  # an existing file
        cases.append((argv[:at] + [inside_a_file] + argv[at + 1:], "--out"))
    return cases


def test_every_bad_option_is_one_line_naming_the_option_and_nothing_is_written(tmp_path, capsys):
    (tmp_path / "a_file").write_text("not a folder")
    before = sorted(tmp_path.rglob("*"))
    cases = _options_cases(tmp_path)
    assert len(cases) == 23
    for argv, option in cases:
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err.strip()
        assert exit_.value.code == 2, argv
        assert len(err.splitlines()) == 1 and f"error: argument {option}" in err, (argv, err)
        assert "Traceback" not in err
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


def test_record_seed_start_in_the_final_evaluation_range_warns(tmp_path, capsys, monkeypatch):
    import causal_act.data.record as record

    seen = []
    monkeypatch.setattr(record, "record_dataset", lambda cfg: seen.append(cfg) or (_ for _ in ()).throw(
        ValueError("stop here")))
    assert main(["record", "--scene", "clean", "--episodes", "2", "--out", str(tmp_path / "ds"),
                 "--seed-start", "300000"]) == 2
    err = capsys.readouterr().err
    assert "warning: --seed-start 300000" in err and "final-evaluation range 300000..399999" in err
    assert seen and seen[0].seed_start == 300_000
    assert main(["record", "--scene", "clean", "--episodes", "2", "--out", str(tmp_path / "ds")]) == 2
    assert "warning" not in capsys.readouterr().err  # data seeds: no warning


def test_show_out_an_existing_folder_writes_inside_it_and_says_where(tmp_path, capsys):
    assert main(["show", "--scene", "clean", "--out", str(tmp_path), "--image-size", "24x32"]) == 0
    assert (tmp_path / "scene_clean.png").stat().st_size > 500
    assert f"wrote {tmp_path / 'scene_clean.png'}" in capsys.readouterr().out


def test_resume_with_another_dataset_policy_or_config_is_refused_naming_what_differs(dataset, tmp_path):
    run = tmp_path / "run"
    train(_cfg(dataset, run, steps=3), progress=False)
    weights = (run / "last" / "model.safetensors").read_bytes()
    more = _dataset(tmp_path / "more", episodes=4)  # one episode more: the split (and a held-out one) changes
    moved = tmp_path / "moved"
    shutil.copytree(dataset, moved)
    cases = [
        (dict(data=more), r"dataset differs: episodes 3 \(checkpoint\) vs 4 \(this command\).*seeds"),
        (dict(policy="causal-act", overrides={k: v for k, v in BLIND.items() if k != "input_mode"}),
         r"policy 'act' \(checkpoint\) vs 'causal_act' \(this command\)"),
        (dict(overrides={**BLIND, "hidden_dim": 16}),
         r"policy config field\(s\) differ: .*hidden_dim 32 \(checkpoint\) vs 16 \(this command\)"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            train(_cfg(**{"data": dataset, "out": run, "steps": 6, "resume": True, **change}), progress=False)
        assert (run / "last" / "model.safetensors").read_bytes() == weights  # nothing trained, nothing written
    # The same episodes elsewhere (a moved study) are the same dataset: the run continues.
    assert train(_cfg(moved, run, steps=6, resume=True), progress=False)["steps"] == 6


def test_resume_with_changed_model_fields_names_the_field_on_the_command_line(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "--data", str(dataset), "--out", str(run), "--policy", "act", "--steps", "2", "--threads", "1",
            "--precision", "fp32"] + [a for k, v in BLIND.items() for a in ("--set", f"{k}={v}")]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(argv[:-1] + ["chunk_size=5", "--resume", "--steps", "4"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "chunk_size 10 (checkpoint) vs 5 (this command)" in err
    assert "state_dict" not in err and "size mismatch" not in err


def test_a_study_training_of_other_episodes_really_trains_again(tmp_path):
    """`reproduce` rerun with another --episodes marks the trainings "rerun (parameters changed)": the stage
    must train anew on the new dataset (the old run kept beside), not resume the finished run."""
    from causal_act.study import stages as S

    data = _dataset(tmp_path / "data", episodes=3)
    run = tmp_path / "runs" / "act_s0"
    params = {"run": str(run), "data": str(data), "policy": "act", "preset": "cpu", "seed": 0,
              "overrides": dict(BLIND), "steps": 3, "precision": "fp32"}
    assert S.run_train(params, 1)["resumed"] is False
    assert S.run_train(params, 1)["resumed"] is True  # the same dataset: a finished run, nothing to redo
    write_episode(data / "episode_3.hdf5", _episode(3))  # the study's record stage, rerun with --episodes 4
    result = S.run_train(params, 1)
    assert result["resumed"] is False and result["steps"] == 3
    assert json.loads((run / "run.json").read_text())["dataset"]["episodes"] == 4
    assert json.loads((run / "last" / "config.json").read_text())["extra"]["dataset"]["episodes"] == 4
    (old,) = run.parent.glob("act_s0.superseded-*")
    assert json.loads((old / "run.json").read_text())["dataset"]["episodes"] == 3


def test_a_torn_last_line_is_dropped_before_the_next_append(tmp_path):
    from causal_act.utils.io import append_jsonl

    log = tmp_path / "episodes.jsonl"
    append_jsonl(log, {"seed": 0})
    with open(log, "a") as f:
        f.write('{"seed": 1, "trans')  # a kill during the append of seed 1
    append_jsonl(log, {"seed": 1})
    assert log.read_text() == '{"seed": 0}\n{"seed": 1}\n'
    with open(log, "a") as f:
        f.write('{"seed": 2}')  # a whole record that lacks only its newline is kept
    append_jsonl(log, {"seed": 3})
    assert [r["seed"] for r in read_jsonl(log)] == [0, 1, 2, 3] and log.read_text().endswith('{"seed": 3}\n')
    torn_only = tmp_path / "torn_only.jsonl"
    torn_only.write_text('{"se')
    append_jsonl(torn_only, {"seed": 4})
    assert torn_only.read_text() == '{"seed": 4}\n'


def test_a_torn_line_in_recording_jsonl_does_not_swallow_the_next_record(tmp_path):
    out = tmp_path / "ds"
    argv = ["record", "--scene", "clean", "--out", str(out), "--image-size", "24x32"]
    assert main(argv + ["--episodes", "1"]) == 0
    with open(out / "recording.jsonl", "a") as f:
        f.write('{"seed": 1, "succ')  # a kill while seed 1's line was appended
    assert main(argv + ["--episodes", "2"]) == 0
    lines = (out / "recording.jsonl").read_text().splitlines()
    assert [json.loads(line)["seed"] for line in lines] == [0, 1]  # every line whole, seed 1's kept


def test_eval_out_of_another_checkpoint_is_refused_and_a_study_moves_it_aside(tmp_path, capsys):

    first, second = make_checkpoint(tmp_path / "a", tiny_config()), make_checkpoint(tmp_path / "b",
                                                                                     tiny_config(hidden_dim=16))
    out = tmp_path / "eval"
    evaluate(load_policy(first), "distractors", [EVAL], out, videos=0, ood_log=None, progress=False)
    summary = (out / "summary.json").read_text()
    argv = ["eval", "--ckpt", str(second), "--scene", "distractors", "--episodes", "1", "--seed-start", str(EVAL),
            "--out", str(out), "--videos", "0", "--workers", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{out} holds the evaluation of another checkpoint: its weights differ ({first}" in err
    assert len(err.strip().splitlines()) == 1
    assert (out / "summary.json").read_text() == summary and len(read_jsonl(out / "episodes.jsonl")) == 1
    # The same checkpoint resumes there; a study whose model was trained again moves the old folder aside.
    supersede_evaluation_of_another_checkpoint(out, load_policy(first).identity)
    assert out.is_dir()
    supersede_evaluation_of_another_checkpoint(out, load_policy(second).identity)
    assert not out.exists() and len(list(tmp_path.glob("eval.superseded-*"))) == 1


def test_an_evaluation_resumes_only_with_the_same_weights_and_config_json(tmp_path):

    ckpt = make_checkpoint(tmp_path / "ckpt", tiny_config())
    out = tmp_path / "eval"
    evaluate(load_policy(ckpt), "distractors", [EVAL], out, videos=0, ood_log=None, progress=False)
    (out / "summary.json").unlink()  # killed before its summary
    again = evaluate(load_policy(ckpt), "distractors", [EVAL], out, videos=0, ood_log=None, progress=False)
    assert again["episodes_resumed"] == 1
    (out / "summary.json").unlink()
    meta = json.loads((ckpt / "config.json").read_text())
    meta["extra"]["step"] = 8  # config.json changed, the weights not (an old checkpoint: no config checksum)
    (ckpt / "config.json").write_text(json.dumps(as_saved_before_the_checksums(meta, weights=False)))
    changed = evaluate(load_policy(ckpt), "distractors", [EVAL], out, videos=0, ood_log=None, progress=False)
    assert changed["episodes_run_now"] == 1 and changed["episodes_resumed"] == 0
    assert changed["ckpt_config_sha256"] != again["ckpt_config_sha256"]


def test_nan_or_edited_normalization_in_config_json_is_refused_naming_the_field(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "ckpt", tiny_config())
    meta = json.loads((ckpt / "config.json").read_text())
    for value, message in ((float("nan"), "holds 1 non-finite value(s) (NaN or Inf), the first at index 2"),
                           (0.5, "differs from the statistics stored with the weights")):
        edited = json.loads(json.dumps(meta))
        edited["normalization"][ACTION]["mean"][2] = value
        (ckpt / "config.json").write_text(json.dumps(edited))
        with pytest.raises(CheckpointError, match=re.escape(f"'normalization' {ACTION}.mean {message}")):
            load_checkpoint(ckpt)
        assert main(["eval", "--ckpt", str(ckpt), "--scene", "distractors", "--episodes", "1",
                     "--out", str(tmp_path / "ev")]) == 2
        assert "config.json: 'normalization'" in capsys.readouterr().err and not (tmp_path / "ev").exists()


def test_a_zero_length_episode_is_refused_naming_the_file_before_run_json(tmp_path, capsys):
    import h5py

    data = _dataset(tmp_path / "data", episodes=3)
    with h5py.File(data / "episode_1.hdf5", "r+") as f:  # the same file, every array cut to zero steps
        names = []
        f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) and obj.ndim >= 1
                     and obj.shape[0] == STEPS else None)
        for name in names:
            value = f[name][:0]
            del f[name]
            f.create_dataset(name, data=value)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "2"]) == 2
    err = capsys.readouterr().err
    assert f"{data / 'episode_1.hdf5'}: key '/action' has no steps" in err
    assert not (tmp_path / "run" / "run.json").exists()


def _old_checkpoint(directory: Path, action_std: float) -> Path:
    """A tiny random ACT (make_checkpoint's weights) whose action std is `action_std`, saved as a checkpoint from
    before the checksum: config.json without `weights_sha256`, so nothing says whether its weights are the ones
    trained."""
    torch.manual_seed(0)
    model = ACTPolicy(tiny_config())
    model.set_normalization({OBS_QPOS: {"mean": torch.zeros(14), "std": torch.ones(14)},
                             ACTION: {"mean": torch.zeros(14), "std": torch.full((14,), action_std)}})
    extra = {"dataset": {"scene": {"name": "distractors"}, "seeds": [0, 1, 2],
                         "image_pipeline": ImagePipeline(SMALL).to_dict()}, "step": 7, "train_seed": 3}
    save_checkpoint(directory, model, extra=extra)
    meta = json.loads((directory / "config.json").read_text())
    (directory / "config.json").write_text(json.dumps(as_saved_before_the_checksums(meta)))
    load_checkpoint(directory)  # an old checkpoint: it loads
    return directory


def test_the_environment_refuses_a_non_finite_action_and_a_step_mujoco_flags_unstable():
    from causal_act.sim import SimulationUnstable, TransferCubeEnv

    env = TransferCubeEnv("clean", image_size=SMALL, cameras=())
    _, info = env.reset(seed=5)
    env.step(np.zeros(14))
    bad = np.zeros(14)
    bad[3] = np.nan
    with pytest.raises(SimulationUnstable, match=re.escape(
            "seed 5, step 1: the action holds 1 non-finite value(s) (NaN or Inf), the first at index 3")):
        env.step(bad)
    bad[3] = np.inf  # MuJoCo would clip an Inf target to the joint's range without a word
    with pytest.raises(SimulationUnstable, match="seed 5, step 1: the action holds 1 non-finite"):
        env.step(bad)
    env.reset(seed=5)
    bang_bang = np.where(np.arange(14) % 2, 1e3, -1e3)  # every joint driven to its limits, reversed every step
    with pytest.raises(SimulationUnstable, match=r"seed 5, step \d+: the simulation became unstable \(MuJoCo's "
                                                 r"mjWARN_BADQACC: NaN, Inf or huge value in QACC at DOF \d+"):
        for t in range(200):  # MuJoCo resets the state (and warns) and would go on as if nothing happened
            env.step(bang_bang * (-1) ** t)


def test_an_old_checkpoint_that_makes_the_simulation_unstable_fails_the_evaluation(tmp_path, capsys):
    """An old checkpoint (no checksum) with a huge action std: its actions slam the joints from limit to limit
    until MuJoCo flags the simulation unstable (and silently resets it), or they overflow to Inf. The evaluation
    fails naming the seed and the step, writes no summary, and keeps the episodes finished before."""
    from causal_act.sim import SimulationUnstable

    ckpt = _old_checkpoint(tmp_path / "huge_std", 1e6)
    out = tmp_path / "eval"
    with pytest.raises(SimulationUnstable, match=r"seed 300000, step \d+: the simulation became unstable \(MuJoCo's "
                                                 r"mjWARN_BADQACC.* no summary\.json written \(1 of 2 episodes"):
        evaluate(load_policy(ckpt), "distractors", [EVAL + 1, EVAL], out, videos=0, ood_log=None, progress=False,
                 workers=1)
    assert [r["seed"] for r in read_jsonl(out / "episodes.jsonl")] == [EVAL + 1]  # the stable episode stays
    assert not (out / "summary.json").exists()

    overflow = _old_checkpoint(tmp_path / "overflow", 3e38)  # finite, but std * (a policy output > 1.2) is Inf
    ood_log = tmp_path / "ood_log.jsonl"
    argv = ["eval", "--ckpt", str(overflow), "--scene", "clean", "--episodes", "2", "--workers", "2",
            "--videos", "2", "--out", str(tmp_path / "ev"), "--ood-log", str(ood_log), "--why", "a test"]
    capsys.readouterr()
    assert main(argv) == 2
    *bar, err = capsys.readouterr().err.strip().splitlines()  # the progress bar's lines, then one line of error
    notes = [line for line in bar if line.startswith("note: ")]  # an old checkpoint: said once, by the parent
    assert len(notes) == 1 and "saved before the checksums" in notes[0], bar
    bar = [line for line in bar if line and line not in notes]  # (tqdm's first '\r' follows the note's newline)
    assert all(line.startswith("eval clean:") for line in bar) and "Traceback" not in err, (bar, err)
    assert re.match(r"causal-act eval: error: seed 30000[01], step \d+: the action holds \d+ non-finite value\(s\) "
                    r"\(NaN or Inf\)", err), err
    assert not (tmp_path / "ev" / "summary.json").exists() and not list(tmp_path.rglob("*.partial.mp4"))
    (logged,) = read_jsonl(ood_log)  # the look at the test scene is on record, as a failure
    assert logged["why"] == "a test" and "non-finite" in logged["failed"] and "transferred" not in logged


# --------------------------------------------------------------------------------------------------------------
# Issue 48: nothing written where it should not be, nothing changed without a word (each fails on 7b5902c)
# --------------------------------------------------------------------------------------------------------------
ROOT = Path(__file__).resolve().parents[1]
HOSTILE_NAME = "a/../../../ESCAPED"


def test_a_hostile_scene_name_never_becomes_a_path_outside_the_output_folder(tmp_path, capsys):
    scene = tmp_path / "hostile.json"  # a valid layout under a name that is a path
    scene.write_text(json.dumps({"name": HOSTILE_NAME, "distractors": [{"pos": [-0.2, 0.8]}]}))
    run = tmp_path / "deep" / "er" / "run"
    _checkpoint(run / "best", "causal_act")
    # search's default output is RUN/search_<scene>: it stays in RUN
    assert main(["search", "--ckpt", str(run), "--scene", str(scene), "--iterations", "1", "--workers", "1",
                 "--ood-log", str(tmp_path / "ood.jsonl")]) == 0
    # eval's default folder (named after the file) and show's default picture (outputs/, named after the scene)
    np.save(tmp_path / "ones.npy", np.ones((2, 2), np.uint8))
    assert main(["eval", "--ckpt", str(run), "--scene", str(scene), "--episodes", "1", "--workers", "1",
                 "--videos", "0", "--graph", str(tmp_path / "ones.npy"), "--ood-log", str(tmp_path / "ood.jsonl")]) == 0
    bare = tmp_path / "hostile_scene"  # a scene file without the .json ending
    bare.write_text(scene.read_text())
    cwd = os.getcwd()
    os.chdir(tmp_path / "deep")
    try:
        assert main(["show", "--scene", str(bare), "--image-size", "48x64"]) == 0
    finally:
        os.chdir(cwd)
    capsys.readouterr()
    assert not list(tmp_path.rglob("ESCAPED*")), list(tmp_path.rglob("ESCAPED*"))
    searched = [p for p in run.iterdir() if p.name.startswith("search_")]
    assert len(searched) == 1 and (searched[0] / "trace.jsonl").is_file() and (run / "graph_best.npy").is_file()
    assert (run / "eval").is_dir() and len(list((run / "eval").glob("hostile_*/summary.json"))) == 1
    assert (tmp_path / "deep" / "outputs" / "scene_hostile_scene.png").is_file()
    written = {p for p in tmp_path.rglob("*") if p.is_file()}
    outside = [p for p in written if not (p.is_relative_to(run) or p.is_relative_to(tmp_path / "deep" / "outputs"))
               and p.parent != tmp_path]
    assert not outside, outside

    from causal_act.sim.scene import safe_path_component, scene_tag  # the rule itself

    for name in (HOSTILE_NAME, "..", ".", "/etc/passwd", "a\\b", "x" * 300, "nul\x00byte", "~", "randomized:3"):
        tag = safe_path_component(name)
        assert tag and "/" not in tag and "\\" not in tag and not tag.startswith(".") and len(tag) <= 73, tag
        assert Path(tag).name == tag and tag not in (".", "..")
    assert safe_path_component("a/b") != safe_path_component("a_b")  # changed names stay apart
    assert scene_tag("distractors") == "distractors" and scene_tag("randomized:3") == "randomized_3"


def _copy_shipped(tmp_path: Path, name: str) -> Path:
    folder = tmp_path / "models" / name
    shutil.copytree(ROOT / "models" / name, folder)
    return folder


def test_an_edited_config_json_is_refused_and_the_shipped_models_load_as_shipped(tmp_path, capsys):
    CONFIG_SHA256 = "config_sha256"
    for name in ("act-cpu", "causal-act-cpu"):  # no config checksum in them: their digests are pinned
        meta = json.loads((ROOT / "models" / name / "config.json").read_text())
        assert "weights_sha256" in meta and CONFIG_SHA256 not in meta
        load_checkpoint(ROOT / "models" / name)
    assert capsys.readouterr().err == ""  # as today: without a word

    edited = _copy_shipped(tmp_path, "causal-act-cpu")  # graph_site image -> features: 668 -> 652 on seed 100000
    meta = json.loads((edited / "config.json").read_text())
    meta["config"]["graph_site"] = "features"
    (edited / "config.json").write_text(json.dumps(meta, indent=2))
    with pytest.raises(CheckpointError, match=re.escape(f"{edited / 'config.json'} was edited after saving")):
        load_checkpoint(edited)
    assert main(["eval", "--ckpt", str(edited), "--scene", "distractors", "--episodes", "1", "--graph", "full",
                 "--out", str(tmp_path / "ev"), "--ood-log", str(tmp_path / "ood.jsonl")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "was edited after saving" in err[0] and not (tmp_path / "ev").exists()

    ckpt = make_checkpoint(tmp_path / "new", tiny_config())  # a new checkpoint: config.json has its checksum
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta[CONFIG_SHA256]
    (ckpt / "config.json").write_text(json.dumps({**meta, "extra": {**meta["extra"], "train_seed": 4}}, indent=1))
    with pytest.raises(CheckpointError, match="was edited after saving"):
        load_checkpoint(ckpt)
    (ckpt / "config.json").write_text(json.dumps(meta, indent=4))  # re-indented only: the same content
    load_checkpoint(ckpt)
    old = {k: v for k, v in meta.items() if k != CONFIG_SHA256}  # saved before the config checksum: a note
    (ckpt / "config.json").write_text(json.dumps(old))
    load_checkpoint(ckpt)
    assert "has no 'config_sha256' (saved before the config checksum)" in capsys.readouterr().err


def test_a_removed_weights_checksum_is_refused(tmp_path):
    tampered = _copy_shipped(tmp_path, "act-cpu")  # one weight byte changed, weights_sha256 deleted
    weights = tampered / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 1  # one bit of one weight, in the middle of the tensors
    weights.write_bytes(bytes(data))
    meta = json.loads((tampered / "config.json").read_text())
    del meta["weights_sha256"]
    (tampered / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="lacks 'weights_sha256' although it was saved with one"):
        load_checkpoint(tampered)
    meta["image_pipeline"] = meta.pop("image_normalization")  # truly as saved before the checksum: loads, said
    (tampered / "config.json").write_text(json.dumps(meta))
    load_checkpoint(tampered)


def test_search_keep_varying_is_part_of_its_resume_settings(tmp_path):
    from causal_act.policies.causal_act import CausalACTConfig, CausalACTPolicy
    from causal_act.search.run import run_search

    from test_search import TINY
    from test_search import make_checkpoint as make_search_checkpoint

    run = make_search_checkpoint(tmp_path / "img", CausalACTPolicy,
                                 CausalACTConfig(**TINY, graph_granularity="token", graph_site="image"))
    out = tmp_path / "s"
    run_search(load_policy(run), iterations=2, keep_varying=True, workers=1, out_dir=out, ood_log=None, progress=False)
    graph = (out / "graph_best.npy").read_bytes()
    with pytest.raises(ValueError, match=r"holds a search with other settings \(keep_varying differ: keep_varying: "
                                         r"true there, absent here\)"):
        run_search(load_policy(run), iterations=2, workers=1, out_dir=out, ood_log=None, progress=False)
    assert (out / "graph_best.npy").read_bytes() == graph  # g* not rewritten
    again = run_search(load_policy(run), iterations=2, keep_varying=True, workers=1, out_dir=out, ood_log=None,
                       progress=False)
    assert again["diagnostics"]["iterations_run_now"] == 0


def _two_recordings(tmp_path: Path) -> tuple[Path, Path]:
    from causal_act.data.hdf5 import write_episode

    from test_lerobot_format import _episode

    first, second = tmp_path / "rec_a", tmp_path / "rec_b"
    for folder, lengths in ((first, (30, 24, 36)), (second, (20, 22))):
        for i, steps in enumerate(lengths):
            write_episode(folder / f"episode_{i}.hdf5", _episode(i, steps))
    return first, second


def test_export_refuses_an_export_of_another_recording(tmp_path, capsys):
    from causal_act.data import lerobot as L

    first, second = _two_recordings(tmp_path)
    out = tmp_path / "ds"
    assert main(["export", "--data", str(first), "--out", str(out)]) == 0
    info = (out / L.INFO_PATH).read_text()
    assert main(["export", "--data", str(second), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out} holds the export of another recording ({first}, 3 episode(s); this one: {second}, 2" in err
    assert (out / L.INFO_PATH).read_text() == info  # 3 episodes, not rebuilt from the other 2
    assert main(["export", "--data", str(first), "--out", str(out), "--task", "another task"]) == 2
    assert "with another task" in capsys.readouterr().err


def test_export_checks_its_files_sizes_before_saying_up_to_date(tmp_path, capsys):
    first, _ = _two_recordings(tmp_path)
    out = tmp_path / "ds"
    assert main(["export", "--data", str(first), "--out", str(out)]) == 0
    (video,) = (out / "videos").rglob("*.mp4")
    size = video.stat().st_size
    video.write_bytes(video.read_bytes()[: size // 2])  # a truncated video
    assert main(["export", "--data", str(first), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "up to date" not in captured.out and "3 episode(s) encoded now" in captured.out
    assert f"{out} is damaged ({video} is {size // 2} bytes, {size} when it was written): rebuilt" in captured.err
    assert video.stat().st_size == size
    assert main(["export", "--data", str(first), "--out", str(out)]) == 0
    assert "up to date" in capsys.readouterr().out


def _layout_file(path: Path, name: str, distractors: list) -> Path:
    path.write_text(json.dumps({"name": name, "distractors": distractors}))
    return path


def test_a_scene_file_named_like_a_built_in_with_another_layout_never_replaces_its_evaluation(tmp_path):
    ckpt = make_checkpoint(tmp_path / "ckpt", tiny_config())
    # A file called distractors with another layout: its default folder is its own, the real one's stays.
    fake = _layout_file(tmp_path / "distractors.json", "distractors", [{"pos": [-0.3, 0.27]}])
    argv = ["eval", "--ckpt", str(ckpt), "--episodes", "1", "--seed-start", str(EVAL), "--workers", "1",
            "--videos", "0", "--ood-log", str(tmp_path / "ood.jsonl")]
    assert main(argv + ["--scene", "distractors"]) == 0
    real = ckpt / "eval" / f"distractors_{EVAL}_1" / "summary.json"
    before = real.read_text()
    assert main(argv + ["--scene", str(fake)]) == 0
    assert real.read_text() == before
    (other,) = [p for p in (ckpt / "eval").iterdir() if p.name.startswith("distractors-")]
    assert json.loads((other / "summary.json").read_text())["scene"]["distractors"][0]["pos"] == [-0.3, 0.27]
    # ... and evaluated into the real one's folder, it is refused, not a note and a replaced summary.json
    with pytest.raises(ValueError, match=re.escape("holds an evaluation of other settings (scene: 'distractors' "
                                                   "there, 'distractors' here (the same name, another layout))")):
        evaluate(load_policy(ckpt), fake, [EVAL], real.parent, videos=0, ood_log=None, progress=False)
    assert real.read_text() == before


def test_the_ood_log_and_the_evaluation_key_know_a_scene_by_its_layout(tmp_path):
    # The clean layout under another name is clean (logged, and the same evaluation key); a file that only
    # calls itself clean is not.
    ckpt = make_checkpoint(tmp_path / "ckpt", tiny_config())
    log = tmp_path / "ood.jsonl"
    copy = _layout_file(tmp_path / "mine.json", "mine", [])
    first = evaluate(load_policy(ckpt), "clean", [EVAL], tmp_path / "c1", videos=0, ood_log=log, why="test",
                     progress=False)
    second = evaluate(load_policy(ckpt), copy, [EVAL], tmp_path / "c2", videos=0, ood_log=log, why="test",
                      progress=False)
    assert first["settings_key"] == second["settings_key"]
    named = _layout_file(tmp_path / "clean.json", "clean", [{"pos": [-0.3, 0.27]}])
    evaluate(load_policy(ckpt), named, [EVAL], tmp_path / "c3", videos=0, ood_log=log, why="test", progress=False)
    logged = read_jsonl(log)
    assert [(r["scene"], r.get("scene_name"), Path(r["out_dir"]).name) for r in logged] == \
        [("clean", None, "c1"), ("clean", "mine", "c2")]


def test_duplicate_keys_in_a_scene_file_are_an_error(tmp_path):
    # An error naming the key, at the top and in a distractor (JSON would keep the last).
    for text, key in (('{"name": "a", "name": "b"}', "name"),
                      ('{"name": "a", "distractors": [{"pos": [-0.3, 0.27], "pos": [0.3, 0.27]}]}', "pos")):
        (tmp_path / "dup.json").write_text(text)
        with pytest.raises(ValueError, match=re.escape(f"the key '{key}' is given twice in one object")):
            load_scene(tmp_path / "dup.json")


def _lerobot_export(tmp_path: Path, monkeypatch) -> tuple[Path, Path]:
    """A small LeRobot export and the training cache folder (CAUSAL_ACT_CACHE) the test uses."""
    from causal_act.data import lerobot as L
    from causal_act.data.hdf5 import write_episode

    from test_lerobot_format import _episode

    recording, exported = tmp_path / "rec", tmp_path / "lerobot"
    for i, steps in enumerate((30, 24)):
        write_episode(recording / f"episode_{i}.hdf5", _episode(i, steps))
    L.export_lerobot(recording, exported, progress=False)
    cache = tmp_path / "cache"
    monkeypatch.setenv(L.CACHE_ENV, str(cache))
    return exported, cache


def test_a_lerobot_folder_without_info_json_says_so(tmp_path, monkeypatch):
    from causal_act.data import lerobot as L

    exported, _ = _lerobot_export(tmp_path, monkeypatch)
    no_info = tmp_path / "no_info"  # a LeRobot folder without meta/info.json
    shutil.copytree(exported, no_info)
    (no_info / L.INFO_PATH).unlink()
    with pytest.raises(DatasetError, match=re.escape(f"{no_info}: no meta/info.json: the folder has a LeRobotDataset")):
        load_demonstrations(no_info)


def test_a_nan_in_a_lerobot_parquet_is_named_there_and_a_bad_cache_is_dropped(tmp_path, monkeypatch):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from causal_act.data import lerobot as L

    exported, cache = _lerobot_export(tmp_path, monkeypatch)
    nan = tmp_path / "nan"  # a NaN in the parquet frames: named there, and no cache made
    shutil.copytree(exported, nan)
    data = nan / L.DATA_PATH.format(chunk_index=0, file_index=0)
    table = pq.read_table(data)
    action = table.column(L.ACTION).combine_chunks()
    values = action.flatten().to_numpy().copy()
    values[14 * 5 + 2] = np.nan
    column = pa.FixedSizeListArray.from_arrays(pa.array(values), 14)
    pq.write_table(table.set_column(table.column_names.index(L.ACTION), L.ACTION, column), data)
    with pytest.raises(DatasetError, match=re.escape(f"{data}: column 'action' holds 1 non-finite value(s) (NaN or "
                                                     "Inf), the first at row 5 (episode 0, frame 5), index 2")):
        load_demonstrations(nan)
    assert not cache.exists() or not any(p.name.startswith("nan-") for p in cache.iterdir())

    load_demonstrations(exported)  # a cache that does not read back is dropped
    (made,) = cache.iterdir()
    with h5py_file(made / "episode_1.hdf5") as f:
        f["action"][3, 0] = np.inf
    with pytest.raises(DatasetError, match=re.escape(f"{exported}: its decoded training cache is refused")):
        load_demonstrations(exported)
    assert not made.exists()
    assert len(load_demonstrations(exported).qpos) == 2  # decoded anew


def test_an_npz_graph_file_is_named_as_such(tmp_path):
    from causal_act.policies.causal_act.graph_io import load_graph

    archive = tmp_path / "g.npy"  # an .npz named .npy
    with open(archive, "wb") as f:
        np.savez(f, graph=np.ones((2, 2), np.uint8))
    with pytest.raises(ValueError, match=re.escape(f"graph file {archive} is an .npz archive (of the array(s) "
                                                   "['graph']), not a .npy array")):
        load_graph(archive)


def test_a_distractor_on_the_sampling_square_is_refused_citing_the_band_checked(tmp_path):
    scene = tmp_path / "near.json"  # 1 mm inside the band the check refuses (the footprint, not the centres)
    scene.write_text(json.dumps({"name": "near", "distractors": [{"pos": [0.239, 0.5]}]}))
    with pytest.raises(ValueError, match=re.escape("its footprint covers x [-0.02, 0.22], y [0.38, 0.62]): this "
                                                   "distractor's centre must lie outside x (-0.04, 0.24)")):
        load_scene(scene)


def test_another_checkpoints_evaluation_says_whether_weights_or_config_json_differ(tmp_path):
    ckpt = make_checkpoint(tmp_path / "ckpt", tiny_config())  # the same path and weights, another config.json
    out = tmp_path / "ev"
    evaluate(load_policy(ckpt), "distractors", [EVAL], out, videos=0, ood_log=None, progress=False)
    model, _, extra = load_checkpoint(ckpt)
    save_checkpoint(ckpt, model, extra={**extra, "step": 8})
    with pytest.raises(ValueError, match=re.escape(f"{out} holds the evaluation of another checkpoint: the weights "
                                                   "are the same but config.json differs (the same path")):
        evaluate(load_policy(ckpt), "distractors", [EVAL], out, videos=0, ood_log=None, progress=False)


def h5py_file(path: Path):
    import h5py

    return h5py.File(path, "r+")
