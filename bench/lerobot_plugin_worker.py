"""The LeRobot side of bench/lerobot_plugin.py, run by the venv that has lerobot==0.4.4 and the plugin.

    python bench/lerobot_plugin_worker.py actions --folder PRETRAINED_MODEL --rec RECORDING [--ckpt OURS --graph G]

Loads the LeRobot policy folder with LeRobot (`PreTrainedConfig.from_pretrained`, the factory's class,
`from_pretrained(strict=True)`, the saved processors) and compares its actions, one chunk through
`select_action` as lerobot-eval plays it, on every 20th frame of the recording, with causal-act's: the same
folder read by `causal_act.interop.lerobot_policy.load_lerobot_policy` under the plugin's inference graph, and,
given `--ckpt`, the original checkpoint under `--graph`. Prints one line "LEROBOT_WORKER {json}".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def actions(args) -> dict:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from causal_act.data.hdf5 import episode_files, read_episode
    from causal_act.evaluation.graphs import resolve_graphs
    from causal_act.interop.lerobot_policy import inference_graph, load_lerobot_policy, settings_of
    from causal_act.policies.keys import OBS_IMAGE, OBS_QPOS
    from causal_act.policies.loaded import load_policy

    register_third_party_plugins()
    torch.set_num_threads(1)
    cfg = PreTrainedConfig.from_pretrained(args.folder)
    policy = get_policy_class(cfg.type).from_pretrained(args.folder, config=cfg, strict=True)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(args.folder))
    ours, config, _ = load_lerobot_policy(args.folder)
    graph = inference_graph(settings_of(cfg), config)
    mask = None if graph is None else ours.graph_mask(graph)
    original = None
    if args.ckpt:
        loaded = load_policy(args.ckpt)
        omask = None if args.graph is None else loaded.model.graph_mask(resolve_graphs(args.graph, loaded)[0][1])
        original = (loaded.model, omask)
    diffs, diffs_original, n = [], [], 0
    for path in episode_files(args.rec):
        ep = read_episode(path)
        for t in range(0, ep.num_steps, 20):
            state = torch.from_numpy(ep.qpos[t].astype(np.float32))
            image = torch.from_numpy(np.ascontiguousarray(ep.images["top"][t].transpose(2, 0, 1)))
            obs = pre({"observation.state": state, "observation.images.top": image.float() / 255})
            policy.reset()
            lerobot_chunk = torch.stack([post(policy.select_action(obs))[0] for _ in range(cfg.action_steps)])
            batch = {OBS_QPOS: state[None], OBS_IMAGE: image[None]}
            with torch.inference_mode():
                mine = ours.predict_chunk(batch, feature_mask=mask)[0, : cfg.action_steps]
                diffs.append(float((lerobot_chunk - mine).abs().max()))
                if original is not None:
                    theirs = original[0].predict_chunk(batch, feature_mask=original[1])[0, : cfg.action_steps]
                    diffs_original.append(float((lerobot_chunk - theirs).abs().max()))
            n += 1
    out = {"frames": n, "actions_per_frame": cfg.action_steps, "strict_load": True,
           "max_abs_diff_lerobot_vs_causal_act_reading_the_folder": max(diffs)}
    if original is not None:
        out["max_abs_diff_lerobot_vs_original_checkpoint"] = max(diffs_original)
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("actions")
    p.add_argument("--folder", type=Path, required=True)
    p.add_argument("--rec", type=Path, required=True)
    p.add_argument("--ckpt", type=Path, default=None)
    p.add_argument("--graph", default=None)
    args = parser.parse_args()
    print("LEROBOT_WORKER " + json.dumps(actions(args)))


if __name__ == "__main__":
    main()
