"""Environment steps per second with the top camera rendered, side by side with gym-aloha.

    python bench/env_speed.py [--steps 200] [--out bench/results/env_speed.json]

gym-aloha's AlohaTransferCube-v0 renders its camera at 480 x 640 every step through dm_control; ours renders
one top camera, by default without shadows or multisampling. Every configuration steps the rest pose for the
same number of steps after a warm-up reset, in this one process.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions


def time_steps(env, steps: int) -> float:
    obs, _ = env.reset(seed=0)
    action = np.asarray(env.action_space.sample() * 0 + _rest_action(env), dtype=np.float32)
    env.step(action)  # warm-up: first render creates the GL context
    start = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return steps / (time.perf_counter() - start)


def _rest_action(env) -> np.ndarray:
    from causal_act.sim import constants as C

    q = C.START_ARM_POSE
    return np.concatenate([q[0:6], [C.normalize_gripper(q[6])], q[8:14], [C.normalize_gripper(q[14])]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("bench/results/env_speed.json"))
    args = ap.parse_args()

    from causal_act.sim import TransferCubeEnv

    rows = []
    configs = [
        ("causal-act default (top 480x640, fast)", dict(image_size=(480, 640))),
        ("causal-act full quality (top 480x640, shadows+MSAA)", dict(image_size=(480, 640), render_quality="full")),
        ("causal-act small (top 120x160, fast)", dict(image_size=(120, 160))),
        ("causal-act 120x160 area-downsampled from 480x640", dict(image_size=(120, 160), render_size=(480, 640))),
        ("causal-act no images (physics only)", dict(cameras=())),
    ]
    for name, kwargs in configs:
        env = TransferCubeEnv("distractors", **kwargs)
        sps = time_steps(env, args.steps)
        env.close()
        rows.append({"env": name, "steps_per_s": round(sps, 1), "ms_per_step": round(1000 / sps, 2)})
        print(f"{name:55s} {sps:8.1f} steps/s  {1000 / sps:7.2f} ms/step", flush=True)

    try:
        import gymnasium as gym
        import gym_aloha  # noqa: F401

        env = gym.make("gym_aloha/AlohaTransferCube-v0")
        steps = max(20, args.steps // 5)  # it is slow; fewer steps give the same rate
        env.reset(seed=0)
        action = env.action_space.sample() * 0
        env.step(action)
        start = time.perf_counter()
        for _ in range(steps):
            env.step(action)
        sps = steps / (time.perf_counter() - start)
        env.close()
        rows.append({"env": "gym-aloha AlohaTransferCube-v0 (default)", "steps_per_s": round(sps, 2),
                     "ms_per_step": round(1000 / sps, 1)})
        print(f"{'gym-aloha AlohaTransferCube-v0 (default)':55s} {sps:8.2f} steps/s  {1000 / sps:7.1f} ms/step")
        base = sps
        for r in rows[:-1]:
            r["speedup_vs_gym_aloha"] = round(r["steps_per_s"] / base, 1)
    except Exception as exc:  # the peer is optional; say why it is missing
        print(f"gym-aloha baseline not run: {exc}")

    write_json_atomic(args.out, {"rows": rows, "steps": args.steps, "machine": machine_info(),
                                 "versions": package_versions()})
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
