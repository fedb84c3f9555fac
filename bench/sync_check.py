"""Proof that `CoDesignEnv.step` issues no host synchronisation (CUDA only).

Warms the env up (compiles kernels, captures the physics graph or, with --step-graph, the whole-step graph), then runs
`--steps` env steps with random actions under `torch.cuda.set_sync_debug_mode("error")`, which
raises on any synchronising torch call (`.item()`, `nonzero`, device-to-host copies, ...), while counting calls of
Warp's host synchronisations (`wp.synchronize*`, which torch cannot see).

    python bench/sync_check.py --tasks crawler walker-hard terraincrosser stepper --num-worlds 4096
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from arg_checks import require_at_least  # noqa: E402
from env_throughput import MIN_WARMUP, MIN_WARMUP_STEP_GRAPH, random_actions  # noqa: E402  (bench/ is on the path)

from gecode_warp.env import CoDesignEnv  # noqa: E402
from gecode_warp.tasks import TASK_NAMES  # noqa: E402

_WARP_SYNCS = ("synchronize", "synchronize_device", "synchronize_stream", "synchronize_event")


@contextlib.contextmanager
def counting_warp_syncs(calls: list[str]):
  """Append the name of every Warp host synchronisation made inside the block to `calls` (the calls still run)."""
  originals = {name: getattr(wp, name) for name in _WARP_SYNCS}

  def counted(name):
    def call(*args, **kwargs):
      calls.append(name)
      return originals[name](*args, **kwargs)

    return call

  for name in _WARP_SYNCS:
    setattr(wp, name, counted(name))
  try:
    yield
  finally:
    for name, fn in originals.items():
      setattr(wp, name, fn)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=["crawler", "walker-hard"])
  parser.add_argument("--num-worlds", type=int, default=4096)
  parser.add_argument("--warmup", type=int, default=20)
  parser.add_argument("--steps", type=int, default=300)
  parser.add_argument("--step-graph", action="store_true", help="replay the whole env step from one CUDA graph")
  args = parser.parse_args()
  require_at_least(parser, args, num_worlds=1, steps=1)
  min_warmup = MIN_WARMUP_STEP_GRAPH if args.step_graph else MIN_WARMUP
  if args.warmup < min_warmup:
    parser.error(
      f"--warmup {args.warmup} is too small: it must be at least {min_warmup} (kernel loading and graph capture)"
    )
  if not torch.cuda.is_available():
    sys.exit("sync_check needs CUDA")
  rows = []
  for task in args.tasks:
    env = CoDesignEnv(task, args.num_worlds, device="cuda", step_graph=args.step_graph)
    g = torch.Generator(device=env.device).manual_seed(0)
    pool = [random_actions(env, g) for _ in range(8)]
    env.reset()
    for k in range(args.warmup):
      env.step(pool[k % len(pool)])
    torch.cuda.synchronize()
    done = torch.zeros((), device=env.device)
    status, warp_syncs = "ok", []
    t0 = time.perf_counter()
    try:
      torch.cuda.set_sync_debug_mode("error")
      with counting_warp_syncs(warp_syncs):
        for k in range(args.steps):
          _, _, terminated, truncated, _ = env.step(pool[k % len(pool)])
          done += (terminated | truncated).sum()
    except RuntimeError as exc:
      status = f"SYNC: {str(exc).splitlines()[0]}"
    finally:
      torch.cuda.set_sync_debug_mode("default")
    torch.cuda.synchronize()
    elapsed = time.perf_counter() - t0
    if warp_syncs and status == "ok":
      status = f"SYNC: {len(warp_syncs)} Warp host synchronisations"
    row = (task, args.num_worlds, torch.cuda.get_device_name(), status, len(warp_syncs), int(done.item()), elapsed)
    rows.append(row)
    print(f"{task}: {status}", file=sys.stderr, flush=True)
  print(
    "| task | worlds | device | sync check | Warp syncs | episodes ended | seconds |\n|---|---|---|---|---|---|---|"
  )
  for task, n, dev, status, syncs, ended, sec in rows:
    print(f"| {task} | {n} | {dev} | {status} | {syncs} | {ended} | {sec:.2f} |")


if __name__ == "__main__":
  main()
