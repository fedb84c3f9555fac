"""Where the env step's time goes beyond the physics: device time by kernel, env step against raw physics.

For each task, profiles `--steps` eager `CoDesignEnv.step` calls of `--num-worlds` worlds (random actions as in
`env_throughput.py`, after `--warmup` steps that de-synchronise the worlds' stages), then the raw physics of the same
steps (frame_skip eager `mujoco_warp.step` calls of the same model and data), with the torch profiler (CUPTI sees the
Warp and mujoco_warp kernels too). The raw physics replays the profiled window as `env_throughput.py` does: the env
state is snapshotted before the profiled steps, an unprofiled pass re-runs them from the snapshot and records what
each step's physics started from (qpos, qvel, qacc_warmstart, ctrl, the model rows of committed designs), and each
raw step copies that in outside the profiler, which records the substeps alone (one profiler session per step). Device
time sums the device-side events only (kernels, memcpys and memsets on the GPU; not the CPU ops and runtime calls
that launched them, which carry the same time, nor GPU user annotations), as torch's own table does, so every kernel
counts once. It prints the device ms per step of both and, per kernel name, the env step's device time minus the
physics' (the kernels of observations, rewards, design commits and resets, and the physics kernels the env runs more
of), largest first. Kernels run eagerly, so launch gaps are not counted: `env_throughput.py` times the graphed step.
On the CPU device it sums the torch ops' self CPU time instead (Warp's CPU kernels are not seen), a smoke test only.

    python bench/env_profile.py --tasks crawler walker-hard --num-worlds 4096
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch
import warp as wp
from torch.profiler import ProfilerActivity, profile

wp.config.log_level = wp.LOG_WARNING

from arg_checks import require_at_least  # noqa: E402
from env_throughput import NUM_ACTION_SETS, RawReplay, random_actions, record_window, sync  # noqa: E402
from profiler_time import self_us  # noqa: E402

from gecode_warp.devices import default_device  # noqa: E402
from gecode_warp.env import CoDesignEnv  # noqa: E402
from gecode_warp.tasks import TASK_NAMES  # noqa: E402


def event_us(events, cuda: bool) -> Counter:
  """Time in us by name of profiler events (`FunctionEvent`s): on CUDA the device-side events only (each kernel,
  memcpy and memset once; a CPU op's self device time is its kernels' again), else the self CPU time of every op."""
  times = Counter()
  for e in events:
    t = self_us(e, cuda)
    if t > 0:
      times[e.key] += t
  return times


def profiled(fn, cuda: bool) -> Counter:
  """`event_us` of one profiler session around `fn()`, synchronised before and after."""
  activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
  sync(cuda)
  with profile(activities=activities) as prof:
    fn()
    sync(cuda)
  return event_us(prof.events(), cuda)


def per_step(times: Counter, steps: int) -> Counter:
  return Counter({k: t / steps for k, t in times.items()})


def profile_task(task: str, args: argparse.Namespace, cuda: bool) -> None:
  device = torch.device(args.device)
  gen = torch.Generator(device=device).manual_seed(args.seed)
  env = CoDesignEnv(task, args.num_worlds, device, seed=args.seed, cuda_graph=False)
  actions = [random_actions(env, gen) for _ in range(NUM_ACTION_SETS)]
  env.reset()
  for i in range(args.warmup):
    env.step(actions[i % NUM_ACTION_SETS])
  sync(cuda)
  start = env.state_dict()

  def env_steps():
    for i in range(args.steps):
      env.step(actions[i % NUM_ACTION_SETS])

  step = per_step(profiled(env_steps, cuda), args.steps)
  rec, _ = record_window(env, actions, args.steps, start, cuda)
  replay = RawReplay(env, rec, cuda, graph=False)
  raw = Counter()
  replay.run(lambda substeps: raw.update(profiled(substeps, cuda)))  # the state copies stay outside the profiler
  raw = per_step(raw, args.steps)
  extra = Counter({k: step[k] - raw.get(k, 0.0) for k in step})
  env_ms, raw_ms = sum(step.values()) / 1e3, sum(raw.values()) / 1e3
  name = torch.cuda.get_device_name(device) if cuda else "cpu"
  what = "device time" if cuda else "torch-op CPU time"
  print(
    f"\n{task}, {args.num_worlds} worlds, {name}: env step {env_ms:.3f} ms {what}, raw physics {raw_ms:.3f} ms,"
    f" difference {env_ms - raw_ms:.3f} ms (replay max |dq|, |dv| {replay.max_error.item():.3g})\n"
  )
  print("| kernel | env us/step | physics us/step | difference us/step |\n|---|---|---|---|")
  for key, diff in extra.most_common(args.top):
    label = key if len(key) <= 90 else key[:87] + "..."
    print(f"| `{label}` | {step[key]:.1f} | {raw.get(key, 0.0):.1f} | {diff:.1f} |")


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=["crawler"])
  parser.add_argument("--num-worlds", type=int, default=4096)
  parser.add_argument("--device", default=default_device())
  parser.add_argument("--warmup", type=int, default=60)
  parser.add_argument("--steps", type=int, default=20)
  parser.add_argument("--top", type=int, default=20, help="kernels listed")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  require_at_least(parser, args, num_worlds=1, steps=1)
  cuda = torch.device(args.device).type == "cuda"
  for task in args.tasks:
    profile_task(task, args, cuda)


if __name__ == "__main__":
  main()
