"""End-to-end training throughput: env steps/s of rollout + update, split into the two.

Runs `--epochs` epochs of `BodyGenPPO` (BodyGen's PPO settings: batch 50 000, minibatch 2048,
10 passes) after `--warmup` epochs, timing `collect()` and `build_batch() + update()` with
device synchronisation around each, and extrapolates the wall-clock of a 50 M-interaction run
(target on one H100: at most 20 minutes). On CUDA it measures the update both with CUDA-graphed
minibatch steps and fully eager (the baseline), each with fresh networks on the same env, for every
float32 matmul precision in `--matmul` (bf16: TF32 matmuls under bfloat16 autocast, `--ppo.bf16-autocast`) and row
layout in `--rows` (`--ppo.pack-rows`), and with the update's networks eager or compiled (`--compile`,
`--ppo.compile`; a compiled variant's first warm-up epoch includes the compilation).

    python bench/train_throughput.py --task crawler --num-worlds 4096
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from gecode_warp.config import PPOConfig  # noqa: E402
from gecode_warp.devices import default_device  # noqa: E402
from gecode_warp.env import CoDesignEnv  # noqa: E402
from gecode_warp.ppo.bodygen import BodyGenPPO  # noqa: E402


def sync(device: torch.device) -> None:
  if device.type == "cuda":
    torch.cuda.synchronize(device)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--task", default="crawler")
  parser.add_argument("--num-worlds", type=int, default=4096)
  parser.add_argument("--device", default=default_device())
  parser.add_argument("--warmup", type=int, default=2)
  parser.add_argument("--epochs", type=int, default=5)
  parser.add_argument("--batch", type=int, default=50_000)
  parser.add_argument("--minibatch", type=int, default=2048)
  parser.add_argument("--passes", type=int, default=10)
  parser.add_argument("--interactions", type=int, default=50_000_000, help="run length to extrapolate to")
  parser.add_argument("--step-graph", action="store_true", help="replay the whole env step from one CUDA graph")
  parser.add_argument(
    "--update-modes", nargs="+", choices=["graphs", "eager"], default=None, help="default: both on CUDA, eager on CPU"
  )
  parser.add_argument(
    "--matmul",
    nargs="+",
    choices=["highest", "high", "bf16"],
    default=["highest"],
    help="float32 matmul precision, or bf16: TF32 matmuls and the networks under bfloat16 autocast (--ppo.bf16-autocast)",
  )
  parser.add_argument("--rows", nargs="+", choices=["padded", "packed"], default=["padded"])
  parser.add_argument(
    "--compile", nargs="+", choices=["eager", "compiled"], default=["eager"], help="the update's network evaluations"
  )
  args = parser.parse_args()
  modes = args.update_modes or (["graphs", "eager"] if torch.device(args.device).type == "cuda" else ["eager"])
  env = CoDesignEnv(args.task, args.num_worlds, device=args.device, step_graph=args.step_graph)
  env.reset()
  name = torch.cuda.get_device_name(env.device) if env.device.type == "cuda" else "cpu"
  env_graph = env.graph_mode or "-"
  print(
    "| task | worlds | device | env graph | update | matmul | rows | networks | horizon | rollout s/epoch |"
    " update s/epoch | steps/s (rollout) | steps/s (train) | 50 M run (min) |"
    "\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
  )
  for mode, precision, rows, networks in itertools.product(modes, args.matmul, args.rows, args.compile):
    torch.set_float32_matmul_precision("high" if precision == "bf16" else precision)
    cfg = PPOConfig(
      batch=args.batch,
      minibatch=args.minibatch,
      passes=args.passes,
      cuda_graphs=mode == "graphs",
      pack_rows=rows == "packed",
      bf16_autocast=precision == "bf16",
      compile=networks == "compiled",
    )
    row = f"| {args.task} | {args.num_worlds} | {name} | {env_graph} | {mode} | {precision} | {rows} | {networks} "
    measure(args, env, BodyGenPPO(env, cfg), row)


def measure(args: argparse.Namespace, env: CoDesignEnv, ppo: BodyGenPPO, row: str) -> None:
  """Time `args.epochs` epochs after `args.warmup`; prints one table row starting with `row`."""
  rollout = update = 0.0
  for epoch in range(args.warmup + args.epochs):
    sync(env.device)
    t0 = time.perf_counter()
    ppo.collect()
    sync(env.device)
    t1 = time.perf_counter()
    ppo.update(ppo.build_batch())
    sync(env.device)
    t2 = time.perf_counter()
    if epoch >= args.warmup:
      rollout += t1 - t0
      update += t2 - t1
  per_epoch = ppo.horizon * args.num_worlds
  steps = per_epoch * args.epochs
  total = rollout + update
  run_min = args.interactions / (steps / total) / 60
  print(
    f"{row}| {ppo.horizon} | {rollout / args.epochs:.3f} | {update / args.epochs:.3f} | {steps / rollout:,.0f} | "
    f"{steps / total:,.0f} | {run_min:.1f} |",
    flush=True,
  )


if __name__ == "__main__":
  main()
