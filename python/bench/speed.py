"""Steps per second from Python, side by side in one run: one TJunctionEnv driven by the baseline,
VecTJunction at n = 1, 8 and 64 (baseline actions, auto-reset), and, when it is installed,
highway-env's intersection-v0 measured the way ../shared/peers/highway_env_bench.py does (random
actions at a 10 Hz policy). Usage: python speed.py [SECONDS] [--json FILE]"""

import json
import sys
import time

import numpy as np

import ubrl


def single(seconds):
    env = ubrl.TJunctionEnv()
    obs, info = env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        obs, r, term, trunc, info = env.step(env.baseline_action())
        n += 1
        if term or trunc:
            obs, info = env.reset()
    return n / (time.perf_counter() - t0)


def vectorised(n_envs, seconds):
    vec = ubrl.VecTJunction(n_envs)
    vec.reset(0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        vec.step(vec.baseline_actions())
        steps += n_envs
    return steps / (time.perf_counter() - t0)


def highway(seconds):
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gym.make("intersection-v0", config={"policy_frequency": 10, "simulation_frequency": 20, "duration": 30})
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(int(rng.integers(3)))
        n += 1
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0)


def main():
    args = sys.argv[1:]
    out = None
    if "--json" in args:
        i = args.index("--json")
        out = args[i + 1]
        del args[i : i + 2]
    seconds = float(args[0]) if args else 5.0
    r = {"single_env_steps_per_s": single(seconds)}
    for n in (1, 8, 64):
        r[f"vec{n}_steps_per_s"] = vectorised(n, seconds)
    r["highway_env_intersection_v0_steps_per_s"] = highway(seconds)
    for k, v in r.items():
        print(f"{k:42s} {'not installed' if v is None else f'{v:,.0f}'}")
    if out:
        with open(out, "w") as f:
            json.dump(r, f, indent=2)


if __name__ == "__main__":
    main()
