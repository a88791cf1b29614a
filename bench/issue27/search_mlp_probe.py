"""Exploration, not a choice: would a non-linear surrogate explain a paired search's returns (R^2 >= 0.3)?

    python bench/issue27/search_mlp_probe.py results/issue27_dev/s23/search_s0 --ckpt RUN --out OUT.json

Same data and features as search_surrogates.py (the graph g, and g * m_s with m_s where seed s's first frame
differs from the median first frame), fitted within seeds (each seed's mean prediction and return subtracted),
10-fold cross-validated with whole seeds out (folds fixed by a seeded permutation): the within-seed ridge (the
search's fit) against a one-hidden-layer MLP, one setting fixed before the run (64 tanh units, AdamW lr 1e-2,
weight decay 1e-2, 400 full-batch steps, inputs as given). Neither is tuned on these folds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from causal_act.utils.io import write_json_atomic

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from search_ceiling import centred, grouped_cv, ridge  # noqa: E402
from search_surrogates import search_data  # noqa: E402

FOLDS = 10


def group_centred_torch(v: torch.Tensor, inverse: torch.Tensor, n_groups: int) -> torch.Tensor:
    sums = torch.zeros(n_groups, dtype=v.dtype).index_add_(0, inverse, v)
    counts = torch.zeros(n_groups, dtype=v.dtype).index_add_(0, inverse, torch.ones_like(v))
    return v - (sums / counts)[inverse]


def mlp_fit_predict(x_train, y_train, g_train, x_test, g_test, seed: int = 0) -> np.ndarray:
    torch.manual_seed(seed)
    xt, yt = torch.tensor(x_train, dtype=torch.float32), torch.tensor(y_train, dtype=torch.float32)
    _, inv = np.unique(g_train, return_inverse=True)
    inv_t, n_g = torch.tensor(inv), int(inv.max()) + 1
    scale = float(yt.std())
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2, weight_decay=1e-2)
    yc = group_centred_torch(yt, inv_t, n_g) / scale
    for _ in range(400):
        pred = group_centred_torch(net(xt).squeeze(-1), inv_t, n_g)
        loss = ((pred - yc) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = net(torch.tensor(x_test, dtype=torch.float32)).squeeze(-1).numpy() * scale
    return centred(out, g_test)


def cv_r2(x: np.ndarray, y: np.ndarray, group: np.ndarray, model: str) -> float:
    def fit_predict(train: np.ndarray, test: np.ndarray) -> np.ndarray:
        if model == "ridge":
            w = ridge(centred(x[train], group[train]), centred(y[train], group[train]))
            return centred(x[test], group[test]) @ w
        return mlp_fit_predict(x[train], y[train], group[train], x[test], group[test])
    return grouped_cv(y, group, fit_predict, FOLDS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("search_dir", type=Path)
    ap.add_argument("--ckpt", type=Path, required=True, help="the searched run (its pipeline renders the frames)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    x, outcomes, iteration, motion = search_data(args.search_dir, args.ckpt)
    y = outcomes["return"]
    features = {"g": x, "g, g*m": np.hstack([x, x * motion])}
    result = {"search_dir": str(args.search_dir), "folds": FOLDS, "cv10_r2": {}}
    for name, f in features.items():
        result["cv10_r2"][name] = {m: round(cv_r2(f, y, iteration, m), 4) for m in ("ridge", "mlp")}
        print(name, result["cv10_r2"][name], flush=True)
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
