"""Benchmark: raw physics step time against the contact and constraint capacity of the model.

For each task, builds the env at N worlds with (a) the previous capacities (4 S + 16 pooled contacts
and 4 nconmax + nv constraint rows per world, S slots) and (b) the current defaults (S + 16 and
8 S + nv), runs 30 env steps of random actions so the worlds hold random designs in mixed stages,
then times `mujoco_warp.step` of the env's model/data (best of 3 rounds of 5 steps, a device sync
around each round; on CUDA the rounds replay one CUDA graph, as the env's substeps do). Also prints
the largest per-world constraint count seen and any overflow.

    python bench/physics_capacity.py --tasks crawler walker-hard --num-worlds 64 --device cpu
"""

from __future__ import annotations

import argparse
import time

import mujoco_warp as mjw
import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from arg_checks import require_at_least  # noqa: E402

from gecode_warp.design import DesignSpace  # noqa: E402
from gecode_warp.devices import default_device  # noqa: E402
from gecode_warp.env import CoDesignEnv, EnvActions  # noqa: E402
from gecode_warp.superset import compile_slot_model  # noqa: E402
from gecode_warp.tasks import TASK_NAMES  # noqa: E402


def step_ms(env: CoDesignEnv) -> float:
  """Best of 3 rounds of 5 `mujoco_warp.step`s, in ms per step; on CUDA the 5 steps replay from one CUDA graph (as
  the env runs its substeps), captured after an eager round that loads every kernel."""
  m, d = env.sim.model, env.sim.data
  best = float("inf")
  with wp.ScopedDevice(env.sim.wp_device):

    def five():
      for _ in range(5):
        mjw.step(m, d)

    run = five
    if wp.get_device(env.sim.wp_device).is_cuda:
      five()
      with wp.ScopedCapture() as capture:
        five()
      run = lambda: wp.capture_launch(capture.graph)  # noqa: E731
    for _ in range(3):
      wp.synchronize()
      t0 = time.perf_counter()
      run()
      wp.synchronize()
      best = min(best, (time.perf_counter() - t0) / 5 * 1e3)
  return best


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=["crawler", "walker-hard"])
  p.add_argument("--num-worlds", type=int, default=64)
  p.add_argument("--device", default=default_device())
  args = p.parse_args()
  require_at_least(p, args, num_worlds=1)
  print("| task | worlds | device | capacity | nconmax | njmax | physics step ms | max nefc | overflow |")
  print("|---|---|---|---|---|---|---|---|---|")
  for task in args.tasks:
    space = DesignSpace(task)
    s, nv = space.num_slots, compile_slot_model(space).nv
    for label, nconmax in (("previous", 4 * s + 16), ("default", None)):
      njmax = None if nconmax is None else 4 * nconmax + nv
      env = CoDesignEnv(task, args.num_worlds, device=args.device, nconmax=nconmax, njmax=njmax)
      g = torch.Generator(device=env.device).manual_seed(0)
      n, L = env.num_worlds, env.num_limbs
      env.reset()
      for _ in range(30):
        env.step(
          EnvActions(
            topology=torch.randint(0, 3, (n, L), generator=g, device=env.device),
            attributes=0.3 * (2 * torch.rand(n, L, 5, generator=g, device=env.device) - 1),
            control=2 * torch.rand(n, L, generator=g, device=env.device) - 1,
          )
        )
      ms = step_ms(env)
      d = env.sim.data
      name = torch.cuda.get_device_name(env.device) if env.device.type == "cuda" else "cpu"
      nefc = int(wp.to_torch(d.nefc).max())
      overflow = int(env.overflow.max())
      print(f"| {task} | {n} | {name} | {label} | {d.naconmax // n} | {d.njmax} | {ms:.3f} | {nefc} | {overflow} |")


if __name__ == "__main__":
  main()
