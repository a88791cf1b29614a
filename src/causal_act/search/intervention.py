"""Targeted-intervention search for the causal graph (Algorithm 1, second loop; de Haan et al. 2019).

Each iteration samples a graph g with independent bits g_i ~ Bernoulli(sigmoid(w_i / T)) (w starts at 0, so
the first graphs are uniform), runs `episodes_per_iteration` episodes of the policy under g, records the
returns, and refits w by ridge regression of the return on g (with an intercept, on every (g, return) pair so
far). The answer is g* = 1[w > 0], the mode of p(g) ~ exp<w, g>. This mirrors the authors' code (T = 10,
Ridge(alpha=1.0), one episode per iteration, 50 iterations).

Paired designs (``graphs_per_iteration = M > 1``). Each iteration then draws M graphs, and every one of them
runs the iteration's same episodes (the same seeds, so the same cube poses): the fit regresses each return on
its graph *within* its (iteration, episode) group (the group means are subtracted from returns and graphs, a
fixed effect per seed), so how hard an episode is cancels out and only what the graph changes is left. That
fit is ridge in the primal form (d small: token or grid graphs), with standard errors of w (the ridge
sandwich, sigma^2 from the residuals), and its cross-validated R^2 ("r2_loo") leaves out one seed (group) at
a time: how much of the within-seed variation of held-out seeds the graph's bits predict. With several
episodes a graph (``episodes_per_iteration = E > 1``: every graph of an iteration on the same E seeds) it also
reports "r2_loo_means", the same fit cross-validated by leaving out one iteration at a time and judged on each
held-out graph's mean return over its E seeds: what a graph does on every seed, with the graph x seed
interaction (which no function of the graph can predict for one episode) shrunk by E. With
``keep_probability`` set, proposals are iid Bernoulli(keep_probability) instead of sigmoid(w / T): a designed
experiment that keeps every bit's variance, so every bit stays identifiable (the adaptive proposals fix the
bits they learn about, and then their effects can no longer be told apart).

A support (``support``, a graph of the same shape) restricts the search to its kept bits: every proposal is
drawn as above and then ANDed with the support, so the bits outside it are always 0, their columns of the fit
are 0 and their w and standard errors are 0, and no rule keeps them. It is the second step of a coarse-to-fine
search: a coarse search's g*, refined to a finer graph space (`graph.refine_graph`), is the support of a search
that asks which parts of the kept cells the task needs.

Rules from the fit to g* (``rule``): "positive" (the paper, 1[w > 0]) or "lcb:Z" (keep bit i only if
w_i - Z * se_i > 0: the returns show, at about Z standard errors, that the task needs it; a bit whose effect
cannot be told from 0, a distractor the task never looks at, is dropped).

Nothing here knows about the simulator or the policy: `run(reward_fn)` calls `reward_fn(graph, episode)`,
with `graph` a uint8 array of `graph_shape` and `episode` the global 0-based episode index (so the caller
can pick episode seeds deterministically), and expects the episode's return. In a paired design the M graphs
of iteration k share episode indices k*E .. k*E + E - 1; `run(..., batch=True)` then passes every (graph,
episode) pair of an iteration in one call (a list), so that the caller can run them in parallel.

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
# Settings a trace records only when they differ from the defaults (so that older traces still resume).
_OPTIONAL_KEYS = {"graphs_per_iteration": 1, "keep_probability": None, "rule": "positive", "support": None}
# Largest graph a primal (d x d) fit is run for: paired designs and standard errors need it.
MAX_PRIMAL_DIM = 4096

RewardFn = Callable[[np.ndarray, int], float]
BatchRewardFn = Callable[[list[tuple[np.ndarray, int]]], list[float]]


def parse_rule(rule: str) -> float | None:
    """None for "positive" (g* = 1[w > 0]), Z for "lcb:Z" (keep bit i if w_i > Z se_i). ValueError otherwise."""
    if rule == "positive":
        return None
    if isinstance(rule, str) and rule.startswith("lcb:"):
        try:
            z = float(rule[4:])
        except ValueError:
            z = float("nan")
        if math.isfinite(z) and z >= 0:
            return z
    raise ValueError(f"rule must be 'positive' or 'lcb:Z' with a number Z >= 0 (e.g. 'lcb:2'); got {rule!r}")


class TargetedInterventionSearch:
    """Linear energy-based search over binary graphs of a fixed shape.

    Args:
        graph_shape: shape of one compact graph (e.g. `CausalACTConfig.graph_shape()`).
        temperature: T in g_i ~ Bernoulli(sigmoid(w_i / T)); larger = more exploration. 10 in the authors' code.
        alpha: ridge penalty on w (the intercept is not penalised). 1.0 in the authors' code.
        episodes_per_iteration: episodes run per sampled graph; each episode is one (g, return) pair of the fit.
        seed: seeds the proposals (see the module docstring).
        graphs_per_iteration: M graphs per iteration, all on the iteration's same episodes (a paired design,
            fitted within seeds; see the module docstring). 1 = the authors' search.
        keep_probability: None (adaptive proposals, sigmoid(w / T)) or p: every proposal iid Bernoulli(p).
        rule: "positive" (g* = 1[w > 0], the paper) or "lcb:Z" (keep a bit only if w > Z standard errors).
        support: None, or a binary graph of `graph_shape`: proposals keep only its bits (module docstring).
    """

    def __init__(
        self,
        graph_shape: Sequence[int],
        temperature: float = 10.0,
        alpha: float = 1.0,
        episodes_per_iteration: int = 1,
        seed: int = 0,
        graphs_per_iteration: int = 1,
        keep_probability: float | None = None,
        rule: str = "positive",
        support: Any = None,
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
        if not isinstance(graphs_per_iteration, int) or isinstance(graphs_per_iteration, bool) \
                or graphs_per_iteration < 1:
            raise ValueError(f"graphs_per_iteration must be an int >= 1; got {graphs_per_iteration!r}")
        if keep_probability is not None and (not _finite(keep_probability) or not 0 < keep_probability < 1):
            raise ValueError(f"keep_probability must be None or a number in (0, 1); got {keep_probability!r}")
        self.rule_z = parse_rule(rule)
        if support is not None:
            support = np.asarray(support)
            if support.shape != shape:
                raise ValueError(f"support has shape {support.shape}; this search's graphs have shape {shape}")
            check_binary(support, "support")
            if not support.any():
                raise ValueError("support keeps no bit: a search within it has nothing to ask")
        self.support = None if support is None else support.astype(np.uint8)
        self.graph_shape = shape
        self.dim = int(np.prod(shape))
        if (graphs_per_iteration > 1 or self.rule_z is not None) and self.dim > MAX_PRIMAL_DIM:
            raise ValueError(
                f"a paired design or an 'lcb' rule needs standard errors from a primal fit, which is limited to "
                f"graphs of at most {MAX_PRIMAL_DIM} bits; this graph has {self.dim} (search a token or grid space)"
            )
        self.graphs_per_iteration = graphs_per_iteration
        self.keep_probability = None if keep_probability is None else float(keep_probability)
        self.rule = rule
        self.w_se: np.ndarray | None = None  # (d,) standard errors of w (primal fits only)
        self.temperature = float(temperature)
        self.alpha = float(alpha)
        self.episodes_per_iteration = episodes_per_iteration
        self.seed = seed

        self.w = np.zeros(self.dim)  # (d,) energy weights
        self.intercept = 0.0
        self.r2_loo: float | None = None
        self.r2_loo_means: float | None = None  # paired designs with E > 1: on E-seed graph means
        self._graphs: list[np.ndarray] = []  # per iteration, (d,) uint8 (M = 1) or (M, d) uint8
        self._returns: list[list[float]] = []  # per iteration, one return per episode (M = 1) or per (graph, ep.)
        # The fit's design matrix, one row per episode, grown by doubling, and its Gram matrix X X^T kept
        # up to date row by row, so that a refit costs O(n d) instead of O(n^2 d).
        self._x = np.zeros((0, self.dim))  # (capacity, d)
        self._gram = np.zeros((0, 0))  # (n, n)
        self._y: list[float] = []
        self._groups: list[int] = []  # per row: its (iteration, episode) group, for paired designs

    # ------------------------------------------------------------------------------------------------------
    # State.
    # ------------------------------------------------------------------------------------------------------
    @property
    def iteration(self) -> int:
        """Number of iterations recorded so far (= the index of the next proposal)."""
        return len(self._graphs)

    def settings(self) -> dict[str, Any]:
        out = {"graph_shape": list(self.graph_shape), "temperature": self.temperature, "alpha": self.alpha,
               "episodes_per_iteration": self.episodes_per_iteration, "seed": self.seed}
        mine = {"graphs_per_iteration": self.graphs_per_iteration, "keep_probability": self.keep_probability,
                "rule": self.rule, "support": None if self.support is None else pack_graph(self.support)}
        return out | {k: v for k, v in mine.items() if v != _OPTIONAL_KEYS[k]}

    def probabilities(self) -> np.ndarray:
        """P(g_i = 1) of the next proposal, shaped like a graph: sigmoid(w_i / T), or keep_probability (0 outside
        the support)."""
        if self.keep_probability is not None:
            p = np.full(self.graph_shape, self.keep_probability)
        else:
            p = _sigmoid(self.w / self.temperature).reshape(self.graph_shape)
        return p if self.support is None else p * self.support

    def propose(self, j: int = 0) -> np.ndarray:
        """Graph j of the next iteration (uint8, `graph_shape`); the same graph until `record` is called."""
        if not 0 <= j < self.graphs_per_iteration:
            raise ValueError(f"propose: j must be in [0, {self.graphs_per_iteration}); got {j!r}")
        key = [self.seed, self.iteration] if self.graphs_per_iteration == 1 else [self.seed, self.iteration, j]
        rng = np.random.default_rng(np.random.SeedSequence(key))
        u = rng.random(self.dim)  # (d,)
        return (u < self.probabilities().ravel()).astype(np.uint8).reshape(self.graph_shape)

    def propose_all(self) -> list[np.ndarray]:
        """The `graphs_per_iteration` graphs of the next iteration."""
        return [self.propose(j) for j in range(self.graphs_per_iteration)]

    def record(self, graph: Any, returns: float | Sequence[float]) -> None:
        """Add one iteration: the graph tried and its return(s) (one per episode), then refit w."""
        g = np.asarray(graph)
        if g.shape != self.graph_shape:
            raise ValueError(f"record: graph has shape {g.shape}; this search's graphs have shape {self.graph_shape}")
        check_binary(g, "record: graph")
        rs = [float(returns)] if np.isscalar(returns) else [float(r) for r in returns]
        if not rs or not all(math.isfinite(r) for r in rs):
            raise ValueError(f"record: returns must be one or more finite numbers; got {returns!r}")
        if self.graphs_per_iteration != 1:
            raise ValueError("record takes one graph; a paired search records an iteration with record_paired")
        self._graphs.append(g.astype(np.uint8).ravel())
        self._returns.append(rs)
        for r in rs:  # one row per episode: several episodes of one graph give repeated rows
            self._add_row(self._graphs[-1], r)
        self._fit()

    def record_paired(self, graphs: Sequence[Any], returns: Sequence[Sequence[float]]) -> None:
        """Add one iteration of a paired design: its M graphs and returns[j][e], graph j's return on the
        iteration's episode e (the same E episodes for every graph), then refit w within the episodes."""
        m, e = self.graphs_per_iteration, self.episodes_per_iteration
        gs = [np.asarray(g) for g in graphs]
        if len(gs) != m or any(g.shape != self.graph_shape for g in gs):
            raise ValueError(f"record_paired: expected {m} graphs of shape {self.graph_shape}")
        for g in gs:
            check_binary(g, "record_paired: graph")
        rs = [[float(r) for r in row] for row in returns]
        if len(rs) != m or any(len(row) != e for row in rs) or not all(math.isfinite(r) for row in rs for r in row):
            raise ValueError(f"record_paired: returns must be {m} rows of {e} finite numbers; got {returns!r}")
        k = self.iteration
        stacked = np.stack([g.astype(np.uint8).ravel() for g in gs])  # (M, d)
        self._graphs.append(stacked)
        self._returns.append([r for row in rs for r in row])
        for j in range(m):
            for ep in range(e):
                self._add_row(stacked[j], rs[j][ep])
                self._groups.append(k * e + ep)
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
        if self.graphs_per_iteration > 1:
            self._fit_within_groups()
            return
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
        if self.rule_z is not None:  # w is exactly 0 outside the support (its columns are 0); so is its s.e.
            cols = self._fitted_columns()
            se = _ridge_se((x - x_mean)[:, cols], y - y_mean, self.alpha, self.w[cols], n_absorbed=1)
            self.w_se = None if se is None else np.zeros(self.dim)
            if se is not None:
                self.w_se[cols] = se

    def _fit_within_groups(self) -> None:
        """Ridge of return on graph with a fixed effect per (iteration, episode) group, in the primal form."""
        y = np.asarray(self._y)  # (n,)
        n = y.shape[0]
        x = self._x[:n]  # (n, d)
        groups = np.asarray(self._groups)  # (n,)
        _, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)

        def centred(v: np.ndarray) -> np.ndarray:  # v minus its group's mean, row by row
            sums = np.zeros((counts.size, *v.shape[1:]))
            np.add.at(sums, inverse, v)
            return v - (sums / counts.reshape(-1, *([1] * (v.ndim - 1))))[inverse]
        cols = self._fitted_columns()
        xc, yc = centred(x[:, cols]), centred(y)  # (n, d_s), (n,): d_s = the support's bits (all d without one)
        a = xc.T @ xc + self.alpha * np.eye(xc.shape[1])  # (d_s, d_s)
        w = np.linalg.solve(a, xc.T @ yc)  # (d_s,)
        se = _ridge_se(xc, yc, self.alpha, w, n_absorbed=counts.size)
        self.w = np.zeros(self.dim)
        self.w[cols] = w  # (d,): 0 outside the support
        self.w_se = None if se is None else np.zeros(self.dim)
        if se is not None:
            self.w_se[cols] = se
        self.intercept = float(y.mean() - x.mean(axis=0) @ self.w)
        self.r2_loo = _leave_one_group_out_r2(xc, yc, inverse, counts.size, self.alpha)
        if self.episodes_per_iteration > 1:
            self.r2_loo_means = _leave_one_block_out_r2_of_means(xc.reshape(*self._blocks(), -1),
                                                                 yc.reshape(self._blocks()), self.alpha)

    def _blocks(self) -> tuple[int, int, int]:
        """(iterations, M, E): the layout of a paired design's rows, which record_paired adds in that order."""
        return self.iteration, self.graphs_per_iteration, self.episodes_per_iteration

    def _fitted_columns(self) -> np.ndarray:
        """Indices of the bits the fit estimates: the support's (bits outside it are always 0), or every bit."""
        return np.arange(self.dim) if self.support is None else np.flatnonzero(self.support.ravel())

    # ------------------------------------------------------------------------------------------------------
    # Results.
    # ------------------------------------------------------------------------------------------------------
    def best_graph(self) -> np.ndarray:
        """g* (uint8, `graph_shape`) by the search's rule: 1[w > 0] (the most probable graph under
        p(g) ~ exp<w, g>) or, for "lcb:Z", 1[w > Z se]."""
        if self.rule_z is None or self.w_se is None:
            return (self.w > 0).astype(np.uint8).reshape(self.graph_shape)
        return (self.w > self.rule_z * self.w_se).astype(np.uint8).reshape(self.graph_shape)

    def fitted(self) -> tuple[np.ndarray, np.ndarray]:
        """(predicted, observed) return of every episode under the current fit; in a paired design both are
        within their seed's group (its mean subtracted), which is what the fit explains."""
        n = len(self._y)
        x, y = self._x[:n], np.asarray(self._y)
        if self.graphs_per_iteration == 1:
            return x @ self.w + self.intercept, y
        _, inverse = np.unique(np.asarray(self._groups), return_inverse=True)
        pred = x @ self.w

        def centred(v: np.ndarray) -> np.ndarray:
            return v - (np.bincount(inverse, v) / np.bincount(inverse))[inverse]
        return centred(pred), centred(y)

    def fitted_means(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(predicted, observed) mean of each graph over its E seeds, within its iteration, as `fitted`; None
        unless the design is paired with E > 1."""
        if self.graphs_per_iteration == 1 or self.episodes_per_iteration == 1:
            return None
        return tuple(v.reshape(self._blocks()).mean(axis=2).ravel() for v in self.fitted())  # 2 x (K M,)

    def effects(self) -> dict[str, Any]:
        """w, its standard errors (None unless a primal fit ran) and t = w / se, each as a graph-shaped list."""
        se = self.w_se
        t = None if se is None else np.divide(self.w, se, out=np.zeros_like(self.w), where=se > 0)

        def shaped(v: np.ndarray | None) -> list | None:
            return None if v is None else np.asarray(v).reshape(self.graph_shape).round(6).tolist()

        return {"w": shaped(self.w), "se": shaped(se), "t": shaped(t)}

    def iteration_returns(self) -> list[float]:
        """Mean return of each recorded iteration (over its graphs and episodes)."""
        return [float(np.mean(r)) for r in self._returns]

    def graphs(self) -> np.ndarray:
        """(graphs tried, *graph_shape) uint8: every graph tried so far, in order."""
        return np.concatenate([g.reshape(-1, self.dim) for g in self._graphs]).reshape(-1, *self.graph_shape) \
            if self._graphs else np.zeros((0, *self.graph_shape), dtype=np.uint8)

    def best_sampled(self) -> tuple[float, np.ndarray, int] | None:
        """(mean return, graph, iteration) of the best graph tried so far (the first on ties), or None."""
        if not self._graphs:
            return None
        m, e = self.graphs_per_iteration, self.episodes_per_iteration
        per_graph = [(float(np.mean(r[j * e:(j + 1) * e])), g.reshape(m, -1)[j], k)
                     for k, (g, r) in enumerate(zip(self._graphs, self._returns)) for j in range(m)]
        i = int(np.argmax([p[0] for p in per_graph]))
        ret, g, k = per_graph[i]
        return ret, g.reshape(self.graph_shape).copy(), k

    def diagnostics(self) -> dict[str, Any]:
        """Summary numbers of the search so far (JSON-serialisable)."""
        rets = self.iteration_returns()
        best = self.best_sampled()
        return {
            "iterations": self.iteration,
            "episodes": int(sum(len(r) for r in self._returns)),
            "mean_return": float(np.mean(rets)) if rets else None,
            "r2_loo": self.r2_loo,
            "r2_loo_means": self.r2_loo_means,
            "best_graph_kept_fraction": float(self.best_graph().mean()),
            "best_sampled_return": best[0] if best else None,
            "best_sampled_iteration": best[2] if best else None,
            "best_sampled_kept_fraction": float(best[1].mean()) if best else None,
            "intercept": self.intercept,
        }

    # ------------------------------------------------------------------------------------------------------
    # The loop.
    # ------------------------------------------------------------------------------------------------------
    def run(self, reward_fn: RewardFn | BatchRewardFn, iterations: int = 50,
            trace_path: str | Path | None = None, batch: bool = False) -> dict[str, Any]:
        """Run until `iterations` iterations are recorded; returns `diagnostics()`.

        trace_path: JSONL trace (see the module docstring). If it exists the search resumes from it; this
        object must then be fresh (nothing recorded yet).
        batch: reward_fn takes the list of an iteration's (graph, episode) pairs and returns their returns."""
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

        m, e_n = self.graphs_per_iteration, self.episodes_per_iteration
        while self.iteration < iterations:
            k = self.iteration
            graphs = self.propose_all()
            pairs = [(g.copy(), k * e_n + e) for g in graphs for e in range(e_n)]
            flat = list(reward_fn(pairs)) if batch else [reward_fn(g, e) for g, e in pairs]
            if len(flat) != len(pairs):
                raise ValueError(f"reward_fn returned {len(flat)} returns for {len(pairs)} episodes at iteration {k}")
            flat = [float(r) for r in flat]
            if not all(math.isfinite(r) for r in flat):
                raise ValueError(f"reward_fn returned a non-finite return at iteration {k}: {flat}")
            returns = [flat[j * e_n:(j + 1) * e_n] for j in range(m)]  # (M, E)
            if m == 1:
                self.record(graphs[0], returns[0])
                line = self._trace_line(k, graphs[0], returns[0])
            else:
                self.record_paired(graphs, returns)
                line = self._trace_line_paired(k, graphs, returns)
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

    def _trace_line_paired(self, k: int, graphs: list[np.ndarray], returns: list[list[float]]) -> dict[str, Any]:
        rets = self.iteration_returns()
        return {
            "type": "iteration",
            "iteration": k,
            "returns": returns,
            "return": rets[-1],
            "running_mean": float(np.mean(rets)),
            "kept_fraction": float(np.mean([g.mean() for g in graphs])),
            "best_graph_kept_fraction": float(self.best_graph().mean()),
            "r2_loo": self.r2_loo,
            "graphs": [pack_graph(g) for g in graphs],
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
        for key in (*_HEADER_KEYS, *_OPTIONAL_KEYS):
            if header.get(key, _OPTIONAL_KEYS.get(key)) != mine.get(key, _OPTIONAL_KEYS.get(key)):
                raise ValueError(
                    f"search trace {trace} was written with {key}={header.get(key)!r}, but this search has "
                    f"{key}={mine.get(key, _OPTIONAL_KEYS.get(key))!r}"
                )
        for line in lines[1:]:
            k = self.iteration
            if line.get("type") != "iteration" or line.get("iteration") != k:
                raise ValueError(f"search trace {trace}: expected iteration {k}, got {line.get('iteration')!r}")
            packed = line["graphs"] if self.graphs_per_iteration > 1 else [line["graph"]]
            graphs = [unpack_graph(text, self.graph_shape) for text in packed]
            if len(graphs) != self.graphs_per_iteration or not all(
                    np.array_equal(g, p) for g, p in zip(graphs, self.propose_all())):
                raise ValueError(
                    f"search trace {trace}: the graph(s) recorded at iteration {k} are not the ones this search "
                    "proposes (a different seed, code version or edited trace)"
                )
            if self.graphs_per_iteration > 1:
                self.record_paired(graphs, line["returns"])
            else:
                self.record(graphs[0], line["returns"])
        return self.iteration


# ----------------------------------------------------------------------------------------------------------
# Helpers.
# ----------------------------------------------------------------------------------------------------------
def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free


def _ridge_se(xc: np.ndarray, yc: np.ndarray, alpha: float, w: np.ndarray, n_absorbed: int) -> np.ndarray | None:
    """(d,) standard errors of ridge coefficients w fitted on the centred design xc (n, d) and returns yc (n,):
    the sandwich A^-1 X^T X A^-1 sigma^2 with A = X^T X + alpha I, sigma^2 = RSS / (n - n_absorbed - d)
    (n_absorbed: means subtracted, 1 for an intercept, one per group for fixed effects). None when d > the
    primal limit or there are too few rows for sigma^2."""
    n, d = xc.shape
    dof = n - n_absorbed - d
    if d > MAX_PRIMAL_DIM or dof < 1:
        return None
    sigma2 = float(((yc - xc @ w) ** 2).sum()) / dof
    xtx = xc.T @ xc  # (d, d)
    a_inv = np.linalg.inv(xtx + alpha * np.eye(d))  # (d, d)
    cov = sigma2 * a_inv @ xtx @ a_inv  # (d, d)
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))


