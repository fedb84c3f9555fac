"""Benchmark: `CoDesignEnv` throughput against raw mujoco_warp physics and CPU MuJoCo on all host cores.

For each task and world count N, on one device, it measures:
  1. env step ms: `CoDesignEnv.step` of all N worlds under random actions (topology classes uniform in
     {0, 1, 2}, attribute deltas 0.3 * U[-1, 1], controls U[-1, 1]; a few action sets pre-generated on
     the device and cycled), timed over `--steps` steps after `--warmup` steps that capture the graphs and let
     terminating episodes de-synchronise the worlds' stages. Nothing but `env.step` runs in the timed loop. Also env
     world-steps/s = N / step time. `--step-graph` replays the whole env step from one CUDA graph (the "graph" column
     says step), else only its physics substeps (physics).
  2. raw physics ms: frame_skip `mujoco_warp.step` calls (one CUDA graph on CUDA) of the env's model and data that
     replay, step by step, the physics the env ran in the timed window, and env/raw = env step ms / raw physics ms.
     The env's state is snapshotted (`state_dict`) before the timed loop; after it, the env is reloaded from that
     snapshot and re-runs the same steps with the same actions in an untimed recording pass, which keeps, for every
     step, the state the step's physics starts from: qpos, qvel, qacc_warmstart (the solver's warm start) and act
     (none in these tasks) as the step begins (`_step` changes none of them before `_physics`), the ctrl the step
     wrote, and the model rows of the worlds whose design the step committed. The raw loop then, for each step,
     copies that state into `Data` and the model rows as of that step (outside the timed region), and times only the
     substeps: CUDA events around each step's graph launch, summed (perf_counter around the substeps on the CPU). So
     design-stage worlds start every raw step at rest 100 m up like in the env, terminated worlds restart from their
     reset, and every world runs under the design it had at that step. The recording pass is a re-run, so it is the
     timed window itself only where the physics is deterministic (the CPU device); mujoco_warp on CUDA sums contacts
     through atomics, so there it is a statistically equal window from the same snapshot (the log gives the share of
     worlds that end both passes in the same stage). The log also checks the replay: after each raw step, qpos and
     qvel of the worlds the env left untouched after its physics (control stage, not done) against the recorded
     next-step state (0 on the CPU; last-bit atomics noise on CUDA). The control fraction is the share of worlds in
     the control stage over the recorded window's steps.
  3. CPU MuJoCo steps/s: native MJCFs (`export_mjcf`) of committed designs, stepped with `mujoco.mj_step`
     (frame_skip per env step, random controls in [-1, 1], reset every max_control_steps) in a 'spawn' Pool of
     os.cpu_count() processes for `--cpu-seconds`; the aggregate env steps/s of all cores, and GPU/CPU = env
     world-steps/s / CPU MuJoCo steps/s. The designs are the first `--cpu-designs` worlds (by index) in the control
     stage at the end of the task's first `--num-worlds` row, exported and measured once per task and shared by all
     of its rows, so the GPU/CPU column compares rows against one CPU figure (the table's caption names them).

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
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # hide Warp's init banner and per-module load lines

import mujoco_warp as mjw  # noqa: E402
from arg_checks import require_at_least  # noqa: E402

from gecode_warp.devices import default_device, simulation_device  # noqa: E402
from gecode_warp.env import _EAGER_STEPS, STAGE_CONTROL, CoDesignEnv, EnvActions  # noqa: E402
from gecode_warp.export import export_mjcf  # noqa: E402
from gecode_warp.superset import DERIVED_FIELDS, DESIGN_FIELDS  # noqa: E402
from gecode_warp.tasks import TASK_NAMES  # noqa: E402

NUM_ACTION_SETS = 8
ATTRIBUTE_SCALE = 0.3
MIN_WARMUP = 1
"""Warm-up steps always needed: the first step loads the Warp kernels and captures the physics graph."""
MIN_WARMUP_STEP_GRAPH = _EAGER_STEPS + 1
"""Warm-up steps needed with `--step-graph` on CUDA: the env's eager steps, then the step that captures the graph."""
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


def physics_state(env: CoDesignEnv) -> dict[str, torch.Tensor]:
  """Live torch views of the `Data` fields a physics step starts from besides ctrl (mujoco_warp recomputes the
  rest; the env never writes qfrc_applied, xfrc_applied or mocap poses)."""
  d = env.sim.data
  names = ("qpos", "qvel", "qacc_warmstart") + (("act",) if env.sim.mjm.na else ())
  return {name: wp.to_torch(getattr(d, name)) for name in names}


