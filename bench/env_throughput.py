"""Benchmark: `CoDesignEnv` throughput against raw mujoco_warp physics and CPU MuJoCo on all host cores.

For each task and world count N, on one device, it measures:
  1. env step ms: `CoDesignEnv.step` of all N worlds under random actions (topology classes uniform in
     {0, 1, 2}, attribute deltas 0.3 * U[-1, 1], controls U[-1, 1]; a few action sets pre-generated on
     the device and cycled), after a warm-up that captures the graphs and lets terminating episodes
     de-synchronise the worlds' stages. Also env world-steps/s = N / step time and the fraction of
     worlds in the control stage during the timed window. `--step-graph` replays the whole env step from
     one CUDA graph (the "graph" column says step), else only its physics substeps (physics).
  2. raw physics ms: frame_skip `mujoco_warp.step` calls of the same env's model/data (a CUDA graph on
     CUDA), and env/raw = env step ms / raw physics ms. Each raw step first copies into `Data.ctrl` the
     controls the env wrote for one of the action sets (recorded in untimed env steps; the copy is timed),
     so the physics runs under the same changing controls as in the env: under a constant control the
     warm-started solver converges in fewer iterations (on the CPU device, 64 Crawler worlds: 1.72 mean
     solver iterations per substep against 1.99 in the env, and 1.96 with the replayed controls).
  3. CPU MuJoCo steps/s: native MJCFs of the env's first `--cpu-designs` worlds (`export_mjcf`), stepped
     with `mujoco.mj_step` (frame_skip per env step, random controls in [-1, 1], reset every
     max_control_steps) in a 'spawn' Pool of os.cpu_count() processes for `--cpu-seconds`; the aggregate
     env steps/s of all cores, and GPU/CPU = env world-steps/s / CPU MuJoCo steps/s.

Command used for BENCHMARKS.md:
  python bench/env_throughput.py --tasks crawler walker-hard --num-worlds 1024 4096 8192
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # hide Warp's init banner and per-module load lines

import mujoco_warp as mjw  # noqa: E402

from gecode_warp.devices import default_device, simulation_device  # noqa: E402
from gecode_warp.env import STAGE_CONTROL, CoDesignEnv, EnvActions  # noqa: E402
from gecode_warp.export import export_mjcf  # noqa: E402

NUM_ACTION_SETS = 8
ATTRIBUTE_SCALE = 0.3
_barrier = None  # set in each CPU worker by `_init_worker`


def sync(cuda: bool) -> None:
  """Wait for all Warp and torch work on the device."""
  wp.synchronize()
  if cuda:
    torch.cuda.synchronize()


def random_actions(env: CoDesignEnv, gen: torch.Generator) -> EnvActions:
  n, L, dev = env.num_worlds, env.num_limbs, env.device
  return EnvActions(
    topology=torch.randint(0, 3, (n, L), generator=gen, device=dev),
    attributes=ATTRIBUTE_SCALE * (2.0 * torch.rand(n, L, 5, generator=gen, device=dev) - 1.0),
    control=2.0 * torch.rand(n, L, generator=gen, device=dev) - 1.0,
  )


def env_controls(env: CoDesignEnv, actions: list[EnvActions], cuda: bool) -> list[wp.array]:
  """The motor controls ([N, nu] `Data.ctrl`) the env writes under each action set, one untimed env step each."""
  controls = []
  for a in actions:
    env.step(a)
    sync(cuda)
    controls.append(wp.clone(env.sim.data.ctrl))
  return controls


def raw_physics(env: CoDesignEnv, controls: list[wp.array], cuda: bool):
  """`run(i)`: controls[i % len] into `Data.ctrl`, then frame_skip `mujoco_warp.step` calls (one CUDA graph on CUDA),
  all on Warp's stream of the env's device."""
  m, d, frame_skip = env.sim.model, env.sim.data, env.spec.frame_skip
  graph = None
  if cuda:
    with wp.ScopedDevice(env.sim.wp_device), wp.ScopedCapture() as capture:
      for _ in range(frame_skip):
        mjw.step(m, d)
    graph = capture.graph

  def run(i: int) -> None:
    with wp.ScopedDevice(env.sim.wp_device):
      wp.copy(d.ctrl, controls[i % len(controls)])
      if graph is not None:
        wp.capture_launch(graph)
        return
      for _ in range(frame_skip):
        mjw.step(m, d)

  return run


def _init_worker(barrier) -> None:
  global _barrier
  _barrier = barrier  # the Pool's shared start barrier


def cpu_worker(job: tuple) -> tuple[int, float]:
  """Step native models of `xmls` round-robin for `seconds` of wall time; returns (env steps, seconds)."""
  xmls, frame_skip, seconds, reset_every, seed = job
  rng = np.random.default_rng(seed)
  models = [mujoco.MjModel.from_xml_string(x) for x in xmls]
  datas = [mujoco.MjData(m) for m in models]
  ctrls = [rng.uniform(-1.0, 1.0, (NUM_ACTION_SETS, m.nu)) for m in models]
  _barrier.wait(timeout=600)  # every process starts its clock once all have compiled their models
  rounds, t0 = 0, time.perf_counter()
  while (elapsed := time.perf_counter() - t0) < seconds:
    for m, d, c in zip(models, datas, ctrls, strict=True):
      if rounds and rounds % reset_every == 0:
        mujoco.mj_resetData(m, d)
      d.ctrl[:] = c[rounds % NUM_ACTION_SETS]
      for _ in range(frame_skip):
        mujoco.mj_step(m, d)
    rounds += 1
  return rounds * len(models), elapsed


def cpu_baseline(env: CoDesignEnv, num_designs: int, seconds: float, seed: int) -> tuple[float, int]:
  """Aggregate CPU MuJoCo env steps/s of the env's first designs on all host cores; (steps/s, processes)."""
  xmls = [export_mjcf(env.space, env.design, w) for w in range(min(num_designs, env.num_worlds))]
  procs = os.cpu_count() or 1
  shares = [[] for _ in range(procs)]
  for i in range(max(len(xmls), procs)):  # every process gets at least one design
    shares[i % procs].append(xmls[i % len(xmls)])
  spec = env.spec
  jobs = [(s, spec.frame_skip, seconds, spec.max_control_steps, seed + p) for p, s in enumerate(shares)]
  ctx = mp.get_context("spawn")
  with ctx.Pool(procs, initializer=_init_worker, initargs=(ctx.Barrier(procs),)) as pool:
    results = pool.map(cpu_worker, jobs, chunksize=1)
  return sum(steps / elapsed for steps, elapsed in results), procs


