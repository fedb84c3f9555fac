"""Where the env step's time goes beyond the physics: device time by kernel, env step against raw physics.

For each task, profiles `--steps` eager `CoDesignEnv.step` calls of `--num-worlds` worlds (random actions as in
`env_throughput.py`, after `--warmup` steps that de-synchronise the worlds' stages), then `--steps` raw physics steps
(frame_skip `mujoco_warp.step` calls) of the same model and data under the env's own controls (replayed as in
`env_throughput.py`), with the torch profiler (CUPTI sees the Warp and mujoco_warp kernels too). It prints the device
ms per step of both and, per kernel name, the env step's device time minus the physics' (the kernels of
observations, rewards, design commits and resets, and the physics kernels the env runs more of), largest first.
Kernels run eagerly, so launch gaps are not counted: `env_throughput.py` times the graphed step.

    python bench/env_profile.py --tasks crawler walker-hard --num-worlds 4096
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch
import warp as wp
from torch.profiler import ProfilerActivity, profile

wp.config.log_level = wp.LOG_WARNING

from env_throughput import NUM_ACTION_SETS, env_controls, random_actions, raw_physics, sync  # noqa: E402

from gecode_warp.devices import default_device  # noqa: E402
from gecode_warp.env import CoDesignEnv  # noqa: E402


def device_us(run, steps: int, cuda: bool) -> Counter:
  """Self device time in us per step by kernel name (self CPU time without CUDA) of `steps` calls of `run(i)`."""
  activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
  with profile(activities=activities) as prof:
    for i in range(steps):
      run(i)
    sync(cuda)
  times = Counter()
  for e in prof.key_averages():
    t = e.self_device_time_total if cuda else e.self_cpu_time_total
    if t > 0:
      times[e.key] += t / steps
  return times


def profile_task(task: str, args: argparse.Namespace, cuda: bool) -> None:
  device = torch.device(args.device)
  gen = torch.Generator(device=device).manual_seed(args.seed)
  env = CoDesignEnv(task, args.num_worlds, device, seed=args.seed, cuda_graph=False)
  actions = [random_actions(env, gen) for _ in range(NUM_ACTION_SETS)]
  env.reset()
  for i in range(args.warmup):
    env.step(actions[i % NUM_ACTION_SETS])
  sync(cuda)
  step = device_us(lambda i: env.step(actions[i % NUM_ACTION_SETS]), args.steps, cuda)
  raw = device_us(raw_physics(env, env_controls(env, actions, cuda), False), args.steps, cuda)
  extra = Counter({k: step[k] - raw.get(k, 0.0) for k in step})
  env_ms, raw_ms = sum(step.values()) / 1e3, sum(raw.values()) / 1e3
  name = torch.cuda.get_device_name(device) if cuda else "cpu"
  print(
    f"\n{task}, {args.num_worlds} worlds, {name}: env step {env_ms:.3f} ms device time, raw physics {raw_ms:.3f} ms,"
    f" difference {env_ms - raw_ms:.3f} ms\n"
  )
  print("| kernel | env us/step | physics us/step | difference us/step |\n|---|---|---|---|")
  for key, diff in extra.most_common(args.top):
    label = key if len(key) <= 90 else key[:87] + "..."
    print(f"| `{label}` | {step[key]:.1f} | {raw.get(key, 0.0):.1f} | {diff:.1f} |")


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--tasks", nargs="+", default=["crawler"])
  parser.add_argument("--num-worlds", type=int, default=4096)
  parser.add_argument("--device", default=default_device())
  parser.add_argument("--warmup", type=int, default=60)
  parser.add_argument("--steps", type=int, default=20)
  parser.add_argument("--top", type=int, default=20, help="kernels listed")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  cuda = torch.device(args.device).type == "cuda"
  for task in args.tasks:
    profile_task(task, args, cuda)


if __name__ == "__main__":
  main()