def model_rows(env: CoDesignEnv) -> dict[str, torch.Tensor]:
  """Live torch views of the per-world model fields that a design commit writes."""
  rows = {f: env.sim.view(f) for f in DESIGN_FIELDS + DERIVED_FIELDS}
  rows["geom_active"] = env.sim.geom_active
  return rows


@dataclass
class Recording:
  """What the physics of each of `steps` env steps started from (see the module docstring)."""

  model0: dict[str, torch.Tensor]  # per-world model rows before the first step
  pre: list[dict[str, torch.Tensor]] = field(default_factory=list)  # physics_state as each step began (steps + 1)
  ctrl: list[torch.Tensor] = field(default_factory=list)  # [N, nu] the ctrl each step wrote
  control: list[torch.Tensor] = field(default_factory=list)  # [N] bool, in the control stage as the step began
  done: list[torch.Tensor] = field(default_factory=list)  # [N] bool, the step ended the world's episode
  commits: list[tuple[torch.Tensor, dict[str, torch.Tensor]]] = field(default_factory=list)  # (worlds, new rows)

  @property
  def steps(self) -> int:
    return len(self.ctrl)

  def control_fraction(self) -> float:
    return torch.stack(self.control).float().mean().item()


def record_window(
  env: CoDesignEnv, actions: list[EnvActions], steps: int, start: dict, cuda: bool
) -> tuple[Recording, torch.Tensor]:
  """Reload `start` (an `env.state_dict()`), re-run `steps` env steps with `actions[i % len]` (untimed, host syncs
  allowed) and record each step's physics inputs. Also returns the stage of every world after the last step."""
  env.load_state_dict(start)
  state, model = physics_state(env), model_rows(env)
  rec = Recording(model0={k: v.clone() for k, v in model.items()})
  for i in range(steps):
    rec.pre.append({k: v.clone() for k, v in state.items()})  # `_step` changes none of these before `_physics`
    rec.control.append(env.stage == STAGE_CONTROL)
    _, _, _, _, info = env.step(actions[i % len(actions)])
    rec.ctrl.append(env.ctrl.clone())  # written by the step before its physics; mujoco_warp only reads it
    rec.done.append(info["episode_done"].clone())
    worlds = torch.nonzero(info["design_committed"]).flatten()  # committed after the step's physics
    rec.commits.append((worlds, {k: v[worlds].clone() for k, v in model.items()}))
  rec.pre.append({k: v.clone() for k, v in state.items()})
  stage = env.stage.clone()
  sync(cuda)
  return rec, stage


class RawReplay:
  """frame_skip `mujoco_warp.step` calls of the env's model and data from the recorded state of each step.

  `run(around)` restores the first step's model rows, then for each step copies the recorded physics state and ctrl
  into `Data` (untimed), calls `around(substeps)` (which times or profiles `substeps()`, the physics alone), then
  checks the result against the recorded next state and writes the rows the step committed (untimed). All of it runs
  on one stream (a side stream on CUDA) shared by torch and Warp.
  """

  def __init__(self, env: CoDesignEnv, rec: Recording, cuda: bool, graph: bool):
    self.env, self.rec, self.cuda = env, rec, cuda
    self.state, self.model = physics_state(env), model_rows(env)
    self.stream = torch.cuda.Stream(env.device) if cuda else None
    self.max_error = torch.zeros((), device=env.device)
    self.checked = torch.zeros((), dtype=torch.int64, device=env.device)
    self._graph = None
    if cuda and graph:
      m, d = env.sim.model, env.sim.data
      with self._scope(), wp.ScopedCapture() as capture:
        for _ in range(env.spec.frame_skip):
          mjw.step(m, d)
      self._graph = capture.graph

  def _scope(self) -> ExitStack:
    stack = ExitStack()
    stack.enter_context(wp.ScopedDevice(self.env.sim.wp_device))
    if self.stream is not None:
      stack.enter_context(torch.cuda.stream(self.stream))
      stack.enter_context(wp.ScopedStream(wp.stream_from_torch(self.stream)))
    return stack

  def substeps(self) -> None:
    if self._graph is not None:
      wp.capture_launch(self._graph)
      return
    m, d = self.env.sim.model, self.env.sim.data
    for _ in range(self.env.spec.frame_skip):
      mjw.step(m, d)

  def run(self, around: Callable[[Callable[[], None]], None], steps: int | None = None) -> None:
    rec, env = self.rec, self.env
    sync(self.cuda)
    with self._scope():
      for k, v in self.model.items():
        v.copy_(rec.model0[k])
      self.max_error.zero_()
      self.checked.zero_()
      for i in range(rec.steps if steps is None else steps):
        for k, v in self.state.items():
          v.copy_(rec.pre[i][k])
        env.ctrl.copy_(rec.ctrl[i])
        around(self.substeps)
        # worlds the env did not touch after its physics (control stage, episode not done) hold its physics result
        kept = rec.control[i] & ~rec.done[i]
        for k in ("qpos", "qvel"):
          err = torch.where(kept[:, None], (self.state[k] - rec.pre[i + 1][k]).abs(), 0.0).amax()
          torch.maximum(self.max_error, err, out=self.max_error)
        self.checked += kept.sum()
        worlds, rows = rec.commits[i]
        for k, v in self.model.items():
          v.index_copy_(0, worlds, rows[k])
    sync(self.cuda)


