"""Benchmark: physics step vs design commit cost of the padded superset model.

For each task and world count N, on one device, it measures:
  1. physics_step_ms: one `mujoco_warp.step` of all N worlds (random valid designs in every world,
     random controls in [-1, 1]); on CUDA the step is captured in a CUDA graph and replayed. Also
     world-steps/s = N / step time.
  2. commit_ms(k): the env's masked `SupersetModel.commit(state, mask)` with k = 16, 64, 256 random
     worlds set in the [N] mask (median of repeats; k > N is skipped). Its launches have sizes fixed
     by N, so k should not matter.
  3. full_set_const_ms: `mujoco_warp.set_const` on the whole N-world model, what the commit replaces.

Command used for BENCHMARKS.md:
  python bench/design_commit.py --tasks crawler walker-hard --num-worlds 1024 4096 8192 --out bench/results
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # hide Warp's init banner and per-module load lines

import mujoco_warp as mjw  # noqa: E402
from arg_checks import require_at_least  # noqa: E402

from gecode_warp import DesignSpace  # noqa: E402
from gecode_warp.devices import default_device, simulation_device  # noqa: E402
from gecode_warp.superset import SupersetModel  # noqa: E402
from gecode_warp.tasks import TASK_NAMES  # noqa: E402

COMMIT_SIZES = (16, 64, 256)
WARMUP_STEPS = 3


def sync(cuda: bool) -> None:
  """Wait for all Warp and torch work on the device."""
  wp.synchronize()
  if cuda:
    torch.cuda.synchronize()


def median_ms(fn, repeats: int, cuda: bool) -> float:
  """Median wall time of `fn()` in ms over `repeats` calls, after one warm-up call."""
  fn()
  times = []
  for _ in range(repeats):
    sync(cuda)
    t0 = time.perf_counter()
    fn()
    sync(cuda)
    times.append((time.perf_counter() - t0) * 1e3)
  return statistics.median(times)


def bench_config(
  task: str, num_worlds: int, device: torch.device, repeats: int, commit_repeats: int, seed: int
) -> dict:
  """All measurements for one task and world count; returns the raw numbers."""
  cuda = device.type == "cuda"
  gen = torch.Generator(device=device).manual_seed(seed)
  space = DesignSpace(task, device=device)
  sm = SupersetModel(space, num_worlds)
  state = space.random(num_worlds, gen)
  sm.write(state, torch.arange(num_worlds, device=device), check=False)
  ctrl = wp.to_torch(sm.data.ctrl)
  ctrl.copy_(2.0 * torch.rand(ctrl.shape, generator=gen, device=device, dtype=ctrl.dtype) - 1.0)
  with wp.ScopedDevice(sm.wp_device):
    for _ in range(WARMUP_STEPS):
      mjw.step(sm.model, sm.data)
    sync(cuda)
    if cuda:
      with wp.ScopedCapture() as capture:
        mjw.step(sm.model, sm.data)
      step = lambda: wp.capture_launch(capture.graph)  # noqa: E731
      step()
    else:
      step = lambda: mjw.step(sm.model, sm.data)  # noqa: E731
    sync(cuda)
    t0 = time.perf_counter()
    for _ in range(repeats):
      step()
    sync(cuda)
    step_ms = (time.perf_counter() - t0) * 1e3 / repeats
    finite = bool(torch.isfinite(wp.to_torch(sm.data.qpos)).all())
    commit = {}
    for k in COMMIT_SIZES:
      if k > num_worlds:
        commit[k] = None
        continue
      mask = torch.zeros(num_worlds, dtype=torch.bool, device=device)
      mask[torch.randperm(num_worlds, generator=gen, device=device)[:k]] = True
      commit[k] = median_ms(lambda m=mask: sm.commit(state, m), commit_repeats, cuda)
    full_ms = median_ms(lambda: mjw.set_const(sm.model, sm.data), commit_repeats, cuda)
  return dict(
    task=task,
    num_worlds=num_worlds,
    device=device_name(device),
    physics_step_ms=step_ms,
    world_steps_per_s=num_worlds / (step_ms * 1e-3),
    commit_ms={str(k): v for k, v in commit.items()},
    full_set_const_ms=full_ms,
    step_repeats=repeats,
    commit_repeats=commit_repeats,
    qpos_finite=finite,
  )


def device_name(device: torch.device) -> str:
  return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def fmt(value: float | None, digits: int = 3) -> str:
  return "-" if value is None else f"{value:.{digits}f}"


def markdown_table(rows: list[dict]) -> str:
  """The results as a markdown table."""
  head = ["task", "worlds", "device", "physics step ms", "world-steps/s"]
  head += [f"commit {k} ms" for k in COMMIT_SIZES] + ["full set_const ms"]
  lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
  for r in rows:
    cells = [r["task"], str(r["num_worlds"]), r["device"], fmt(r["physics_step_ms"]), f"{r['world_steps_per_s']:,.0f}"]
    cells += [fmt(r["commit_ms"][str(k)]) for k in COMMIT_SIZES] + [fmt(r["full_set_const_ms"])]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def main() -> None:
  device = default_device()
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=["crawler", "walker-hard"])
  p.add_argument("--num-worlds", nargs="+", type=int, default=[1024, 4096, 8192])
  p.add_argument("--device", default=device, help=f"torch device (default {device})")
  p.add_argument("--repeats", type=int, default=None, help="timed physics steps (default 100 on CUDA, 5 on CPU)")
  p.add_argument("--commit-repeats", type=int, default=None, help="commit/set_const repeats (default 10 / 3)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", type=Path, default=None, help="directory for design_commit.md and design_commit.json")
  args = p.parse_args()
  require_at_least(p, args, num_worlds=1, repeats=1, commit_repeats=1)
  device = simulation_device(args.device)
  cuda = device.type == "cuda"
  repeats = args.repeats if args.repeats is not None else (100 if cuda else 5)
  commit_repeats = args.commit_repeats if args.commit_repeats is not None else (10 if cuda else 3)
  rows = []
  for task in args.tasks:
    for n in args.num_worlds:
      t0 = time.perf_counter()
      r = bench_config(task, n, device, repeats, commit_repeats, args.seed)
      rows.append(r)
      print(
        f"[design_commit] {task} N={n} {r['device']}: step {r['physics_step_ms']:.3f} ms, commit "
        f"{', '.join(f'{k}={fmt(v)}' for k, v in r['commit_ms'].items())} ms, full set_const "
        f"{r['full_set_const_ms']:.3f} ms ({time.perf_counter() - t0:.1f} s)",
        file=sys.stderr,
        flush=True,
      )
  table = markdown_table(rows)
  print(table)
  if args.out is not None:
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "design_commit.md").write_text(table + "\n")
    meta = dict(argv=sys.argv, torch=torch.__version__, warp=wp.__version__)
    (args.out / "design_commit.json").write_text(json.dumps(dict(meta=meta, results=rows), indent=2) + "\n")


if __name__ == "__main__":
  main()