def bench_config(task: str, num_worlds: int, device: torch.device, args: argparse.Namespace, cuda: bool) -> dict:
  """All measurements for one task and world count; returns the raw numbers."""
  log = lambda msg: print(f"[env_throughput] {task} N={num_worlds}: {msg}", file=sys.stderr, flush=True)  # noqa: E731
  t_start = time.perf_counter()
  gen = torch.Generator(device=device).manual_seed(args.seed)
  env = CoDesignEnv(task, num_worlds, device, seed=args.seed, step_graph=args.step_graph)
  actions = [random_actions(env, gen) for _ in range(NUM_ACTION_SETS)]
  env.reset()
  for i in range(args.warmup):
    env.step(actions[i % NUM_ACTION_SETS])
  sync(cuda)
  log(f"env built and warmed up ({args.warmup} steps, {time.perf_counter() - t_start:.1f} s)")
  in_control = torch.zeros(num_worlds, dtype=torch.int64, device=device)
  sync(cuda)
  t0 = time.perf_counter()
  for i in range(args.steps):
    in_control += env.stage == STAGE_CONTROL  # the stage each world's step runs in
    env.step(actions[i % NUM_ACTION_SETS])
  sync(cuda)
  env_ms = (time.perf_counter() - t0) * 1e3 / args.steps
  control_fraction = in_control.sum().item() / (num_worlds * args.steps)
  log(f"env step {env_ms:.3f} ms, control fraction {control_fraction:.3f}")
  physics = raw_physics(env, env_controls(env, actions, cuda), cuda)
  physics(0)
  sync(cuda)
  t0 = time.perf_counter()
  for i in range(args.steps):
    physics(i)
  sync(cuda)
  raw_ms = (time.perf_counter() - t0) * 1e3 / args.steps
  log(f"raw physics ({env.spec.frame_skip} substeps) {raw_ms:.3f} ms, env/raw {env_ms / raw_ms:.3f}")
  cpu_rate, procs = cpu_baseline(env, args.cpu_designs, args.cpu_seconds, args.seed)
  world_rate = num_worlds / (env_ms * 1e-3)
  log(f"CPU MuJoCo {cpu_rate:,.0f} steps/s on {procs} processes ({time.perf_counter() - t_start:.1f} s in all)")
  return dict(
    task=task,
    num_worlds=num_worlds,
    device=torch.cuda.get_device_name(device) if cuda else "cpu",
    graph=env.graph_mode or "-",
    env_step_ms=env_ms,
    env_world_steps_per_s=world_rate,
    control_fraction=control_fraction,
    raw_physics_ms=raw_ms,
    env_over_raw=env_ms / raw_ms,
    cpu_mujoco_steps_per_s=cpu_rate,
    cpu_processes=procs,
    cpu_designs=min(args.cpu_designs, num_worlds),
    gpu_over_cpu=world_rate / cpu_rate,
    frame_skip=env.spec.frame_skip,
    warmup_steps=args.warmup,
    timed_steps=args.steps,
    qpos_finite=bool(torch.isfinite(env.qpos).all()),
  )