def time_raw(replay: RawReplay, cuda: bool) -> float:
  """Mean ms per step of the replay's substeps alone (CUDA events per step, summed; perf_counter on the CPU)."""
  replay.run(lambda substeps: substeps(), steps=1)  # warm-up (kernels loaded, graph uploaded)
  if cuda:
    events: list[tuple[torch.cuda.Event, torch.cuda.Event]] = []

    def around(substeps):
      start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
      start.record()  # on the replay's stream (current inside `run`)
      substeps()
      end.record()
      events.append((start, end))

    replay.run(around)  # synchronises before and after
    total_ms = sum(start.elapsed_time(end) for start, end in events)
  else:
    total_s = 0.0

    def around(substeps):
      nonlocal total_s
      t0 = time.perf_counter()
      substeps()  # Warp CPU launches run to completion before returning
      total_s += time.perf_counter() - t0

    replay.run(around)
    total_ms = total_s * 1e3
  return total_ms / replay.rec.steps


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


def control_designs(env: CoDesignEnv, count: int) -> tuple[list[str], list[int]]:
  """MJCFs of the committed designs of the first `count` worlds in the control stage, and those worlds."""
  worlds = torch.nonzero(env.stage == STAGE_CONTROL).flatten()[:count].tolist()
  if not worlds:
    raise SystemExit(
      f"no {env.spec.name} world is in the control stage to export for the CPU baseline: use more --warmup or --steps"
    )
  return [export_mjcf(env.space, env.design, w) for w in worlds], worlds


def cpu_baseline(xmls: list[str], env: CoDesignEnv, seconds: float, seed: int) -> tuple[float, int]:
  """Aggregate CPU MuJoCo env steps/s of the designs `xmls` on all host cores; (steps/s, processes)."""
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


def bench_config(
  task: str, num_worlds: int, device: torch.device, args: argparse.Namespace, cuda: bool, cpu: dict
) -> dict:
  """All measurements for one task and world count; returns the raw numbers. `cpu` holds the task's CPU MuJoCo
  baseline, measured here if empty (the task's first row)."""
  log = lambda msg: print(f"[env_throughput] {task} N={num_worlds}: {msg}", file=sys.stderr, flush=True)  # noqa: E731
  t_start = time.perf_counter()
  gen = torch.Generator(device=device).manual_seed(args.seed)
  env = CoDesignEnv(task, num_worlds, device, seed=args.seed, step_graph=args.step_graph)
  actions = [random_actions(env, gen) for _ in range(NUM_ACTION_SETS)]
  env.reset()
  for i in range(args.warmup):
    env.step(actions[i % NUM_ACTION_SETS])
  sync(cuda)
  start = env.state_dict()  # the timed window's initial state, for the recording pass
  sync(cuda)
  log(f"env built and warmed up ({args.warmup} steps, {time.perf_counter() - t_start:.1f} s)")
  t0 = time.perf_counter()
  for i in range(args.steps):
    env.step(actions[i % NUM_ACTION_SETS])
  sync(cuda)
  env_ms = (time.perf_counter() - t0) * 1e3 / args.steps
  qpos_finite = bool(torch.isfinite(env.qpos).all())
  timed_stage = env.stage.clone()
  log(f"env step {env_ms:.3f} ms")
  rec, replay_stage = record_window(env, actions, args.steps, start, cuda)
  del start
  stage_agreement = (replay_stage == timed_stage).float().mean().item()
  control_fraction = rec.control_fraction()
  log(f"recorded {rec.steps} steps: control fraction {control_fraction:.3f}, stage agreement {stage_agreement:.3f}")
  replay = RawReplay(env, rec, cuda, graph=True)
  raw_ms = time_raw(replay, cuda)
  replay_error, replay_checked = replay.max_error.item(), int(replay.checked.item())
  log(
    f"raw physics ({env.spec.frame_skip} substeps) {raw_ms:.3f} ms, env/raw {env_ms / raw_ms:.3f}; replay max |dq|,"
    f" |dv| {replay_error:.3g} over {replay_checked} world-steps"
  )
  del replay, rec
  if not cpu:
    xmls, worlds = control_designs(env, args.cpu_designs)
    rate, procs = cpu_baseline(xmls, env, args.cpu_seconds, args.seed)
    cpu.update(rate=rate, procs=procs, worlds=worlds, from_num_worlds=num_worlds)
    log(f"CPU MuJoCo {rate:,.0f} steps/s on {procs} processes, {len(worlds)} control-stage designs")
  world_rate = num_worlds / (env_ms * 1e-3)
  log(f"{time.perf_counter() - t_start:.1f} s in all")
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
    replay_max_abs_error=replay_error,
    replay_checked_world_steps=replay_checked,
    replay_stage_agreement=stage_agreement,
    cpu_mujoco_steps_per_s=cpu["rate"],
    cpu_processes=cpu["procs"],
    cpu_designs=len(cpu["worlds"]),
    cpu_design_worlds=cpu["worlds"],
    cpu_designs_from_num_worlds=cpu["from_num_worlds"],
    gpu_over_cpu=world_rate / cpu["rate"],
    frame_skip=env.spec.frame_skip,
    warmup_steps=args.warmup,
    timed_steps=args.steps,
    qpos_finite=qpos_finite,
  )


