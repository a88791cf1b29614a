"""Targeted-intervention search for the causal graph (Algorithm 1, second loop; de Haan et al. 2019).

Each iteration samples a graph g with independent bits g_i ~ Bernoulli(sigmoid(w_i / T)) (w starts at 0, so
the first graphs are uniform), runs `episodes_per_iteration` episodes of the policy under g, records the
returns, and refits w by ridge regression of the return on g (with an intercept, on every (g, return) pair so
far). The answer is g* = 1[w > 0], the mode of p(g) ~ exp<w, g>. This mirrors the authors' code (T = 10,
Ridge(alpha=1.0), one episode per iteration, 50 iterations).

Nothing here knows about the simulator or the policy: `run(reward_fn)` calls `reward_fn(graph, episode)`,
with `graph` a uint8 array of `graph_shape` and `episode` the global 0-based episode index (so the caller
can pick episode seeds deterministically), and expects the episode's return.

Ridge in the dual form. With n pairs and d bits (n <= 50 << d, up to 153,600), centring X and y and solving
the n x n system (K + alpha I) a = y_c with K = X_c X_c^T gives w = X_c^T a and intercept = mean(y) - mean(X) w:
the same solution as sklearn's Ridge(alpha, fit_intercept=True). The hat matrix is H = 11^T/n + K (K + alpha I)^-1,
so the leave-one-out residuals are e_i / (1 - H_ii) exactly, which gives the LOO R^2 diagnostic (poor when the
fit is under-determined, as it is at element level).

Determinism and resuming. The k-th proposal (k = 0, 1, ...) draws its uniforms from a generator seeded by
(seed, k) and thresholds them at sigmoid(w / T), where w is fitted on the first k iterations: it depends
only on the seed and the earlier results. `run(..., trace_path=...)` appends one JSON line per iteration,
including the graph (bit-packed, base64), after a header line with the search settings. Given an existing
trace it checks the header, replays the recorded iterations (checking that each recorded graph is what this
search would propose) and continues, so a killed search ends exactly like an uninterrupted one. A torn last
line (the process died mid-write) is dropped.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from causal_act.policies.causal_act.graph import check_binary, pack_graph, unpack_graph
from causal_act.utils.io import append_jsonl, atomic_path

logger = logging.getLogger(__name__)

TRACE_FORMAT = 1
_HEADER_KEYS = ("graph_shape", "temperature", "alpha", "episodes_per_iteration", "seed")

RewardFn = Callable[[np.ndarray, int], float]


class TargetedInterventionSearch:
    """Linear energy-based search over binary graphs of a fixed shape.

    Args:
        graph_shape: shape of one compact graph (e.g. `CausalACTConfig.graph_shape()`).
        temperature: T in g_i ~ Bernoulli(sigmoid(w_i / T)); larger = more exploration. 10 in the authors' code.
        alpha: ridge penalty on w (the intercept is not penalised). 1.0 in the authors' code.
        episodes_per_iteration: episodes run per sampled graph; each episode is one (g, return) pair of the fit.
        seed: seeds the proposals (see the module docstring).
    """

    def __init__(
        self,
        graph_shape: Sequence[int],
        temperature: float = 10.0,
        alpha: float = 1.0,
        episodes_per_iteration: int = 1,
        seed: int = 0,
    ) -> None:
        shape = tuple(int(v) for v in graph_shape)
        if not shape or any(v < 1 for v in shape):
            raise ValueError(f"graph_shape must be a non-empty tuple of positive ints; got {tuple(graph_shape)!r}")
        if not _finite(temperature) or temperature <= 0:
            raise ValueError(f"temperature must be a finite number > 0; got {temperature!r}")
        if not _finite(alpha) or alpha <= 0:
            raise ValueError(f"alpha must be a finite number > 0; got {alpha!r}")
        if not isinstance(episodes_per_iteration, int) or isinstance(episodes_per_iteration, bool) \
                or episodes_per_iteration < 1:
            raise ValueError(f"episodes_per_iteration must be an int >= 1; got {episodes_per_iteration!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed must be an int >= 0; got {seed!r}")
        self.graph_shape = shape
        self.dim = int(np.prod(shape))
        self.temperature = float(temperature)
        self.alpha = float(alpha)
        self.episodes_per_iteration = episodes_per_iteration
        self.seed = seed

        self.w = np.zeros(self.dim)  # (d,) energy weights
        self.intercept = 0.0
        self.r2_loo: float | None = None
        self._graphs: list[np.ndarray] = []  # per iteration, (d,) uint8
        self._returns: list[list[float]] = []  # per iteration, one return per episode
        # The fit's design matrix, one row per episode, grown by doubling, and its Gram matrix X X^T kept
        # up to date row by row, so that a refit costs O(n d) instead of O(n^2 d).
        self._x = np.zeros((0, self.dim))  # (capacity, d)
        self._gram = np.zeros((0, 0))  # (n, n)
        self._y: list[float] = []

    # ------------------------------------------------------------------------------------------------------
    # State.
    # ------------------------------------------------------------------------------------------------------
    @property
    def iteration(self) -> int:
        """Number of iterations recorded so far (= the index of the next proposal)."""
        return len(self._graphs)

    def settings(self) -> dict[str, Any]:
        return {"graph_shape": list(self.graph_shape), "temperature": self.temperature, "alpha": self.alpha,
                "episodes_per_iteration": self.episodes_per_iteration, "seed": self.seed}

    def probabilities(self) -> np.ndarray:
        """P(g_i = 1) = sigmoid(w_i / T) of the next proposal, shaped like a graph."""
        return _sigmoid(self.w / self.temperature).reshape(self.graph_shape)

    def propose(self) -> np.ndarray:
        """The next graph to try (uint8, `graph_shape`). Calling it again before `record` returns the same graph."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.iteration]))
        u = rng.random(self.dim)  # (d,)
        return (u < _sigmoid(self.w / self.temperature)).astype(np.uint8).reshape(self.graph_shape)

    def record(self, graph: Any, returns: float | Sequence[float]) -> None:
        """Add one iteration: the graph tried and its return(s) (one per episode), then refit w."""
        g = np.asarray(graph)
        if g.shape != self.graph_shape:
            raise ValueError(f"record: graph has shape {g.shape}; this search's graphs have shape {self.graph_shape}")
        check_binary(g, "record: graph")
        rs = [float(returns)] if np.isscalar(returns) else [float(r) for r in returns]
        if not rs or not all(math.isfinite(r) for r in rs):
            raise ValueError(f"record: returns must be one or more finite numbers; got {returns!r}")
        self._graphs.append(g.astype(np.uint8).ravel())
        self._returns.append(rs)
        for r in rs:  # one row per episode: several episodes of one graph give repeated rows
            self._add_row(self._graphs[-1], r)
        self._fit()

    def _add_row(self, g: np.ndarray, r: float) -> None:
        n = len(self._y)
        if n == self._x.shape[0]:
            grown = np.zeros((max(8, 2 * n), self.dim))
            grown[:n] = self._x[:n]
            self._x = grown
        self._x[n] = g
        dots = self._x[: n + 1] @ self._x[n]  # (n+1,): exact integer counts for 0/1 rows
        gram = np.zeros((n + 1, n + 1))
        gram[:n, :n] = self._gram
        gram[n, :], gram[:, n] = dots, dots
        self._gram = gram
        self._y.append(r)

    def _fit(self) -> None:
        y = np.asarray(self._y)  # (n,)
        n = y.shape[0]
        # Centred Gram matrix K = X_c X_c^T from X X^T (the design is never centred explicitly).
        g = self._gram  # (n, n)
        row = g.mean(axis=1)  # (n,)
        k = g - row[:, None] - row[None, :] + g.mean()  # (n, n)
        y_mean = y.mean()
        a = np.linalg.solve(k + self.alpha * np.eye(n), y - y_mean)  # (n,); sum(a) = 0 since K 1 = 0
        x = self._x[:n]  # (n, d)
        x_mean = x.mean(axis=0)  # (d,)
        # X_c^T a = X^T a - mean(X) sum(a); sum(a) is 0 up to rounding (1^T K = 0), subtracted for exactness.
        self.w = x.T @ a - x_mean * a.sum()  # (d,)
        self.intercept = float(y_mean - x_mean @ self.w)
        self.r2_loo = _loo_r2(k, y, self.alpha)

    # ------------------------------------------------------------------------------------------------------
    # Results.
    # ------------------------------------------------------------------------------------------------------
    def best_graph(self) -> np.ndarray:
        """g* = 1[w > 0] (uint8, `graph_shape`): the most probable graph under p(g) ~ exp<w, g>."""
        return (self.w > 0).astype(np.uint8).reshape(self.graph_shape)

    def iteration_returns(self) -> list[float]:
        """Mean return of each recorded iteration."""
        return [float(np.mean(r)) for r in self._returns]

    def graphs(self) -> np.ndarray:
        """(iterations, *graph_shape) uint8: every graph tried so far."""
        return np.stack(self._graphs).reshape(-1, *self.graph_shape) if self._graphs else \
            np.zeros((0, *self.graph_shape), dtype=np.uint8)

    def best_sampled(self) -> tuple[float, np.ndarray, int] | None:
        """(mean return, graph, iteration) of the best iteration so far (the first on ties), or None."""
        if not self._graphs:
            return None
        rets = self.iteration_returns()
        i = int(np.argmax(rets))
        return rets[i], self._graphs[i].reshape(self.graph_shape).copy(), i

    def diagnostics(self) -> dict[str, Any]:
        """Summary numbers of the search so far (JSON-serialisable)."""
        rets = self.iteration_returns()
        best = self.best_sampled()
        return {
            "iterations": self.iteration,
            "episodes": int(sum(len(r) for r in self._returns)),
            "mean_return": float(np.mean(rets)) if rets else None,
            "r2_loo": self.r2_loo,
            "best_graph_kept_fraction": float(self.best_graph().mean()),
            "best_sampled_return": best[0] if best else None,
            "best_sampled_iteration": best[2] if best else None,
            "best_sampled_kept_fraction": float(best[1].mean()) if best else None,
            "intercept": self.intercept,
        }

    # ------------------------------------------------------------------------------------------------------
    # The loop.
    # ------------------------------------------------------------------------------------------------------
    def run(self, reward_fn: RewardFn, iterations: int = 50, trace_path: str | Path | None = None) -> dict[str, Any]:
        """Run until `iterations` iterations are recorded; returns `diagnostics()`.

        trace_path: JSONL trace (see the module docstring). If it exists the search resumes from it; this
        object must then be fresh (nothing recorded yet)."""
        if not isinstance(iterations, int) or iterations < 0:
            raise ValueError(f"iterations must be an int >= 0; got {iterations!r}")
        trace = Path(trace_path) if trace_path is not None else None
        if trace is not None:
            if trace.exists():
                self.resume(trace)
            else:
                if self.iteration:
                    raise ValueError("run: cannot start a new trace for a search that already recorded iterations")
                with atomic_path(trace) as tmp:
                    tmp.write_text(json.dumps({"type": "header", "format": TRACE_FORMAT, **self.settings()}) + "\n")

        while self.iteration < iterations:
            k = self.iteration
            g = self.propose()
            returns = []
            for e in range(self.episodes_per_iteration):
                r = float(reward_fn(g.copy(), k * self.episodes_per_iteration + e))
                if not math.isfinite(r):
                    raise ValueError(f"reward_fn returned a non-finite return {r!r} at iteration {k}")
                returns.append(r)
            self.record(g, returns)
            line = self._trace_line(k, g, returns)
            logger.info("search iteration %d: return %.3f, running mean %.3f, kept %.3f, LOO R^2 %s", k,
                        line["return"], line["running_mean"], line["kept_fraction"], line["r2_loo"])
            if trace is not None:
                append_jsonl(trace, line)
        return self.diagnostics()

    def _trace_line(self, k: int, g: np.ndarray, returns: list[float]) -> dict[str, Any]:
        rets = self.iteration_returns()
        return {
            "type": "iteration",
            "iteration": k,
            "returns": returns,
            "return": float(np.mean(returns)),
            "running_mean": float(np.mean(rets)),
            "kept_fraction": float(g.mean()),
            "best_graph_kept_fraction": float(self.best_graph().mean()),
            "r2_loo": self.r2_loo,
            "graph": pack_graph(g),
        }

    def resume(self, trace_path: str | Path) -> int:
        """Replay a trace written by `run` into this (fresh) search; returns the number of iterations replayed."""
        trace = Path(trace_path)
        if self.iteration:
            raise ValueError("resume: this search already recorded iterations; resume into a fresh one")
        lines = _read_trace_lines(trace)
        if not lines or lines[0].get("type") != "header":
            raise ValueError(f"search trace {trace} does not start with a header line")
        header = lines[0]
        if header.get("format") != TRACE_FORMAT:
            raise ValueError(f"search trace {trace} has format {header.get('format')!r}; expected {TRACE_FORMAT}")
        mine = self.settings()
        for key in _HEADER_KEYS:
            if header.get(key) != mine[key]:
                raise ValueError(
                    f"search trace {trace} was written with {key}={header.get(key)!r}, but this search has "
                    f"{key}={mine[key]!r}"
                )
        for line in lines[1:]:
            k = self.iteration
            if line.get("type") != "iteration" or line.get("iteration") != k:
                raise ValueError(f"search trace {trace}: expected iteration {k}, got {line.get('iteration')!r}")
            g = unpack_graph(line["graph"], self.graph_shape)
            if not np.array_equal(g, self.propose()):
                raise ValueError(
                    f"search trace {trace}: the graph recorded at iteration {k} is not the one this search "
                    "proposes (a different seed, code version or edited trace)"
                )
            self.record(g, line["returns"])
        return self.iteration


