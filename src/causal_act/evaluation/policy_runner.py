"""Run a chunking policy in the simulator's control loop, one action per step.

A policy predicts a chunk of S future actions per query. `PolicyRunner` turns that into one action per
control step, in one of ACT's two inference modes:

- chunk playback (ACT's default): query every `query_every` steps (default S) and play the newest chunk;
- temporal ensembling: query every step (or every `query_every` steps) and average all the chunks' predictions
  for the current step, with weights exp(-k i), i = 0 the oldest prediction, k = 0.01 (ACT).

The runner knows which inputs the policy reads (image, cube pose, or only qpos), so the caller passes the
image as a function that renders it: an image is rendered only when the policy is queried and reads images.
That is the main speed-up of evaluation on a CPU: with a chunk of 100, 4 renders per episode instead of 400.

An optional graph (Causal-ACT's binary mask over the image features) is passed to every query as
`feature_mask`. The policy checks and expands it once, when the runner is built (`policy.graph_mask`): a
compact graph of a Causal-ACT policy's granularity, or an already expanded mask broadcastable to (1, D, H', W').
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np
import torch

from causal_act.policies.keys import OBS_CUBE_POSE, OBS_IMAGE, OBS_QPOS

ENSEMBLE_K = 0.01  # ACT's temporal-ensembling decay


class PolicyRunner:
    """Turns a chunk-predicting policy into a per-step controller.

    Args:
        model: a policy with `.config.chunk_size`, `.config.input_mode`,
            `predict_chunk(batch, feature_mask=None) -> (B, S, A)` un-normalized actions and, to take a graph,
            `graph_mask(graph) -> feature_mask`. The runner does not
            change the model's train/eval mode: call `model.eval()` first (load_checkpoint does).
        query_every: steps between queries, 1..S. Default: S for chunk playback, 1 with temporal ensembling.
        temporal_ensemble: average the overlapping chunks' predictions for each step (ACT's weights).
        graph: optional graph for every query (numpy or torch; see `ACTPolicy.graph_mask`).
        ensemble_k: decay of the ensembling weights exp(-k i).
    """

    def __init__(self, model, query_every: int | None = None, temporal_ensemble: bool = False, graph=None,
                 ensemble_k: float = ENSEMBLE_K):
        self.model = model
        self.chunk_size = int(model.config.chunk_size)
        self.temporal_ensemble = bool(temporal_ensemble)
        if query_every is None:
            query_every = 1 if self.temporal_ensemble else self.chunk_size
        if not 1 <= int(query_every) <= self.chunk_size:
            raise ValueError(f"query_every must be in 1..{self.chunk_size} (the chunk size); got {query_every}")
        self.query_every = int(query_every)
        self.ensemble_k = float(ensemble_k)
        self.input_mode = model.config.input_mode
        self.needs_image = self.input_mode == "image"
        self.needs_cube_pose = self.input_mode == "oracle"
        self.graph = None if graph is None else model.graph_mask(graph)  # checked and expanded by the policy
        first = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
        self.device = first.device if first is not None else torch.device("cpu")  # where the batch goes
        self.reset()

    def reset(self) -> None:
        """Forget the chunks of the previous episode."""
        # (query step, chunk (S, A)) pairs, oldest first; only the chunks that still cover a future step.
        self._chunks: deque[tuple[int, np.ndarray]] = deque()
        self._last_query: int | None = None
        self._last_t = -1
        self.num_queries = 0

    def _query(self, qpos, image_fn, cube_pose) -> np.ndarray:
        batch = {OBS_QPOS: torch.as_tensor(np.asarray(qpos, dtype=np.float32))[None].to(self.device)}  # (1, 14)
        if self.needs_image:
            if image_fn is None:
                raise ValueError("this policy reads images: pass image_fn")
            image = np.ascontiguousarray(image_fn())  # (H, W, 3) uint8
            batch[OBS_IMAGE] = torch.from_numpy(image).permute(2, 0, 1)[None].to(self.device)  # (1, 3, H, W)
        if self.needs_cube_pose:
            if cube_pose is None:
                raise ValueError("this policy (input_mode='oracle') reads the cube pose: pass cube_pose")
            batch[OBS_CUBE_POSE] = torch.as_tensor(np.asarray(cube_pose, dtype=np.float32))[None].to(self.device)
        with torch.inference_mode():
            chunk = self.model.predict_chunk(batch, feature_mask=self.graph)  # (1, S, A)
        self.num_queries += 1
        return chunk[0].float().cpu().numpy()  # (S, A)

    def select_action(self, t: int, qpos, image_fn: Callable[[], np.ndarray] | None = None,
                      cube_pose=None) -> np.ndarray:
        """The action for control step t (t = 0, 1, 2, ... within an episode; call `reset` between episodes).

        qpos: (14,) raw joint positions; image_fn: renders the current (H, W, 3) uint8 image (called only when
        the policy is queried and reads images); cube_pose: (7,) true cube pose (only the oracle reads it).
        """
        if t <= self._last_t:
            raise ValueError(f"select_action: steps must increase within an episode (got t={t} after "
                             f"{self._last_t}); call reset() to start a new episode")
        self._last_t = t
        if self._last_query is None or t - self._last_query >= self.query_every:
            self._chunks.append((t, self._query(qpos, image_fn, cube_pose)))
            self._last_query = t
        # Drop chunks that end before step t.
        while self._chunks and t - self._chunks[0][0] >= self.chunk_size:
            self._chunks.popleft()

        if not self.temporal_ensemble:
            start, chunk = self._chunks[-1]
            return chunk[t - start].astype(np.float64)
        # Every remaining chunk predicts step t; oldest first, so i = 0 gets the largest weight (ACT).
        preds = np.stack([chunk[t - start] for start, chunk in self._chunks])  # (n, A)
        weights = np.exp(-self.ensemble_k * np.arange(len(preds)))
        return (weights[:, None] * preds).sum(axis=0) / weights.sum()