def markdown_table(rows: list[dict]) -> str:
  """The results as a markdown table, with a caption naming the CPU baseline's designs."""
  head = ["task", "worlds", "device", "graph", "env step ms", "env world-steps/s", "control fraction", "raw physics ms"]
  head += ["env/raw", "CPU MuJoCo steps/s (cores)", "GPU/CPU"]
  lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
  for r in rows:
    cells = [r["task"], str(r["num_worlds"]), r["device"], r["graph"], f"{r['env_step_ms']:.3f}"]
    cells += [f"{r['env_world_steps_per_s']:,.0f}", f"{r['control_fraction']:.3f}", f"{r['raw_physics_ms']:.3f}"]
    cells += [f"{r['env_over_raw']:.3f}", f"{r['cpu_mujoco_steps_per_s']:,.0f} ({r['cpu_processes']})"]
    cells.append(f"{r['gpu_over_cpu']:.2f}")
    lines.append("| " + " | ".join(cells) + " |")
  captions = {
    r["task"]: f"{r['task']}: {r['cpu_designs']} designs, the first control-stage worlds of the {r['task']}"
    f" env of {r['cpu_designs_from_num_worlds']} worlds at the end of its window"
    for r in rows
  }
  lines.append("")
  lines.append("CPU MuJoCo (measured once per task, shared by its rows): " + "; ".join(captions.values()) + ".")
  return "\n".join(lines)


def main() -> None:
  device = default_device()
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=["crawler", "walker-hard"])
  p.add_argument("--num-worlds", nargs="+", type=int, default=[1024, 4096, 8192])
  p.add_argument("--device", default=device, help=f"torch device (default {device})")
  p.add_argument("--steps", type=int, default=None, help="timed env steps (default 200 on CUDA, 10 on CPU)")
  p.add_argument(
    "--warmup",
    type=int,
    default=None,
    help=f"warm-up env steps, used as given (default 100 on CUDA, 30 on CPU; at least {MIN_WARMUP}, and at least"
    f" {MIN_WARMUP_STEP_GRAPH} with --step-graph on CUDA, the steps that load kernels and capture the graphs)",
  )
  p.add_argument(
    "--cpu-designs",
    type=int,
    default=64,
    help="control-stage worlds exported for the CPU MuJoCo baseline (from each task's first --num-worlds row)",
  )
  p.add_argument("--cpu-seconds", type=float, default=3.0, help="wall time of the CPU MuJoCo baseline")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--step-graph", action="store_true", help="replay the whole env step from one CUDA graph")
  p.add_argument("--out", type=Path, default=None, help="directory for env_throughput.md and env_throughput.json")
  args = p.parse_args()
  device = simulation_device(args.device)
  cuda = device.type == "cuda"
  if args.steps is None:
    args.steps = 200 if cuda else 10
  require_at_least(p, args, num_worlds=1, steps=1, cpu_designs=1)
  if args.cpu_seconds <= 0:
    p.error(f"--cpu-seconds must be positive, got {args.cpu_seconds}")
  if args.warmup is None:
    args.warmup = 100 if cuda else 30
  min_warmup = MIN_WARMUP_STEP_GRAPH if cuda and args.step_graph else MIN_WARMUP
  if args.warmup < min_warmup:
    why = "the env's eager steps and the one that captures its step graph" if min_warmup > 1 else "kernel loading"
    p.error(f"--warmup {args.warmup} is too small: it must be at least {min_warmup} ({why})")
  cpu_by_task = {task: {} for task in args.tasks}
  rows = [bench_config(task, n, device, args, cuda, cpu_by_task[task]) for task in args.tasks for n in args.num_worlds]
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