def _leave_one_group_out_r2(xc: np.ndarray, yc: np.ndarray, group: np.ndarray, n_groups: int,
                            alpha: float) -> float | None:
    """R^2 of a within-group ridge fit, cross-validated by leaving out one group (one seed) at a time: each
    group's deviations from its own mean are predicted by the w fitted on all the other groups. (Leaving out
    one row would not do: its group's mean, which every other row of the group was centred with, holds it.)
    None with fewer than 3 groups or no within-group variance."""
    sst = float((yc ** 2).sum())
    if n_groups < 3 or sst <= 0.0:
        return None
    d = xc.shape[1]
    xtx, xty = xc.T @ xc, xc.T @ yc  # (d, d), (d,)
    order = np.argsort(group, kind="stable")
    bounds = np.searchsorted(group[order], np.arange(n_groups + 1))
    press = 0.0
    for g in range(n_groups):
        rows = order[bounds[g]:bounds[g + 1]]
        xg, yg = xc[rows], yc[rows]  # (n_g, d), (n_g,)
        w = np.linalg.solve(xtx - xg.T @ xg + alpha * np.eye(d), xty - xg.T @ yg)  # fitted without group g
        press += float(((yg - xg @ w) ** 2).sum())
    return 1.0 - press / sst


def _leave_one_block_out_r2_of_means(xc: np.ndarray, yc: np.ndarray, alpha: float) -> float | None:
    """R^2 of the within-seed ridge fit on graph means, cross-validated by leaving out one iteration (block).

    xc (K, M, E, d) and yc (K, M, E): a paired design's rows, centred within their (iteration, episode) group, so
    graph j's E rows of block k have the same xc (its graph minus the block's mean graph) and yc's mean over them
    is graph j's mean return over the block's seeds, minus the block's mean. Each block's M graph means are
    predicted by the w fitted on the other blocks' episodes. None with fewer than 3 blocks or no variance."""
    k, m, e, d = xc.shape
    means = yc.mean(axis=2)  # (K, M): each graph's mean over its E seeds, within its block
    sst = float((means ** 2).sum())
    if k < 3 or sst <= 0.0:
        return None
    rows_x, rows_y = xc.reshape(k, m * e, d), yc.reshape(k, m * e)  # (K, M E, d), (K, M E)
    flat_x, flat_y = rows_x.reshape(-1, d), rows_y.ravel()  # (K M E, d), (K M E,)
    xtx, xty = flat_x.T @ flat_x, flat_x.T @ flat_y  # (d, d), (d,)
    press = 0.0
    for b in range(k):
        xb, yb = rows_x[b], rows_y[b]  # (M E, d), (M E,)
        w = np.linalg.solve(xtx - xb.T @ xb + alpha * np.eye(d), xty - xb.T @ yb)  # fitted without block b
        press += float(((means[b] - xc[b, :, 0] @ w) ** 2).sum())
    return 1.0 - press / sst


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
