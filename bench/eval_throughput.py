"""Stage three throughput: policy time per control step (paper preset network, random weights, random
ViT-B/16 image encoder) against simulator time per step, and episodes per hour with 1 and 2 environments.

    python bench/eval_throughput.py [--envs 1 2] [--max-steps 6] [--episodes-per-env 1] [--cycles 1] [--device auto]

Policy time per control step = encoding both camera frames (every step) + one chunk (20 Euler steps) per
EXECUTED_ACTIONS steps, measured through the evaluator's `Agent`, batched over the environments. Episodes per
hour are measured on short episodes (reset included) with the real loop (`run_episodes` over worker
processes), and projected for full-length episodes of the suite from the per-step and per-reset times. Prints a
table and, last, one line `RESULT {json}`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import numpy as np  # noqa: E402
import torch  # noqa: E402

from evaluation.agent import Agent  # noqa: E402
from evaluation.results import plan_episodes  # noqa: E402
from evaluation.runner import run_episodes  # noqa: E402
from evaluation.workers import EnvPool, SimulatorEnv  # noqa: E402
from model.config import WorldDiTConfig  # noqa: E402
from model.policy import WorldDiTPolicy  # noqa: E402
from common.devices import resolve_device  # noqa: E402
from pipeline.encoders import IMAGE_ENCODER_DEFAULT, load_image_encoder, load_text_encoder  # noqa
from pipeline.tiny_encoders import save_tiny_encoders  # noqa: E402
from simulator import list_tasks  # noqa: E402
from simulator.protocol import EXECUTED_ACTIONS, MAX_POLICY_STEPS  # noqa: E402

SUITE = "libero_spatial"


def build_agent(device: torch.device, text_dir: Path) -> Agent:
    image = load_image_encoder(IMAGE_ENCODER_DEFAULT, random=True, device=device)
    text = load_text_encoder(str(text_dir), device=device)  # tiny: the text tower runs once per episode
    stats = {k: {"mean": [0.0] * d, "std": [1.0] * d} for k, d in
             (("action", 7), ("state_ee", 6), ("state_gripper", 2))}
    torch.manual_seed(0)
    policy = WorldDiTPolicy(WorldDiTConfig.paper(token_dim=image.token_dim, text_dim=text.dim), stats)
    return Agent(policy.to(device).eval(), image, text, device)


def policy_seconds(agent: Agent, batch: int, cycles: int) -> tuple[float, float]:
    """(encode seconds per step, chunk seconds) for `batch` environments, means over `cycles` replanning
    cycles of EXECUTED_ACTIONS steps after one warm-up cycle."""
    rng = np.random.default_rng(0)

    def obs():
        frame = lambda: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)  # noqa: E731
        return {"primary": frame(), "wrist": frame(), "ee": rng.normal(size=6), "gripper": rng.normal(size=2)}

    for slot in range(batch):
        agent.start(slot, "pick up the black bowl")
    encode, chunk = [], []
    for step in range(EXECUTED_ACTIONS * (1 + cycles)):
        observations = {slot: obs() for slot in range(batch)}
        start = time.perf_counter()
        agent.observe(observations)
        encoded = time.perf_counter()
        agent.act(list(observations))
        if step >= EXECUTED_ACTIONS:
            encode.append(encoded - start)
            if step % EXECUTED_ACTIONS == 0:  # the steps that predict a chunk
                chunk.append(time.perf_counter() - encoded)
    return statistics.fmean(encode), statistics.fmean(chunk)


def env_seconds(steps: int) -> tuple[float, float]:
    """(reset seconds incl. construction, seconds per step) of one environment in this process."""
    start = time.perf_counter()
    env = SimulatorEnv(SUITE, 0)
    env.reset(0)
    reset = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(steps):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    step = (time.perf_counter() - start) / steps
    env.close()
    return reset, step


def episodes_per_hour(agent: Agent, num_envs: int, episodes: int, max_steps: int) -> float:
    task = list_tasks(SUITE)[0]
    plan = plan_episodes(SUITE, [task], first_init=0, count=episodes)
    with EnvPool(num_envs) as pool:
        start = time.perf_counter()
        run_episodes(plan, agent, pool, max_steps, on_result=lambda result: None)
        return 3600 * episodes / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--max-steps", type=int, default=6, help="policy steps per short episode")
    parser.add_argument("--episodes-per-env", type=int, default=1)
    parser.add_argument("--cycles", type=int, default=1, help="timed replanning cycles per policy measurement")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    args = parser.parse_args()
    device = resolve_device(args.device)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu, {torch.get_num_threads()} threads"
    with tempfile.TemporaryDirectory() as tmp:
        agent = build_agent(device, save_tiny_encoders(Path(tmp))["text"])
    full = MAX_POLICY_STEPS[SUITE]
    print(f"paper preset (random weights), random {IMAGE_ENCODER_DEFAULT}, {where}; {SUITE}", flush=True)

    timings = {n: policy_seconds(agent, n, args.cycles) for n in args.envs}
    reset, env_step = env_seconds(steps=10)
    print(f"{'envs':>4} {'encode s/step':>13} {'chunk s':>8} {'policy s/step':>13} {'env s/step':>10} "
          f"{'episodes/h short':>16} {'episodes/h ' + str(full) + ' steps (proj.)':>27}", flush=True)
    rows = []
    for n in args.envs:
        encode, chunk = timings[n]
        policy = encode + chunk / EXECUTED_ACTIONS  # amortized over the executed actions of a chunk
        measured = episodes_per_hour(agent, n, n * args.episodes_per_env, args.max_steps)
        # Projection: workers step in parallel, the policy call is shared; one reset per episode per worker.
        projected = 3600 * n / (reset + full * (env_step + policy))
        rows.append({"envs": n, "encode_s_per_step": round(encode, 4), "chunk_s": round(chunk, 4),
                     "policy_s_per_step": round(policy, 4), "env_s_per_step": round(env_step, 4),
                     "episodes_per_hour_short": round(measured, 1),
                     "episodes_per_hour_full_projected": round(projected, 1)})
        print(f"{n:>4} {encode:>13.3f} {chunk:>8.3f} {policy:>13.3f} {env_step:>10.3f} {measured:>16.1f} "
              f"{projected:>27.1f}", flush=True)
    print(f"env reset (build + seed + init state + settle): {reset:.2f} s; short episodes: {args.max_steps} steps")
    print("RESULT " + json.dumps({"device": where, "suite": SUITE, "short_episode_steps": args.max_steps,
                                  "env_reset_s": round(reset, 3), "rows": rows}))


if __name__ == "__main__":
    main()
