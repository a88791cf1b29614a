"""The grammar of ``--graph``: ``best`` | ``full`` | ``random[:N]`` | a .npy file (see `evaluation.graphs`).

Pure string handling, no torch: the study's planner and the command line read it without loading a policy.
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_RANDOM_GRAPHS = 5


def parse_graph_spec(spec: str) -> tuple[str, int | None]:
    """("best" | "full" | "file", None) or ("random", N)."""
    if spec in ("best", "full"):
        return spec, None
    if spec == "random" or spec.startswith("random:"):
        raw = spec.partition(":")[2] or str(DEFAULT_RANDOM_GRAPHS)
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"--graph {spec!r}: random:N needs an integer N >= 1 (e.g. random:5)")
        return "random", n
    if not spec.endswith(".npy"):
        raise ValueError(f"--graph {spec!r}: expected best, full, random[:N] or a .npy file")
    return "file", None


def graph_tag(spec: str) -> str:
    """Short name of a spec for default folder names: best, full, random5, <file stem>."""
    kind, n = parse_graph_spec(spec)
    return {"random": f"random{n}", "file": Path(spec).stem}.get(kind, kind)