def markdown_table(rows: list[dict]) -> str:
  """The results as a markdown table."""
  head = ["task", "worlds", "device", "graph", "env step ms", "env world-steps/s", "control fraction", "raw physics ms"]
  head += ["env/raw", "CPU MuJoCo steps/s (cores)", "GPU/CPU"]
  lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
  for r in rows:
    cells = [r["task"], str(r["num_worlds"]), r["device"], r["graph"], f"{r['env_step_ms']:.3f}"]
    cells += [f"{r['env_world_steps_per_s']:,.0f}", f"{r['control_fraction']:.3f}", f"{r['raw_physics_ms']:.3f}"]
    cells += [f"{r['env_over_raw']:.3f}", f"{r['cpu_mujoco_steps_per_s']:,.0f} ({r['cpu_processes']})"]
    cells.append(f"{r['gpu_over_cpu']:.2f}")
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def main() -> None:
  device = default_device()
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--tasks", nargs="+", default=["crawler", "walker-hard"])
  p.add_argument("--num-worlds", nargs="+", type=int, default=[1024, 4096, 8192])
  p.add_argument("--device", default=device, help=f"torch device (default {device})")
  p.add_argument("--steps", type=int, default=None, help="timed env steps (default 200 on CUDA, 10 on CPU)")
  p.add_argument("--warmup", type=int, default=None, help="warm-up env steps (default 100 on CUDA, 30 on CPU)")
  p.add_argument("--cpu-designs", type=int, default=64, help="env worlds exported for the CPU MuJoCo baseline")
  p.add_argument("--cpu-seconds", type=float, default=3.0, help="wall time of the CPU MuJoCo baseline")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--step-graph", action="store_true", help="replay the whole env step from one CUDA graph")
  p.add_argument("--out", type=Path, default=None, help="directory for env_throughput.md and env_throughput.json")
  args = p.parse_args()
  device = simulation_device(args.device)
  cuda = device.type == "cuda"
  args.steps = args.steps or (200 if cuda else 10)
  args.warmup = max(30, args.warmup or (100 if cuda else 30))
  rows = [bench_config(task, n, device, args, cuda) for task in args.tasks for n in args.num_worlds]
  table = markdown_table(rows)
  print(table)
  if args.out is not None:
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env_throughput.md").write_text(table + "\n")
    versions = dict(torch=torch.__version__, warp=wp.__version__, mujoco=mujoco.__version__)
    meta = dict(argv=sys.argv, **versions, mujoco_warp=getattr(mjw, "__version__", "?"), cpu_count=os.cpu_count())
    (args.out / "env_throughput.json").write_text(json.dumps(dict(meta=meta, results=rows), indent=2) + "\n")


if __name__ == "__main__":
  main()
