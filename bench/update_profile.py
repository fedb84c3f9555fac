"""Where the PPO update's time goes: one minibatch step per stage, timed and profiled by kernel.

Collects `--epochs` epochs of `BodyGenPPO` on the env (BodyGen's settings), builds the batch, then times
`--steps` eager minibatch steps (critic and actor: forward, backward, gradient clip, Adam) of `--minibatch` states
of one stage (the first single-stage minibatch of the update's first stage-ordered shuffle), for each matmul
precision in `--matmul` ("highest": fp32, "high": TF32 tensor cores, "bf16": TF32 and the learner's
`--ppo.bf16-autocast`) and each row layout in `--rows` ("padded": all B x L rows, "packed": the per-row layers on
valid rows only, `--ppo.pack-rows`, in as many row slots as `BodyGenPPO.update` would give this batch: the most
valid rows of any minibatch of its passes' shuffles, rounded up to a multiple of the minibatch size), and prints:

1. a table of ms per minibatch step by stage, precision and layout, with the implied update s/epoch at BodyGen's 10
   passes, the tensor traffic of one control-stage step (bytes of every non-view operator's inputs and outputs, a
   deterministic, machine-independent proxy for a memory-bound step), its matmul work (`FlopCounterMode`'s count,
   forward and backward) and the rate it implies at the step's time (set against the card's peak, it tells a
   compute-bound step from one bound by memory traffic or launches), the mean valid rows per state, the row slots
   a step's per-row layers run on and the `build_batch` time;
2. the top kernels (device time of device-side events only; on the CPU, operators by self CPU time) of
   `--profile-steps` control-stage steps at the first and at the last precision and layout.

    python bench/update_profile.py --task crawler --num-worlds 4096
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import time

import torch
import warp as wp
from torch.profiler import ProfilerActivity, profile
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import FlopCounterMode

wp.config.log_level = wp.LOG_WARNING

from arg_checks import require_at_least, require_minibatch_fits  # noqa: E402
from profiler_time import self_us  # noqa: E402  (bench/ is on the script's path)

from gecode_warp.config import PPOConfig  # noqa: E402
from gecode_warp.devices import default_device  # noqa: E402
from gecode_warp.env import CoDesignEnv  # noqa: E402
from gecode_warp.ppo.bodygen import Batch, BodyGenPPO  # noqa: E402
from gecode_warp.tasks import TASK_NAMES  # noqa: E402


def sync(device: torch.device) -> None:
  if device.type == "cuda":
    torch.cuda.synchronize(device)


def stage_minibatch(batch: Batch, order: torch.Tensor, stage: int, size: int) -> Batch | None:
  """The first minibatch of the update's shuffle `order` whose `size` states are all in `stage` (None if none is)."""
  counts = torch.bincount(torch.where(batch.valid, batch.stage, 3), minlength=4).tolist()
  start = sum(counts[:stage])
  lo = -(-start // size) * size
  return batch.take(order[lo : lo + size]) if lo + size <= start + counts[stage] else None


def use_layout(ppo: BodyGenPPO, capacity: int, layout: str) -> None:
  """Set the learner's row capacity: None (padded) or `capacity` (packed, `BodyGenPPO._row_capacity`) rounded up as the
  update rounds it."""
  ppo._capacity = None
  if layout == "packed":
    ppo._set_capacity(capacity)


@contextlib.contextmanager
def precision(name: str, ppo: BodyGenPPO):
  """Matmuls at `name`: a float32 matmul precision, or "bf16" (TF32 matmuls, the learner's `bf16_autocast` on)."""
  previous, cfg = torch.get_float32_matmul_precision(), ppo.cfg
  torch.set_float32_matmul_precision("high" if name == "bf16" else name)
  ppo.cfg = dataclasses.replace(cfg, bf16_autocast=name == "bf16")
  try:
    yield
  finally:
    torch.set_float32_matmul_precision(previous)
    ppo.cfg = cfg


def time_steps(ppo: BodyGenPPO, mb: Batch, stage: int, steps: int, warmup: int, layout: str, capacity: int) -> float:
  """ms per eager minibatch step on `mb` (all states in `stage`) with `layout` rows."""
  use_layout(ppo, capacity, layout)
  parts = [(stage, 0, mb.stage.shape[0])]
  for _ in range(warmup):
    ppo._minibatch_step(mb, parts)
  sync(mb.stage.device)
  t0 = time.perf_counter()
  for _ in range(steps):
    ppo._minibatch_step(mb, parts)
  sync(mb.stage.device)
  return (time.perf_counter() - t0) / steps * 1e3


class TensorTraffic(TorchDispatchMode):
  """Sums the bytes of the tensors every operator reads and writes, view operators (which move nothing) left out."""

  def __init__(self):
    super().__init__()
    self.bytes = 0

  def __torch_dispatch__(self, func, types, args=(), kwargs=None):
    out = func(*args, **(kwargs or {}))
    if not func.is_view:
      tensors = [t for t in tree_flatten((args, kwargs, out))[0] if isinstance(t, torch.Tensor)]
      self.bytes += sum(t.numel() * t.element_size() for t in tensors)
    return out


def step_census(ppo: BodyGenPPO, mb: Batch, stage: int, layout: str, capacity: int) -> tuple[float, float]:
  """(MB of tensor traffic, GFLOP of matmul work) of one eager minibatch step on `mb` (all states in `stage`) with
  `layout` rows."""
  use_layout(ppo, capacity, layout)
  traffic, flops = TensorTraffic(), FlopCounterMode(display=False)
  for mode in (traffic, flops):  # one step each: nested, the two modes would see each other's work
    with mode:
      ppo._minibatch_step(mb, [(stage, 0, mb.stage.shape[0])])
  return traffic.bytes / 1e6, flops.get_total_flops() / 1e9


def kernel_table(ppo: BodyGenPPO, mb: Batch, steps: int, top: int, layout: str, capacity: int) -> str:
  """Markdown table of the `top` kernels by device time (on the CPU: operators by self CPU time)."""
  use_layout(ppo, capacity, layout)
  cuda = mb.stage.device.type == "cuda"
  activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
  parts = [(2, 0, mb.stage.shape[0])]
  for _ in range(2):  # warm this layout and precision up outside the profile
    ppo._minibatch_step(mb, parts)
  with profile(activities=activities) as prof:
    for _ in range(steps):
      ppo._minibatch_step(mb, parts)
    sync(mb.stage.device)
  self_time = lambda e: self_us(e, cuda)  # noqa: E731  (each kernel once)
  events = [e for e in prof.key_averages() if self_time(e) > 0]
  events.sort(key=self_time, reverse=True)
  total = sum(self_time(e) for e in events)
  lines = [f"| kernel ({'device' if cuda else 'cpu'} self time) | calls/step | ms/step | share |", "|---|---|---|---|"]
  for e in events[:top]:
    name = e.key if len(e.key) <= 90 else e.key[:87] + "..."
    lines.append(
      f"| `{name}` | {e.count / steps:.0f} | {self_time(e) / steps / 1e3:.3f} | {self_time(e) / total:.1%} |"
    )
  lines.append(f"| all {len(events)} | - | {total / steps / 1e3:.3f} | 100% |")
  return "\n".join(lines)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--task", choices=TASK_NAMES, default="crawler")
  parser.add_argument("--num-worlds", type=int, default=4096)
  parser.add_argument("--device", default=default_device())
  parser.add_argument("--epochs", type=int, default=2, help="epochs collected before the batch is built")
  parser.add_argument("--batch", type=int, default=50_000)
  parser.add_argument("--minibatch", type=int, default=2048)
  parser.add_argument("--steps", type=int, default=30, help="timed minibatch steps per stage and precision")
  parser.add_argument("--warmup", type=int, default=5)
  parser.add_argument("--profile-steps", type=int, default=10)
  parser.add_argument("--top", type=int, default=15, help="kernels listed")
  parser.add_argument("--matmul", nargs="+", choices=["highest", "high", "bf16"], default=["highest", "high", "bf16"])
  parser.add_argument("--rows", nargs="+", choices=["padded", "packed"], default=["padded", "packed"])
  parser.add_argument("--seed", type=int, default=0, help="seed of the env, the networks and the actions")
  args = parser.parse_args()
  require_at_least(parser, args, num_worlds=1, epochs=1, steps=1, warmup=0, profile_steps=1, top=1, minibatch=1)
  require_minibatch_fits(parser, args)
  torch.manual_seed(args.seed)
  env = CoDesignEnv(args.task, args.num_worlds, device=args.device, seed=args.seed)
  env.reset()
  ppo = BodyGenPPO(env, PPOConfig(batch=args.batch, minibatch=args.minibatch, cuda_graphs=False, compile=False))
  for _ in range(args.epochs):
    ppo.collect()
    batch = ppo.build_batch()
  sync(env.device)
  t0 = time.perf_counter()
  ppo.build_batch()
  sync(env.device)
  build_s = time.perf_counter() - t0
  name = torch.cuda.get_device_name(env.device) if env.device.type == "cuda" else "cpu"
  _, orders = ppo.stage_orders(batch)  # the update's shuffles: its minibatches and the row capacity they need
  minibatches = {st: stage_minibatch(batch, orders[0], st, args.minibatch) for st in range(3)}
  steps_per_update = ppo.cfg.passes * (int(batch.valid.sum()) // args.minibatch)
  capacity = int(ppo._row_capacity(batch, orders))  # the packed steps' row slots, as the update sizes them
  use_layout(ppo, capacity, "packed")
  slots = {"padded": args.minibatch * env.num_limbs, "packed": ppo._capacity}
  mean_rows = batch.valid_rows[batch.valid].sum(1).float().mean().item()
  print(
    "| task | worlds | device | matmul | rows | minibatch | ms/step topology | ms/step attribute | ms/step control |"
    " update s/epoch at control rate | MB moved per control step | GFLOP per control step | control TFLOP/s |"
    " valid rows per state | row slots per step | build_batch s |"
    "\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
  )
  for matmul in args.matmul:
    for layout in args.rows:
      with precision(matmul, ppo):
        ms = {
          st: time_steps(ppo, mb, st, args.steps, args.warmup, layout, capacity) if mb is not None else math.nan
          for st, mb in minibatches.items()
        }
        census = None if minibatches[2] is None else step_census(ppo, minibatches[2], 2, layout, capacity)
      cells = " | ".join("-" if math.isnan(ms[st]) else f"{ms[st]:.2f}" for st in range(3))
      update = "-" if census is None else f"{ms[2] * steps_per_update / 1e3:.2f}"
      moved = "- | - | -" if census is None else f"{census[0]:,.0f} | {census[1]:.1f} | {census[1] / ms[2]:.2f}"
      print(
        f"| {args.task} | {args.num_worlds} | {name} | {matmul} | {layout} | {args.minibatch} | {cells} |"
        f" {update} | {moved} | {mean_rows:.1f} of {env.num_limbs} |"
        f" {slots[layout]:,} | {build_s:.3f} |",
        flush=True,
      )
  if minibatches[2] is None:
    return
  for matmul, layout in dict.fromkeys([(args.matmul[0], args.rows[0]), (args.matmul[-1], args.rows[-1])]):
    print(f"\ncontrol-stage minibatch step, matmul {matmul}, {layout} rows, {args.profile_steps} steps:\n")
    with precision(matmul, ppo):
      print(kernel_table(ppo, minibatches[2], args.profile_steps, args.top, layout, capacity))


if __name__ == "__main__":
  main()
