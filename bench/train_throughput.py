"""End-to-end training throughput: env steps/s of the training loop's epoch, split into rollout and update.

Each variant times `--epochs` epochs (after `--warmup`) of the `--algo` learner, `BodyGenPPO` or `GeCodePPO` with the
frozen encoder `--encoder` (BodyGen's PPO settings: batch 50 000, minibatch 2048, 10 passes), doing the per-epoch work
of `Trainer.train`: `collect()`; `build_batch()` + `update()`; and `end_epoch()` with the logging work (the epoch's
stats and losses summed into the pending logging scalars, and their one host transfer, as with `--log-every 1`, the
default). Each of the three parts is bracketed by device synchronisation, which drops the host/device overlap across
part boundaries: their sum errs high, not low. Not timed, and so left out of the extrapolated wall-clock of a 50
M-interaction run (target on one H100: at most 20 minutes): the checkpoint every 10 epochs (networks, optimisers, env
and waiting design states to the host, then `torch.save`), the deterministic evaluation every 100 epochs
(`--eval-episodes` episodes in a fresh env), and the log line and TensorBoard write (host only).

On CUDA it measures the update both with CUDA-graphed minibatch steps and fully eager (the baseline), for every
float32 matmul precision in `--matmul` (bf16: TF32 matmuls under bfloat16 autocast, `--ppo.bf16-autocast`), row
layout in `--rows` (`--ppo.pack-rows`), the update's networks eager or compiled (`--compile`, `--ppo.compile`) and
the critic steps on the actor's stream or a side one (`--critic-stream`, `--ppo.critic-stream`).
Every variant starts from the same state: `--settle` epochs of training (eager update, fp32, padded rows) from the
env's reset, then a snapshot as a checkpoint takes it (`Trainer.state_dict`: networks, normalisers, optimisers, env,
the design states waiting for their episodes to end, RNG). Each variant builds a fresh learner and restores the
snapshot into it and the env (`Trainer.load_state_dict`, as a resumed run does), so all variants run the same epochs
up to their numerics. Per row: the trained (valid) states per epoch, of which design states, and the minibatch
steps per epoch, so that batch sizes can be compared.

Warm-up: a compiled variant compiles each stage's networks at its first fixed-shape minibatch (Dynamo's caches
are reset before each variant, so each compiles afresh), and a graphed one captures a set of stages at its fourth
minibatch (`MinibatchGraphs`: three eager runs first); with the restored design states every stage has minibatches
from the first warm-up epoch on, each pass ends one stage's run at most once, and with at least 4 passes the sets
met in the first pass are captured within it. Later epochs can still capture or compile, as in a real run: a set of
stages first met, or a change of
the packed row capacity (rounded up to a multiple of the minibatch size), which drops the graphs and the first time
recompiles with a symbolic size. The last column counts what happened during the timed epochs (graph captures,
capacity changes, Dynamo graphs compiled; "-": none), read off the learner's state between epochs.

    python bench/train_throughput.py --task crawler --num-worlds 4096
    python bench/train_throughput.py --task crawler --num-worlds 4096 --algo gecode --encoder RUN/encoder.pt
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import gc
import itertools
import time

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from arg_checks import require_at_least, require_minibatch_fits  # noqa: E402

from gecode_warp.config import GeCodeConfig, PPOConfig, TrainConfig  # noqa: E402
from gecode_warp.devices import default_device  # noqa: E402
from gecode_warp.ppo.bodygen import BodyGenPPO  # noqa: E402
from gecode_warp.tasks import TASK_NAMES  # noqa: E402
from gecode_warp.train import Trainer, add_pending, make_learner, pending_totals  # noqa: E402


def sync(device: torch.device) -> None:
  if device.type == "cuda":
    torch.cuda.synchronize(device)


def dynamo_graphs() -> int:
  """Graphs Dynamo has compiled in this process so far (0 where the counter is missing)."""
  try:
    from torch._dynamo.utils import counters
  except ImportError:
    return 0
  return int(counters["stats"]["unique_graphs"])


def log_transfer(stats: dict[str, torch.Tensor], losses: dict[str, torch.Tensor]) -> dict[str, float]:
  """The logging work of one epoch of `Trainer.train` with `log_every` 1: the window's sums and counts, then their one
  host transfer."""
  pending: dict[str, torch.Tensor] = {}
  add_pending(pending, {**stats, **losses})
  return pending_totals(pending)


def epoch(ppo: BodyGenPPO) -> None:
  """One untimed training epoch, as `Trainer.train` runs it."""
  stats = ppo.collect()
  losses = ppo.update(ppo.build_batch())
  losses.update(ppo.end_epoch())
  log_transfer(stats, losses)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--task", choices=TASK_NAMES, default="crawler")
  parser.add_argument("--algo", choices=["bodygen", "gecode"], default="bodygen")
  parser.add_argument(
    "--encoder", default=None, help="GeCode's frozen RAE encoder (default as the trainer: runs/rae/TASK/encoder.pt)"
  )
  parser.add_argument("--num-worlds", type=int, default=4096)
  parser.add_argument("--device", default=default_device())
  parser.add_argument("--seed", type=int, default=0, help="seed of the env, the networks and the actions")
  parser.add_argument("--settle", type=int, default=2, help="training epochs before the snapshot all variants share")
  parser.add_argument("--warmup", type=int, default=2, help="untimed epochs of each variant after the snapshot")
  parser.add_argument("--epochs", type=int, default=5, help="timed epochs of each variant")
  parser.add_argument("--batch", type=int, default=50_000)
  parser.add_argument("--minibatch", type=int, default=2048)
  parser.add_argument("--passes", type=int, default=10)
  parser.add_argument("--interactions", type=int, default=50_000_000, help="run length to extrapolate to")
  parser.add_argument(
    "--step-graph",
    action=argparse.BooleanOptionalAction,
    default=None,
    help="replay the whole env step from one CUDA graph (default: as the trainer, on with CUDA where the task allows)",
  )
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
  parser.add_argument(
    "--rows", nargs="+", choices=["padded", "packed"], default=["packed"], help="default: packed, as the trainer"
  )
  parser.add_argument(
    "--compile",
    nargs="+",
    choices=["eager", "compiled"],
    default=None,
    help="the update's network evaluations (default: as the trainer, compiled on CUDA, eager elsewhere)",
  )
  parser.add_argument(
    "--critic-stream",
    nargs="+",
    choices=["same", "side"],
    default=None,
    help="the critic steps on the actor's stream, or on a side stream beside it (--ppo.critic-stream; default: as the"
    " trainer, side on CUDA, same elsewhere, where both run in turn)",
  )
  args = parser.parse_args()
  require_at_least(parser, args, num_worlds=1, settle=0, warmup=0, epochs=1, interactions=1, passes=1, minibatch=1)
  require_minibatch_fits(parser, args)
  cuda = torch.device(args.device).type == "cuda"
  modes = args.update_modes or (["graphs", "eager"] if cuda else ["eager"])
  networks_variants = args.compile or (["compiled"] if cuda else ["eager"])
  critic_variants = args.critic_stream or (["side"] if cuda else ["same"])
  ppo_args = {"batch": args.batch, "minibatch": args.minibatch, "passes": args.passes}
  trainer = Trainer(
    TrainConfig(
      task=args.task,
      algo=args.algo,
      num_worlds=args.num_worlds,
      device=args.device,
      step_graph=args.step_graph,
      seed=args.seed,
      ppo=PPOConfig(**ppo_args, cuda_graphs=False, pack_rows=False, compile=False, critic_stream=False),
      gecode=GeCodeConfig(encoder=args.encoder),
    )
  )
  env = trainer.env
  env.reset()
  for _ in range(args.settle):  # the common start: episodes in flight, design states waiting, trained networks
    epoch(trainer.ppo)
  snapshot = copy.deepcopy(trainer.state_dict())
  name = torch.cuda.get_device_name(env.device) if env.device.type == "cuda" else "cpu"
  env_graph = env.graph_mode or "-"
  print(
    "Per epoch, as `Trainer.train` runs it: collect | build_batch + update | end_epoch + the logging scalars' one host"
    " transfer (log every epoch), each bracketed by device synchronisation. Not timed, so not in the 50 M run:"
    " checkpoints (every 10 epochs), evaluations (every 100), log lines and TensorBoard writes. Every variant starts"
    f" from one snapshot after {args.settle} shared training epochs, then {args.warmup} warm-up and {args.epochs}"
    " timed epochs.\n"
  )
  print(
    "| task | algo | worlds | device | env graph | update | matmul | rows | networks | critic | horizon | trained states/epoch"
    " (design) | minibatch steps/epoch | rollout s/epoch | update s/epoch | end_epoch + log s/epoch |"
    " steps/s (rollout) | steps/s (train) | 50 M run (min) | timed-epoch events |"
    "\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
  )
  variants = itertools.product(modes, args.matmul, args.rows, networks_variants, critic_variants)
  for mode, precision, rows, networks, critic in variants:
    torch.set_float32_matmul_precision("high" if precision == "bf16" else precision)
    cfg = PPOConfig(
      **ppo_args,
      cuda_graphs=mode == "graphs",
      pack_rows=rows == "packed",
      bf16_autocast=precision == "bf16",
      compile=networks == "compiled",
      critic_stream=critic == "side",
    )
    trainer.ppo = None  # the previous variant's learner (its graphs and compiled code) goes before the next is built
    gc.collect()
    if env.device.type == "cuda":
      torch.cuda.empty_cache()
    torch._dynamo.reset()
    torch.manual_seed(args.seed)
    trainer.ppo = make_learner(env, dataclasses.replace(trainer.cfg, ppo=cfg))
    # networks, optimisers, normalisers, env, waiting design states, RNG; a copy, since the optimisers adopt the
    # state's tensors (Optimizer.load_state_dict keeps tensors already on the device) and step them in place
    trainer.load_state_dict(copy.deepcopy(snapshot))
    variant = f"| {env_graph} | {mode} | {precision} | {rows} | {networks} | {critic} "
    row = f"| {args.task} | {args.algo} | {args.num_worlds} | {name} {variant}"
    measure(args, trainer.ppo, row)


def measure(args: argparse.Namespace, ppo: BodyGenPPO, row: str) -> None:
  """Time `args.epochs` epochs after `args.warmup`; prints one table row starting with `row`."""
  dev = ppo.env.device
  rollout = update = other = 0.0
  valid, design = [], []  # device counts of each timed epoch's batch, read after the timed epochs
  captures = capacity_changes = compiled = 0
  control_states = ppo.horizon * args.num_worlds  # the batch's first states are the rollout's, then the design ones
  for i in range(args.warmup + args.epochs):
    timed = i >= args.warmup
    if i == args.warmup:
      compiled = dynamo_graphs()
    graphs_before = len(ppo.graphs.graphs) if ppo.graphs is not None else 0
    capacity_before = ppo._capacity
    sync(dev)
    t0 = time.perf_counter()
    stats = ppo.collect()
    sync(dev)
    t1 = time.perf_counter()
    batch = ppo.build_batch()
    losses = ppo.update(batch)
    sync(dev)
    t2 = time.perf_counter()
    if timed:
      valid.append(batch.valid.sum())
      design.append(batch.valid[control_states:].sum())
    del batch
    sync(dev)
    t3 = time.perf_counter()
    losses.update(ppo.end_epoch())
    log_transfer(stats, losses)
    sync(dev)
    t4 = time.perf_counter()
    if timed:
      rollout += t1 - t0
      update += t2 - t1
      other += t4 - t3
      changed = ppo._capacity != capacity_before  # set once per update, before its first minibatch step
      capacity_changes += changed and capacity_before is not None
      if ppo.graphs is not None:  # a capacity change cleared the graphs before this epoch's steps captured anew
        captures += len(ppo.graphs.graphs) - (0 if changed else graphs_before)
  compiled = dynamo_graphs() - compiled
  valid_states = torch.stack(valid).double().mean().item()
  design_states = torch.stack(design).double().mean().item()
  steps_per_epoch = args.passes * torch.stack(valid).div(args.minibatch, rounding_mode="floor").double().mean().item()
  events = [(captures, "graph captures"), (capacity_changes, "capacity changes"), (compiled, "graphs compiled")]
  events = ", ".join(f"{n} {what}" for n, what in events if n) or "-"
  steps = ppo.horizon * args.num_worlds * args.epochs
  total = rollout + update + other
  run_min = args.interactions / (steps / total) / 60
  e = args.epochs
  print(
    f"{row}| {ppo.horizon} | {valid_states:,.0f} ({design_states:,.0f}) | {steps_per_epoch:,.0f} | {rollout / e:.3f} | "
    f"{update / e:.3f} | {other / e:.3f} | {steps / rollout:,.0f} | {steps / total:,.0f} | {run_min:.1f} | {events} |",
    flush=True,
  )


if __name__ == "__main__":
  main()
