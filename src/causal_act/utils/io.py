"""Atomic file writes: a killed process never leaves a partial file (or folder) under the final name."""

from __future__ import annotations

import contextlib
import fcntl
import glob
import hashlib
import json
import os
import re
import shutil
import threading
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".partial"
OLD_SUFFIX = ".old"  # a complete folder being replaced, kept until its successor is in place


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; on success it is renamed to ``path`` (atomic on POSIX).

    The temporary name is this writer's own (``NAME.<pid>-<thread>.partial``), so writers of the same file at
    once (two evaluations of one model copying its graph in) do not take each other's file away: the last
    rename wins, and a reader sees one whole version or the other. What a killed writer left of ``path`` (its
    process gone, or this very thread's earlier attempt) is removed first."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path)
    tmp = path.with_name(f"{path.name}.{_writer_tag()}{TMP_SUFFIX}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _writer_tag() -> str:
    return f"{os.getpid()}-{threading.get_ident()}"


def _remove_stale_temporaries(path: Path) -> None:
    """Remove ``path``'s temporaries whose writer cannot still be writing: the old single name, a dead
    process's, or this thread's own (a write of it that was interrupted)."""
    mine = _writer_tag()
    for tmp in path.parent.glob(f"{glob.escape(path.name)}*{TMP_SUFFIX}"):
        tag = tmp.name[len(path.name):-len(TMP_SUFFIX)]
        if tag == "":
            stale = True  # the single temporary name of earlier versions
        elif not re.fullmatch(r"\.\d+-\d+", tag):
            continue  # another file's temporary (NAME.suffix...) or not ours
        else:
            pid = int(tag[1:].split("-")[0])
            stale = tag[1:] == mine or not _alive(pid)
        if stale and tmp.is_file():
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


@contextlib.contextmanager
def atomic_dir(path: str | Path):
    """Yield an empty temporary folder beside ``path``; on success it replaces ``path`` as a whole.

    The previous ``path`` is kept (as ``path.old``) until the new folder is in place, so a kill at any point
    leaves either the old folder, the new one, or (between the two renames) ``path.old`` with no ``path``,
    which `recover_dir` moves back. Leftovers of an earlier kill are cleaned up first.
    """
    path = Path(path)
    recover_dir(path)
    tmp, old = _sibling(path, TMP_SUFFIX), _sibling(path, OLD_SUFFIX)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    shutil.rmtree(old, ignore_errors=True)


def recover_dir(path: str | Path) -> None:
    """Undo what a kill inside `atomic_dir` left: restore ``path.old`` if ``path`` is gone, drop partial folders."""
    path = Path(path)
    tmp, old = _sibling(path, TMP_SUFFIX), _sibling(path, OLD_SUFFIX)
    if old.is_dir():
        if path.exists():
            shutil.rmtree(old, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):  # another process (a DDP rank) moved it back first
                os.replace(old, path)
    if tmp.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)


def _sibling(path: Path, suffix: str) -> Path:
    return path.with_name(path.name + suffix)


def supersede(path: str | Path) -> Path | None:
    """Move a stale output folder aside (never delete results): PATH -> PATH.superseded-<UTC time>; its new
    name, or None when PATH does not exist."""
    path = Path(path)
    if not path.exists():
        return None
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return path.rename(path.with_name(f"{path.name}.superseded-{stamp}"))


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def settings_key(settings: dict[str, Any]) -> str:
    """16 hex digits of the SHA-256 of `settings` as sorted JSON: the key of a job's settings (a ledger's lines,
    `causal_act.evaluation.ledger`) and of a checkpoint's config.json (`causal_act.policies.loaded`)."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def write_json_atomic(path: str | Path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=json_default) + "\n")


def append_jsonl(path: str | Path, record: dict) -> None:
    """Append one line; a line is written with a single write call, so a kill loses at most that line.

    A torn last line (a kill during an earlier append) is dropped first, so the new line is not glued onto it
    and lost with it; a last line that lacks only its newline (a whole record) is kept and ended. Appenders in
    several processes (the OOD log of a study's parallel stages) take turns under an exclusive lock."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(record, default=json_default) + "\n").encode()
    with open(path, "ab+") as f:  # "a": every write goes to the end; "+": the tail can be read
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            _end_last_line(f)
            f.write(line)
            f.flush()
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _end_last_line(f) -> None:
    """Make an append-mode file end with a newline: drop a torn last line, or end a whole one."""
    end = f.seek(0, os.SEEK_END)
    if end == 0:
        return
    f.seek(end - 1)
    if f.read(1) == b"\n":
        return
    start = end
    while start > 0:  # back to the newline before the last line
        start = max(0, start - 65536)
        f.seek(start)
        newline = f.read(end - start).rfind(b"\n")
        if newline >= 0:
            start += newline + 1
            break
    f.seek(start)
    try:
        json.loads(f.read(end - start))
    except (json.JSONDecodeError, UnicodeDecodeError):
        f.truncate(start)  # torn: it was never a record
    else:
        f.write(b"\n")


def rewrite_jsonl(path: str | Path, records: list[dict]) -> None:
    """Replace a JSONL file's lines by ``records`` (atomically: a kill leaves the old file or the new one)."""
    with atomic_path(path) as tmp:
        tmp.write_text("".join(json.dumps(r, default=json_default) + "\n" for r in records))


def read_jsonl(path: str | Path) -> list[dict]:
    """Records of a JSONL file; a torn last line (from a kill) is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def json_default(obj):
    """The ``default=`` of every ``json.dumps`` of the package: numpy arrays and scalars and torch tensors (anything
    with ``tolist``) as lists and numbers, paths as strings."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