# ----------------------------------------------------------------------------------------------------------
# Helpers.
# ----------------------------------------------------------------------------------------------------------
def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free


def _loo_r2(k: np.ndarray, y: np.ndarray, alpha: float) -> float | None:
    """Leave-one-out R^2 of ridge with intercept from the centred Gram matrix k (n, n); None if undefined."""
    n = y.shape[0]
    sst = float(((y - y.mean()) ** 2).sum())
    if n < 3 or sst <= 0.0:
        return None
    smoother = k @ np.linalg.inv(k + alpha * np.eye(n))  # (n, n): centred part of the hat matrix
    hat = smoother + 1.0 / n  # (n, n)
    resid = y - hat @ y  # (n,)
    denom = 1.0 - np.diag(hat)
    if np.any(denom <= 1e-12):
        return None
    press = float(((resid / denom) ** 2).sum())
    return 1.0 - press / sst


def _read_trace_lines(trace: Path) -> list[dict[str, Any]]:
    """Parsed lines of a trace. A torn last line (no newline or not JSON) is cut off the file."""
    raw = trace.read_bytes()
    parts = raw.split(b"\n")
    complete, tail = parts[:-1], parts[-1]  # tail: bytes after the last newline ("" if none)
    out: list[dict[str, Any]] = []
    good_bytes = 0
    for i, part in enumerate(complete):
        try:
            out.append(json.loads(part))
        except (json.JSONDecodeError, UnicodeDecodeError):
            if i == len(complete) - 1 and not tail:
                logger.warning("search trace %s: dropping a torn last line", trace)
                break
            raise ValueError(f"search trace {trace}: line {i + 1} is not valid JSON") from None
        good_bytes += len(part) + 1
    else:
        if tail:
            logger.warning("search trace %s: dropping a torn last line", trace)
    if good_bytes != len(raw):
        with open(trace, "r+b") as f:
            f.truncate(good_bytes)
    return out
