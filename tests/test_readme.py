"""The README's walk-through runs as written (at tiny sizes), and its links and the docs' links resolve.

The commands come from the README's block marked ``<!-- walkthrough ... -->``, so the docs cannot drift from the
code: the paths of one command must be what the next one reads, and every output that the comment lines under a
command name (``#   -> PATH, PATH``, globs allowed) must exist after it ran.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from causal_act.cli.main import main

from conftest import SMALL
from test_training import TINY

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MARK = "<!-- walkthrough"


def walkthrough() -> list[tuple[list[str], list[str]]]:
    """(argv, outputs named in its comment) for every command of the README's marked block."""
    text = README.read_text()
    assert MARK in text, f"README.md has no {MARK} block"
    block = re.search(r"```(?:bash|sh)\n(.*?)```", text[text.index(MARK):], re.S).group(1)
    commands = []
    for line in block.splitlines():
        if line.lstrip().startswith("#"):  # the outputs of the command above: paths (with a '/'), globs allowed
            commands[-1][1].extend(w.strip("`") for w in re.split(r"[\s,]+", line.lstrip("# ->")) if "/" in w)
        elif line.strip():
            argv = shlex.split(line, comments=True)
            assert argv[0] == "causal-act", line
            commands.append((argv[1:], []))
    return commands


def set_option(argv: list[str], name: str, *values: str) -> list[str]:
    """argv with option `name` set to `values` (replaced where present, else appended)."""
    if name in argv:
        i = argv.index(name)
        n = 1
        while i + n < len(argv) and not argv[i + n].startswith("--"):
            n += 1
        return argv[:i] + [name, *values] + argv[i + n:]
    return argv + [name, *values]


def drop_option(argv: list[str], name: str) -> list[str]:
    i = argv.index(name)
    return argv[:i] + argv[i + 2:]


def tiny(argv: list[str]) -> list[str]:
    """The same command at a test's size: 2 demonstrations at 48 x 64, 2 training steps of a tiny model,
    a 2-iteration search (`robust`: 1 of 4 graphs, 1 card episode), 1 evaluation episode; one process and thread
    each."""
    command = argv[0]
    if command == "record":
        if "--preset" in argv:  # the preset's size, made tiny the way a tiny study does it
            argv = drop_option(argv, "--preset")
        argv = set_option(argv, "--image-size", "x".join(map(str, SMALL)))
        if "--render-size" in argv:
            argv = drop_option(argv, "--render-size")
        return set_option(set_option(argv, "--episodes", "2"), "--workers", "1")
    if command == "train":
        argv = set_option(set_option(argv, "--steps", "2"), "--threads", "1")
        for key, value in TINY.items():
            argv += ["--set", f"{key}={json.dumps(value)}"]
        return argv
    if command == "robust":  # every training tiny, one search iteration (of the recipe's 4 graphs), one card episode
        argv = set_option(set_option(argv, "--steps", "2"), "--search-iterations", "1")
        argv = set_option(set_option(set_option(argv, "--card-episodes", "1"), "--threads", "1"), "--no-timing")
        for key, value in TINY.items():
            argv += ["--set", f"{key}={json.dumps(value)}"]
        return argv
    if command == "search":
        return set_option(set_option(argv, "--iterations", "2"), "--workers", "1")
    if command == "eval":
        return set_option(set_option(set_option(argv, "--episodes", "1"), "--workers", "1"), "--videos", "0")
    raise AssertionError(f"the walk-through has a command this test cannot make tiny: {argv}")


def test_walkthrough_has_the_stages_in_order():
    commands = [argv[0] for argv, _ in walkthrough()]
    assert commands == ["record", "robust", "eval"], commands  # the demonstrations, one command, the OOD test


def test_readme_walkthrough_runs_and_its_paths_chain(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the README's relative paths (data/, runs/, results/) land here
    for argv, outputs in walkthrough():
        assert main(tiny(argv)) == 0, argv
        for pattern in outputs:
            assert list(tmp_path.glob(pattern)), f"`causal-act {' '.join(argv)}` did not write {pattern}"
    # The eval of the clean (OOD test) scene is logged, with the README's reason.
    log = [json.loads(line) for line in (tmp_path / "results" / "ood_log.jsonl").read_text().splitlines()]
    assert [r["scene"] for r in log] == ["clean"]


def _links(page: Path) -> list[str]:
    return [target.split("#")[0] for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text())
            if not re.match(r"[a-z]+:", target) and not target.startswith("#")]


@pytest.mark.parametrize("page", [README, *sorted((ROOT / "docs").glob("*.md")),
                                  *sorted((ROOT / "docs" / "journal").glob("*.md"))],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(page):
    missing = [t for t in _links(page) if t and not (page.parent / t).exists()]
    assert not missing, f"{page.relative_to(ROOT)} links to missing files: {missing}"


def test_readme_is_a_short_page():
    assert len(README.read_bytes()) < 10_000
