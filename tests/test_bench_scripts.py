"""The benchmark scripts of bench/ whose numbers BENCHMARKS.md reports: their arithmetic (ratios, rates, the 50 M-run
extrapolation, medians and minima, units), the steps they time, their tables' columns, the files they write and their
usage errors. Each script is imported from bench/ (on sys.path, as when it runs, for its imports of its siblings) and
driven through its `main()` or its functions with its clock (`time.perf_counter`) replaced by `Clock`, which only the
faked work moves, so that every timing, and every number derived from one, is known exactly."""

import dataclasses
import importlib
import itertools
import json
import os
import sys
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
import torch
import warp as wp
from test_codesign_table import table_cells
from torch.autograd import DeviceType
from torch.profiler import ProfilerActivity

from gecode_warp.design import DesignSpace
from gecode_warp.env import STAGE_CONTROL
from gecode_warp.export import export_mjcf
from gecode_warp.morphogene.rae import RAE, RAEConfig, save_encoder
from gecode_warp.ppo.bodygen import BodyGenPPO
from gecode_warp.ppo.gecode import GeCodePPO
from gecode_warp.superset import compile_slot_model
from gecode_warp.tasks import get_task

BENCH = Path(__file__).resolve().parents[1] / "bench"
CPU = torch.device("cpu")
TINY_MJCF = """<mujoco><worldbody><body><joint name="j" type="hinge"/><geom size="0.1"/></body></worldbody>
<actuator><motor joint="j"/></actuator></mujoco>"""


def bench(name: str):
  """The module of bench/`name`.py, imported with bench/ on sys.path as when the script runs."""
  if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))
  return importlib.import_module(name)


class Clock:
  """A script's `time` module whose `perf_counter()` stands still but for `advance`, which the faked work calls."""

  def __init__(self):
    self.now = 0.0

  def perf_counter(self) -> float:
    return self.now

  def advance(self, seconds: float) -> None:
    self.now += seconds


def run_main(module, monkeypatch, capsys, *argv) -> str:
  """`module.main()` with `sys.argv` = [its script, *argv]; its stdout."""
  monkeypatch.setattr(sys, "argv", [module.__file__, *map(str, argv)])
  module.main()
  return capsys.readouterr().out


def usage_error(module, heavy: str, monkeypatch, capsys, *argv) -> str:
  """The stderr of `module.main()` with `argv`, which must exit with argparse's usage status 2 before it calls
  `module.heavy` (replaced by a failure, so that accepted arguments do not start a benchmark)."""

  def unreachable(*args, **kwargs):
    raise AssertionError(f"{module.__name__} accepted {argv}")

  monkeypatch.setattr(module, heavy, unreachable)
  with pytest.raises(SystemExit) as exited:
    run_main(module, monkeypatch, capsys, *argv)
  assert exited.value.code == 2
  return capsys.readouterr().err


def counted_env(base: type, envs: list) -> type:
  """A subclass of the env class `base` whose instances count their steps (`steps`), keep their keyword arguments
  (`kwargs`) and append themselves to `envs`."""

  class CountedEnv(base):
    def __init__(self, *args, **kwargs):
      super().__init__(*args, **kwargs)
      self.steps, self.kwargs = 0, kwargs
      envs.append(self)

    def step(self, actions):
      self.steps += 1
      return super().step(actions)

  return CountedEnv


def table_lines(out: str) -> list[list[str]]:
  """The cells of the markdown table lines (those starting with `|`) of `out`."""
  return table_cells("\n".join(line for line in out.splitlines() if line.startswith("|")))


USAGE_ERRORS = [
  # rae_dataset: an empty data set has no classes to time
  ("rae_dataset", "MorphologyDataset", ["--designs", "0"], "--designs must be at least 1, got 0"),
  # env_throughput: timed steps, exported designs and the CPU seconds (the GPU/CPU ratio divides by them) must be
  # positive and the warm-up must load the kernels
  ("env_throughput", "bench_config", ["--steps", "0"], "--steps must be at least 1, got 0"),
  ("env_throughput", "bench_config", ["--cpu-designs", "0"], "--cpu-designs must be at least 1, got 0"),
  ("env_throughput", "bench_config", ["--cpu-seconds", "0"], "--cpu-seconds must be positive, got 0.0"),
  (
    "env_throughput",
    "bench_config",
    ["--warmup", "0"],
    "--warmup 0 is too small: it must be at least 1 (kernel loading)",
  ),
  # train_throughput: negative settle or warm-up epochs would shift the timed window; no timed epoch leaves nothing to
  # average, no interactions nothing to extrapolate to
  ("train_throughput", "Trainer", ["--settle", "-1"], "--settle must be at least 0, got -1"),
  ("train_throughput", "Trainer", ["--warmup", "-1"], "--warmup must be at least 0, got -1"),
  ("train_throughput", "Trainer", ["--epochs", "0"], "--epochs must be at least 1, got 0"),
  ("train_throughput", "Trainer", ["--interactions", "0"], "--interactions must be at least 1, got 0"),
  # update_profile: no collected epoch (no batch), no timed or profiled step (ms per step divides by them), a negative
  # warm-up or no kernel listed
  ("update_profile", "CoDesignEnv", ["--epochs", "0"], "--epochs must be at least 1, got 0"),
  ("update_profile", "CoDesignEnv", ["--steps", "0"], "--steps must be at least 1, got 0"),
  ("update_profile", "CoDesignEnv", ["--warmup", "-1"], "--warmup must be at least 0, got -1"),
  ("update_profile", "CoDesignEnv", ["--profile-steps", "0"], "--profile-steps must be at least 1, got 0"),
  ("update_profile", "CoDesignEnv", ["--top", "0"], "--top must be at least 1, got 0"),
  # design_commit: 0 repeats used to fall back to the default, negative ones to divide by them or take the median of
  # nothing
  ("design_commit", "bench_config", ["--repeats", "0"], "--repeats must be at least 1, got 0"),
  ("design_commit", "bench_config", ["--commit-repeats", "0"], "--commit-repeats must be at least 1, got 0"),
  ("design_commit", "bench_config", ["--commit-repeats", "-2"], "--commit-repeats must be at least 1, got -2"),
  # env_profile: no profiled step (the per-step times divide by them)
  ("env_profile", "profile_task", ["--steps", "0"], "--steps must be at least 1, got 0"),
  # every script: a world count below 1, an unknown task and a minibatch larger than the batch are usage errors, not
  # tracebacks of the env or PPOConfig
  ("env_throughput", "bench_config", ["--num-worlds", "4", "0"], "--num-worlds must be at least 1, got 0"),
  ("env_throughput", "bench_config", ["--tasks", "nope"], "argument --tasks: invalid choice: 'nope'"),
  ("train_throughput", "Trainer", ["--num-worlds", "0"], "--num-worlds must be at least 1, got 0"),
  ("train_throughput", "Trainer", ["--task", "nope"], "argument --task: invalid choice: 'nope'"),
  ("train_throughput", "Trainer", ["--passes", "0"], "--passes must be at least 1, got 0"),
  ("train_throughput", "Trainer", ["--batch", "40", "--minibatch", "64"], "--minibatch must be at most --batch (40)"),
  ("update_profile", "CoDesignEnv", ["--num-worlds", "0"], "--num-worlds must be at least 1, got 0"),
  ("update_profile", "CoDesignEnv", ["--task", "nope"], "argument --task: invalid choice: 'nope'"),
  ("update_profile", "CoDesignEnv", ["--batch", "40", "--minibatch", "64"], "--minibatch must be at most --batch (40)"),
  ("design_commit", "bench_config", ["--num-worlds", "0"], "--num-worlds must be at least 1, got 0"),
  ("design_commit", "bench_config", ["--tasks", "nope"], "argument --tasks: invalid choice: 'nope'"),
  ("env_profile", "profile_task", ["--num-worlds", "0"], "--num-worlds must be at least 1, got 0"),
  ("env_profile", "profile_task", ["--tasks", "nope"], "argument --tasks: invalid choice: 'nope'"),
  ("physics_capacity", "DesignSpace", ["--num-worlds", "0"], "--num-worlds must be at least 1, got 0"),
  ("physics_capacity", "DesignSpace", ["--tasks", "nope"], "argument --tasks: invalid choice: 'nope'"),
]


@pytest.mark.parametrize(("script", "heavy", "argv", "message"), USAGE_ERRORS)
def test_usage_errors(monkeypatch, capsys, script, heavy, argv, message):
  """Each script's counts that would crash, divide by zero or misreport (reasons in `USAGE_ERRORS`): usage errors that
  name the value, before `heavy` (the first costly call) runs."""
  assert message in usage_error(bench(script), heavy, monkeypatch, capsys, "--device", "cpu", *argv)


# ---------------------------------------------------------------------------------------------------- env_throughput


def test_env_throughput_arithmetic(tmp_path, monkeypatch, capsys):
  """Crawler (episodes truncated after 2 control steps, so the window holds a reset) at 4 and 2 worlds, 6 warm-up and
  9 timed steps: the design stage runs steps 0-5 and 8-13, so the window (steps 6-14) starts three steps in the
  control stage (6; 7, which ends the episode; 14): control fraction 3 / 9 = 0.333, and the replay checks the 4 (2)
  worlds of steps 6 and 14 (step 7's are done: 8 (4) world-steps), exactly (0 on the CPU), step 6 under the designs
  the window started with and step 14 under those committed at step 13. Each env step moves the clock 8 ms and each
  replayed step's substeps 2.5 ms (one untimed warm-up replay step first): env step 8.000 ms, 4 / 0.008 s = 500 (2:
  250) world-steps/s, raw physics 2.500 ms, env/raw 3.200. The CPU baseline (faked: 320 steps/s on 3 processes) is
  measured once, on the 4-world row's control-stage worlds (all 4 of the 6 asked for), exported with `export_mjcf`,
  for --cpu-seconds 0.25 and seed 3: GPU/CPU 500 / 320 = 1.56 and 250 / 320 = 0.78. --out gets the printed table and
  the JSON of the same numbers."""
  et = bench("env_throughput")
  clock = Clock()
  envs, env_kwargs, recordings, baselines, replayed = [], [], [], [], []

  class TimedEnv(et.CoDesignEnv):
    def __init__(self, task, num_worlds, device, **kwargs):
      env_kwargs.append(kwargs)
      super().__init__(dataclasses.replace(get_task(task), max_control_steps=2), num_worlds, device, **kwargs)
      envs.append(self)

    def step(self, actions):
      clock.advance(0.008)
      return super().step(actions)

  substeps, record = et.RawReplay.substeps, et.record_window

  def timed_substeps(replay):
    replayed.append(replay)
    clock.advance(0.0025)
    substeps(replay)

  def recorded(*args):
    rec, stage = record(*args)
    recordings.append(rec)
    return rec, stage

  def baseline(xmls, env, seconds, seed):
    baselines.append((xmls, env, seconds, seed))
    return 320.0, 3

  monkeypatch.setattr(et, "time", clock)
  monkeypatch.setattr(et, "CoDesignEnv", TimedEnv)
  monkeypatch.setattr(et.RawReplay, "substeps", timed_substeps)
  monkeypatch.setattr(et, "record_window", recorded)
  monkeypatch.setattr(et, "cpu_baseline", baseline)
  argv = ["--tasks", "crawler", "--num-worlds", 4, 2, "--device", "cpu", "--warmup", 6, "--steps", 9]
  out = run_main(
    et, monkeypatch, capsys, *argv, "--cpu-designs", 6, "--cpu-seconds", 0.25, "--seed", 3, "--out", tmp_path
  )
  cells = table_lines(out)
  assert cells[0] == [
    "task",
    "worlds",
    "device",
    "graph",
    "env step ms",
    "env world-steps/s",
    "control fraction",
    "raw physics ms",
    "env/raw",
    "CPU MuJoCo steps/s (cores)",
    "GPU/CPU",
  ]
  assert cells[2] == ["crawler", "4", "cpu", "-", "8.000", "500", "0.333", "2.500", "3.200", "320 (3)", "1.56"]
  assert cells[3] == ["crawler", "2", "cpu", "-", "8.000", "250", "0.333", "2.500", "3.200", "320 (3)", "0.78"]
  assert out.splitlines()[-1] == (
    "CPU MuJoCo (measured once per task, shared by its rows): crawler: 4 designs, the first control-stage worlds of"
    " the crawler env of 4 worlds at the end of its window."
  )
  assert env_kwargs == [{"seed": 3, "step_graph": False}] * 2
  assert [rec.steps for rec in recordings] == [9, 9]
  assert [torch.stack(rec.control).sum(1).tolist() for rec in recordings] == [
    [4, 4] + [0] * 6 + [4],
    [2, 2] + [0] * 6 + [2],
  ]
  assert [torch.stack(rec.done).sum(1).tolist() for rec in recordings] == [[0, 4] + [0] * 7, [0, 2] + [0] * 7]
  assert len(replayed) == 2 * (1 + 9)
  assert (envs[0].stage == STAGE_CONTROL).all()
  [(xmls, env, seconds, seed)] = baselines
  assert env is envs[0] and seconds == 0.25 and seed == 3
  assert xmls == [export_mjcf(env.space, env.design, w) for w in range(4)]
  assert (tmp_path / "env_throughput.md").read_text() == out
  saved = json.loads((tmp_path / "env_throughput.json").read_text())
  assert saved["meta"] == dict(
    argv=sys.argv,
    torch=torch.__version__,
    warp=wp.__version__,
    mujoco=mujoco.__version__,
    mujoco_warp=getattr(et.mjw, "__version__", "?"),
    cpu_count=os.cpu_count(),
  )
  for r, n in zip(saved["results"], (4, 2), strict=True):
    assert r == dict(
      task="crawler",
      num_worlds=n,
      device="cpu",
      graph="-",
      env_step_ms=pytest.approx(8.0),
      env_world_steps_per_s=pytest.approx(n / 0.008),
      control_fraction=pytest.approx(1 / 3),
      raw_physics_ms=pytest.approx(2.5),
      env_over_raw=pytest.approx(3.2),
      replay_max_abs_error=0.0,
      replay_checked_world_steps=2 * n,
      replay_stage_agreement=1.0,
      cpu_mujoco_steps_per_s=320.0,
      cpu_processes=3,
      cpu_designs=4,
      cpu_design_worlds=[0, 1, 2, 3],
      cpu_designs_from_num_worlds=4,
      gpu_over_cpu=pytest.approx(n / 0.008 / 320),
      frame_skip=get_task("crawler").frame_skip,
      warmup_steps=6,
      timed_steps=9,
      qpos_finite=True,
    )


def _throughput_row(task: str, num_worlds: int, cpu: dict) -> dict:
  """A `bench_config` result of made-up numbers for `markdown_table`."""
  return dict(
    task=task,
    num_worlds=num_worlds,
    device="cpu",
    graph="physics",
    env_step_ms=1.23456,
    env_world_steps_per_s=12345.6,
    control_fraction=0.5,
    raw_physics_ms=0.4321,
    env_over_raw=2.85714,
    cpu_mujoco_steps_per_s=98765.4,
    cpu_processes=16,
    cpu_designs=5,
    cpu_designs_from_num_worlds=cpu["from"],
    gpu_over_cpu=0.1249,
  )


@pytest.mark.parametrize(
  ("argv", "steps", "warmup"), [([], 10, 30), (["--steps", 2, "--warmup", 1, "--step-graph"], 2, 1)]
)
def test_env_throughput_rows(tmp_path, monkeypatch, capsys, argv, steps, warmup):
  """One `bench_config` per task and world count, task by task; on the CPU the steps default to 10 and the warm-up
  to 30, and --step-graph (CUDA only) leaves the CPU's least warm-up at 1. Each task's rows share one CPU-baseline dict,
  empty at its first row (which fills it), so the caption names each task's first world count. The table: ms to 3
  decimals, rates as thousands-separated integers, GPU/CPU to 2 decimals."""
  et = bench("env_throughput")
  calls = []

  def config(task, num_worlds, device, args, cuda, cpu):
    calls.append((task, num_worlds, device, args.steps, args.warmup, cuda, dict(cpu), cpu))
    cpu.setdefault("from", num_worlds)
    return _throughput_row(task, num_worlds, cpu)

  monkeypatch.setattr(et, "bench_config", config)
  out = run_main(et, monkeypatch, capsys, "--tasks", "crawler", "walker-hard", "--num-worlds", 8, 16, *argv)
  plan = [("crawler", 8), ("crawler", 16), ("walker-hard", 8), ("walker-hard", 16)]
  assert [c[:6] for c in calls] == [(t, n, CPU, steps, warmup, False) for t, n in plan]
  assert [c[6] for c in calls] == [{}, {"from": 8}, {}, {"from": 8}]
  assert calls[0][7] is calls[1][7] and calls[2][7] is calls[3][7] and calls[0][7] is not calls[2][7]
  cells = table_lines(out)
  assert len(cells) == 6 and [c[:2] for c in cells[2:]] == [[t, str(n)] for t, n in plan]
  assert cells[2][2:] == ["cpu", "physics", "1.235", "12,346", "0.500", "0.432", "2.857", "98,765 (16)", "0.12"]
  assert out.splitlines()[-1] == (
    "CPU MuJoCo (measured once per task, shared by its rows): crawler: 5 designs, the first control-stage worlds of"
    " the crawler env of 8 worlds at the end of its window; walker-hard: 5 designs, the first control-stage worlds of"
    " the walker-hard env of 8 worlds at the end of its window."
  )
  assert not (tmp_path / "env_throughput.md").exists()


def test_cpu_worker(monkeypatch):
  """Two models, frame_skip 2, every mj_step 1 ms of the fake clock: a round (one env step of each model) is 4 ms,
  so a 18 ms budget runs rounds 0-4 (16 ms < 18 ms), stopping at 20 ms: (5 rounds x 2 models = 10 env steps,
  0.020 s). Each model is reset once, at round 3 (every 3 rounds, not at round 0), and steps round r under row r % 8
  of its controls, drawn from the job's seed; the clock starts once the shared barrier (timeout 600 s; its wait, 1 s
  here, is not counted) is passed."""
  et = bench("env_throughput")
  clock, waits, resets, ctrls = Clock(), [], [], []

  def mj_step(m, d):
    ctrls.append((id(m), d.ctrl.copy()))
    clock.advance(0.001)

  fake = SimpleNamespace(
    MjModel=mujoco.MjModel, MjData=mujoco.MjData, mj_step=mj_step, mj_resetData=lambda m, d: resets.append(len(ctrls))
  )
  monkeypatch.setattr(et, "mujoco", fake)
  monkeypatch.setattr(et, "time", clock)

  def wait(timeout):
    waits.append(timeout)
    clock.advance(1.0)

  monkeypatch.setattr(et, "_barrier", SimpleNamespace(wait=wait))
  steps, elapsed = et.cpu_worker(([TINY_MJCF, TINY_MJCF], 2, 0.018, 3, 5))
  assert steps == 10 and elapsed == pytest.approx(0.020)
  assert waits == [600]
  assert resets == [12, 14]  # round 3: after 3 rounds of 2 models x 2 substeps
  rng = np.random.default_rng(5)
  rows = [rng.uniform(-1.0, 1.0, (8, 1)) for _ in range(2)]
  models = [m for m, _ in ctrls[:4:2]]
  for i, (m, ctrl) in enumerate(ctrls):
    r, k = i // 4, models.index(m)
    np.testing.assert_array_equal(ctrl, rows[k][r % 8])


@pytest.mark.parametrize(
  ("xmls", "shares", "expected"),
  [
    (["a", "b"], [["a"], ["b"], ["a"]], 366.6667),
    (["a", "b", "c", "d", "e"], [["a", "d"], ["b", "e"], ["c"]], 666.6667),
  ],
)
def test_cpu_baseline(monkeypatch, xmls, shares, expected):
  """On 3 cores the designs go round-robin to 3 'spawn' processes, each at least one: 2 designs make shares a | b | a,
  5 make a d | b e | c. Jobs carry the env's frame_skip (4), its episode length in control steps (1000, the reset
  period), the seconds and seed + process. The rate is the sum of each process's steps / its own seconds: workers
  reporting (100 steps per design, 0.5 s x (process + 1)) give 100 / 0.5 + 100 / 1.0 + 100 / 1.5 = 366.7 (2 designs)
  and 200 / 0.5 + 200 / 1.0 + 100 / 1.5 = 666.7 (5 designs)."""
  et = bench("env_throughput")
  pools, jobs = [], []

  class Pool:
    def __init__(self, procs, initializer, initargs):
      pools.append((procs, initargs))
      initializer(*initargs)

    def __enter__(self):
      return self

    def __exit__(self, *exc):
      return False

    def map(self, fn, work, chunksize):
      assert chunksize == 1
      return [fn(job) for job in work]

  def context(method):
    assert method == "spawn"
    return SimpleNamespace(Pool=Pool, Barrier=lambda n: ("barrier", n))

  def worker(job):
    jobs.append(job)
    share, _, _, _, seed = job
    return 100 * len(share), 0.5 * (seed - 10 + 1)

  monkeypatch.setattr(et, "mp", SimpleNamespace(get_context=context))
  monkeypatch.setattr(et.os, "cpu_count", lambda: 3)
  monkeypatch.setattr(et, "cpu_worker", worker)
  monkeypatch.setattr(et, "_barrier", None)
  env = SimpleNamespace(spec=SimpleNamespace(frame_skip=4, max_control_steps=1000))
  rate, procs = et.cpu_baseline(xmls, env, 2.5, 10)
  assert procs == 3 and pools == [(3, (("barrier", 3),))] and et._barrier == ("barrier", 3)
  assert jobs == [(s, 4, 2.5, 1000, 10 + p) for p, s in enumerate(shares)]
  assert rate == pytest.approx(expected)


def test_control_designs(monkeypatch):
  """The first `count` worlds (by index) in the control stage, exported: of stages [2, 0, 2, 2, 0, 2], 3 are worlds
  0, 2, 3 and 10 are all four; none in the control stage is an error that says what to change."""
  et = bench("env_throughput")
  monkeypatch.setattr(et, "export_mjcf", lambda space, design, w: (space, design, w))
  stage = torch.tensor([STAGE_CONTROL, 0, STAGE_CONTROL, STAGE_CONTROL, 0, STAGE_CONTROL])
  env = SimpleNamespace(stage=stage, space="space", design="design", spec=SimpleNamespace(name="crawler"))
  assert et.control_designs(env, 3) == ([("space", "design", w) for w in (0, 2, 3)], [0, 2, 3])
  assert et.control_designs(env, 10)[1] == [0, 2, 3, 5]
  env.stage = torch.zeros(6, dtype=torch.int64)
  with pytest.raises(SystemExit, match="no crawler world is in the control stage to export for the CPU baseline"):
    et.control_designs(env, 2)


def test_random_actions():
  """Over 4096 worlds x 8 limbs: topology classes uniform in {0, 1, 2}, attribute deltas 0.3 x U[-1, 1], controls
  U[-1, 1], from the given generator (the same seed, the same actions)."""
  et = bench("env_throughput")
  env = SimpleNamespace(num_worlds=4096, num_limbs=8, device=CPU)
  actions = et.random_actions(env, torch.Generator().manual_seed(1))
  assert actions.topology.shape == (4096, 8) and set(actions.topology.unique().tolist()) == {0, 1, 2}
  assert actions.attributes.shape == (4096, 8, 5) and actions.control.shape == (4096, 8)
  for values, bound in ((actions.attributes, 0.3), (actions.control, 1.0)):
    assert -bound <= values.min() < -0.99 * bound and 0.99 * bound < values.max() <= bound
  again = et.random_actions(env, torch.Generator().manual_seed(1))
  assert torch.equal(again.control, actions.control) and torch.equal(again.attributes, actions.attributes)


# -------------------------------------------------------------------------------------------------- train_throughput


class _CountedBatch:
  """A batch whose `valid` ([M] bool: the control states first, then the design ones) moves the clock 1 s when read,
  as device work between the timed parts would."""

  def __init__(self, valid: torch.Tensor, clock: Clock):
    self._valid, self._clock = valid, clock

  @property
  def valid(self) -> torch.Tensor:
    self._clock.advance(1.0)
    return self._valid


class _FakeLearner:
  """A `BodyGenPPO` of horizon 5 on 40 worlds for `train_throughput.measure`: each epoch (a dict of `epochs`) moves
  the clock in collect, update and end_epoch by its seconds, and its update sets the row capacity, the captured graphs
  (None: no graphs) and the Dynamo graph count."""

  horizon = 5

  def __init__(self, clock: Clock, epochs: list[dict], graphs: bool):
    self.clock, self.epochs, self.i = clock, epochs, -1
    self.env = SimpleNamespace(device=CPU)
    self.graphs = SimpleNamespace(graphs={}) if graphs else None
    self._capacity, self.dynamo = None, 0

  def collect(self):
    self.i += 1
    self.clock.advance(self.epochs[self.i]["collect"])
    return {"episode/return": torch.tensor(1.0)}

  def build_batch(self):
    control, design = self.epochs[self.i]["valid"]
    valid = torch.zeros(230, dtype=torch.bool)
    valid[:control] = True
    valid[200 : 200 + design] = True
    return _CountedBatch(valid, self.clock)

  def update(self, batch):
    e = self.epochs[self.i]
    self.clock.advance(e["update"])
    self._capacity, self.dynamo = e["capacity"], self.dynamo + e["compiled"]
    if self.graphs is not None:
      self.graphs.graphs = dict.fromkeys(range(e["graphs"]))
    return {"loss/policy": torch.tensor(0.5)}

  def end_epoch(self):
    self.clock.advance(self.epochs[self.i]["end"])
    return {"design/limbs": torch.tensor(3.0)}


def _epoch(collect, update, end, capacity, graphs, compiled, valid) -> dict:
  """One epoch of `_FakeLearner`: seconds of its parts, then what its update leaves and its (control, design) states."""
  return dict(collect=collect, update=update, end=end, capacity=capacity, graphs=graphs, compiled=compiled, valid=valid)


PREFIX = "| crawler | 40 | cpu | - | graphs | highest | packed | eager | same "


@pytest.mark.parametrize(
  ("warmup", "epochs", "graphs", "cells"),
  [
    (
      1,
      [
        _epoch(100.0, 100.0, 100.0, 64, 2, 3, (150, 10)),
        _epoch(1.0, 0.5, 0.0625, 64, 3, 1, (170, 10)),
        _epoch(2.0, 0.75, 0.1875, 128, 2, 1, (175, 15)),
        _epoch(3.0, 1.0, 0.3125, 128, 2, 0, (180, 20)),
      ],
      True,
      ["5", "190 (15)", "16", "2.000", "0.750", "0.250", "100", "67", "1500.0"]
      + ["3 graph captures, 1 capacity changes, 2 graphs compiled"],
    ),
    (
      0,
      [_epoch(0.5, 0.25, 0.1875, 64, 0, 0, (100, 0))],
      False,
      ["5", "100 (0)", "9", "0.500", "0.250", "0.250", "400", "200", "500.0", "-"],
    ),
  ],
)
def test_train_throughput_measure(monkeypatch, capsys, warmup, epochs, graphs, cells):
  """Horizon 5 x 40 worlds x 3 timed epochs (after 1 untimed one of 100 s parts) = 600 env steps. Rollouts of 1, 2
  and 3 s: 2.000 s/epoch and 600 / 6 = 100 steps/s; updates 0.5 + 0.75 + 1.0 = 2.25 s: 0.750; end_epoch plus the
  log transfer (0.0625 s each) 0.125 + 0.25 + 0.375 = 0.75 s: 0.250 (reading the batch's counts, 1 s each, is not
  timed); train 600 / 9 s = 67 steps/s, so 6 M interactions take 6e6 / (600 / 9) / 60 = 1500.0 min. Trained states
  180, 190, 200 (design 10, 15, 20: the states after the 200 control ones): mean 190 (15); minibatch steps 3 passes x
  mean(180 // 32, 190 // 32, 200 // 32) = 3 x 16 / 3 = 16. Events of the timed epochs only: graphs 2 -> 3 (1 capture),
  then a capacity change 64 -> 128 that drops them and captures 2, then none: 3 captures, 1 capacity change; Dynamo 3
  graphs in the warm-up (not counted), then 1 + 1 = 2. One timed epoch from None capacity (not a change), without
  graphs: 200 steps in 0.5 + 0.25 + 0.25 = 1 s (400 and 200 steps/s, 500.0 min), 3 x (100 // 32) = 9 steps, no
  events ("-")."""
  tt = bench("train_throughput")
  clock = Clock()
  ppo = _FakeLearner(clock, epochs, graphs)
  logged = []

  def log_transfer(stats, losses):
    logged.append({**stats, **losses})
    clock.advance(0.0625)

  monkeypatch.setattr(tt, "time", clock)
  monkeypatch.setattr(tt, "log_transfer", log_transfer)
  monkeypatch.setattr(tt, "dynamo_graphs", lambda: ppo.dynamo)
  args = dict(warmup=warmup, epochs=len(epochs) - warmup, num_worlds=40, passes=3, minibatch=32, interactions=6_000_000)
  tt.measure(SimpleNamespace(**args), ppo, PREFIX)
  [line] = table_lines(capsys.readouterr().out)
  assert line == ["crawler", "40", "cpu", "-", "graphs", "highest", "packed", "eager", "same", *cells]
  assert logged == [{"episode/return": 1.0, "loss/policy": 0.5, "design/limbs": 3.0}] * len(epochs)


def test_train_throughput_epoch(monkeypatch):
  """An untimed epoch as `Trainer.train` runs it: collect, the batch built and trained on, end_epoch, and the logging
  transfer of the stats with the losses and end_epoch's scalars."""
  tt = bench("train_throughput")
  calls = []
  ppo = SimpleNamespace(
    collect=lambda: calls.append("collect") or {"s": 1},
    build_batch=lambda: calls.append("build_batch") or "batch",
    update=lambda batch: calls.append(("update", batch)) or {"l": 2},
    end_epoch=lambda: calls.append("end_epoch") or {"e": 3},
  )
  monkeypatch.setattr(tt, "log_transfer", lambda stats, losses: calls.append(("log", stats, losses)))
  tt.epoch(ppo)
  assert calls == ["collect", "build_batch", ("update", "batch"), "end_epoch", ("log", {"s": 1}, {"l": 2, "e": 3})]


def test_log_transfer():
  """The epoch's stats and losses, each summed once into the window with its count of finite values (a NaN loss: no
  update step), in one host transfer."""
  tt = bench("train_throughput")
  totals = tt.log_transfer({"a": torch.tensor(1.5), "b": torch.tensor(2.0)}, {"c": torch.tensor(float("nan"))})
  assert totals == {"a": (1.5, 1), "b": (2.0, 1), "c": (0.0, 0)}


@pytest.mark.parametrize(
  ("argv", "settle", "variants"),
  [
    ([], 2, [("eager", "highest", "packed", "eager", "same")]),
    (
      ["--settle", 1, "--update-modes", "graphs", "eager", "--matmul", "high", "bf16", "--rows", "packed"]
      + ["--compile", "eager", "compiled", "--critic-stream", "same", "side"],
      1,
      list(
        itertools.product(["graphs", "eager"], ["high", "bf16"], ["packed"], ["eager", "compiled"], ["same", "side"])
      ),
    ),
  ],
)
@pytest.mark.parametrize("algo", ["bodygen", "gecode"])
def test_train_throughput_variants(monkeypatch, capsys, tmp_path, argv, settle, variants, algo):
  """`--settle` training epochs (faked: an Adam step of the policy) make the snapshot; then one `--algo` learner per
  update mode x matmul x rows x networks x critic stream (CPU default: eager, fp32 "highest", packed, eager, same),
  in that order, each
  built with its PPOConfig flags (batch 160, minibatch 32, 2 passes), under its float32 matmul precision (bf16:
  "high"), started from a fresh copy of the snapshot: its policy and Adam state are the settled ones even after an
  earlier variant stepped its own Adam state in place. GeCode's learners load `--encoder`. Its row starts with task,
  algo, worlds, device, env graph and the variant; the header and its separator line have the 20 columns that
  `measure`'s rows fill."""
  tt = bench("train_throughput")
  settled, measured = [], []

  def epoch(ppo):
    loss = sum(p.sum() for p in ppo.policy.parameters())
    ppo.policy_opt.zero_grad()
    loss.backward()
    ppo.policy_opt.step()
    settled.append({k: v.clone() for k, v in ppo.policy.state_dict().items()})

  def measure(args, ppo, row):
    adam = [s["exp_avg"].clone() for s in ppo.policy_opt.state.values()]
    for s in ppo.policy_opt.state.values():
      s["exp_avg"].add_(1.0)
    policy = {k: v.clone() for k, v in ppo.policy.state_dict().items()}
    measured.append((row, ppo, torch.get_float32_matmul_precision(), policy, adam))

  monkeypatch.setattr(tt, "epoch", epoch)
  monkeypatch.setattr(tt, "measure", measure)
  sizes = ["--batch", 160, "--minibatch", 32, "--passes", 2]
  if algo == "gecode":
    encoder = tmp_path / "encoder.pt"
    save_encoder(encoder, RAE(DesignSpace(get_task("crawler")).num_slots, RAEConfig()), RAEConfig(), "crawler")
    argv = [*argv, "--algo", "gecode", "--encoder", encoder]
  out = run_main(tt, monkeypatch, capsys, "--device", "cpu", "--num-worlds", 8, *sizes, *argv)
  head = ["task", "algo", "worlds", "device", "env graph", "update", "matmul", "rows", "networks", "critic"]
  head += ["horizon"]
  head += ["trained states/epoch (design)", "minibatch steps/epoch", "rollout s/epoch", "update s/epoch"]
  head += ["end_epoch + log s/epoch", "steps/s (rollout)", "steps/s (train)", "50 M run (min)", "timed-epoch events"]
  assert table_lines(out)[:2] == [head, ["---"] * 20]
  assert len(settled) == settle
  rows = [f"| crawler | {algo} | 8 | cpu | - | {m} | {p} | {r} | {n} | {c} " for m, p, r, n, c in variants]
  assert [m[0] for m in measured] == rows
  for (mode, precision, rows, networks, critic), (_, ppo, matmul, policy, adam) in zip(variants, measured, strict=True):
    cfg = ppo.cfg
    assert type(ppo) is (GeCodePPO if algo == "gecode" else BodyGenPPO)
    assert (cfg.batch, cfg.minibatch, cfg.passes) == (160, 32, 2)
    assert cfg.cuda_graphs == (mode == "graphs") and cfg.pack_rows == (rows == "packed")
    assert cfg.bf16_autocast == (precision == "bf16") and cfg.compile == (networks == "compiled")
    assert cfg.critic_stream == (critic == "side")
    assert matmul == ("high" if precision == "bf16" else precision)
    assert policy.keys() == settled[-1].keys() and all(torch.equal(policy[k], settled[-1][k]) for k in policy)
    assert len(adam) > 0 and all(torch.equal(a, b) for a, b in zip(adam, measured[0][4], strict=True))


# ---------------------------------------------------------------------------------------------------- update_profile


class _States:
  """The `stage` and `valid` of a batch; `take` returns the indices taken."""

  def __init__(self, stage: list[int], valid: list[bool]):
    self.stage, self.valid = torch.tensor(stage), torch.tensor(valid)

  def take(self, idx: torch.Tensor) -> list[int]:
    return idx.tolist()


@pytest.mark.parametrize(
  ("size", "expected"),
  [(4, [[0, 1, 2, 3], [8, 9, 10, 11], [12, 13, 14, 15]]), (5, [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], None])],
)
def test_stage_minibatch(size, expected):
  """Valid states 5 topology, 7 attribute, 6 control and 2 invalid ones (whose stage, 0, counts as 3), the shuffle
  sorted by that key (here the identity): the minibatches are the aligned slices [k size, (k + 1) size) of the order.
  Size 4: topology [0, 4); attribute starts at 5, so its first aligned slice is [8, 12) (12 <= 5 + 7); control [12,
  16). Size 5: [0, 5), [5, 10); control starts at 12, its first slice [15, 20) runs past 18, so none."""
  up = bench("update_profile")
  batch = _States([0] * 5 + [1] * 7 + [2] * 6 + [0, 0], [True] * 18 + [False] * 2)
  order = torch.arange(20)
  assert [up.stage_minibatch(batch, order, st, size) for st in range(3)] == expected


class _StepLearner:
  """A `BodyGenPPO` for the update_profile helpers: `_set_capacity` rounds up to 8 (as the update rounds to its
  minibatch), `_minibatch_step` runs `work` and records the row capacity and the profiler's state."""

  def __init__(self, work=lambda: None):
    self.work, self._capacity, self.steps, self.profiling = work, 123, [], False

  def _set_capacity(self, rows: int) -> None:
    self._capacity = -(-rows // 8) * 8

  def _minibatch_step(self, mb, parts) -> None:
    self.steps.append((mb, parts, self._capacity, self.profiling))
    self.work()


def test_time_steps(monkeypatch):
  """2 warm-up then 5 timed steps of 4 ms each: 4.0 ms per step, on parts [(stage, 0, M)] of the minibatch's M
  states, packed in 20 rows rounded to 24 slots (padded: no capacity, whatever was set before)."""
  up = bench("update_profile")
  clock = Clock()
  ppo = _StepLearner(lambda: clock.advance(0.004))
  mb = SimpleNamespace(stage=torch.zeros(6, dtype=torch.int64))
  monkeypatch.setattr(up, "time", clock)
  assert up.time_steps(ppo, mb, 1, 5, 2, "packed", 20) == pytest.approx(4.0)
  assert ppo.steps == [(mb, [(1, 0, 6)], 24, False)] * 7
  ppo._capacity = 64
  assert up.time_steps(ppo, mb, 2, 5, 2, "padded", 20) == pytest.approx(4.0)
  assert ppo.steps[7:] == [(mb, [(2, 0, 6)], None, False)] * 7


def test_tensor_traffic():
  """`a + a` of 4 floats reads 2 x 16 and writes 16 bytes (48), the view moves nothing, the sum reads 16 and writes
  4: 68 bytes."""
  up = bench("update_profile")
  a = torch.ones(4)
  with up.TensorTraffic() as traffic:
    (a + a).view(2, 2).sum()
  assert traffic.bytes == 68


def test_step_census():
  """One step of an (8 x 16) @ (16 x 4) float32 matmul, once under each mode: traffic 512 + 256 + 128 = 896 bytes
  (8.96e-4 MB), work 2 x 8 x 16 x 4 = 1024 FLOP (1.024e-6 GFLOP), with the layout's capacity (20 rows -> 24)."""
  up = bench("update_profile")
  x, y = torch.ones(8, 16), torch.ones(16, 4)
  ppo = _StepLearner(lambda: x @ y)
  mb = SimpleNamespace(stage=torch.zeros(3, dtype=torch.int64))
  assert up.step_census(ppo, mb, 2, "packed", 20) == (pytest.approx(8.96e-4), pytest.approx(1.024e-6))
  assert ppo.steps == [(mb, [(2, 0, 3)], 24, False)] * 2


def test_kernel_table(monkeypatch):
  """Two warm-up control-stage steps outside the CPU-only profile, then 2 profiled ones. Ops by self CPU time: mm 3000
  us in 6 calls, addmm 1000 in 4, a 100-character op 500 in 2, relu 100 in 2 and a 0-time view (left out): top 3 of
  the 4 timed ops, largest first, calls and ms per step, share of the 4600 us (65.2%, 21.7%, 10.9%), the long name cut
  to 87 characters and '...', and a total row of all 4: 4600 / 2 / 1e3 = 2.300 ms per step."""
  up = bench("update_profile")
  ppo = _StepLearner()
  long_name = "x" * 100
  events = [("aten::addmm", 4, 1000.0), (long_name, 2, 500.0), ("aten::view", 2, 0.0), ("aten::mm", 6, 3000.0)]
  events += [("aten::relu", 2, 100.0)]
  profiles = []

  class Profile:
    def __init__(self, activities):
      profiles.append(activities)

    def __enter__(self):
      ppo.profiling = True
      return self

    def __exit__(self, *exc):
      ppo.profiling = False
      return False

    def key_averages(self):
      return [SimpleNamespace(key=k, count=c, self_cpu_time_total=t) for k, c, t in events]

  monkeypatch.setattr(up, "profile", Profile)
  mb = SimpleNamespace(stage=torch.zeros(5, dtype=torch.int64))
  table = up.kernel_table(ppo, mb, 2, 3, "packed", 20)
  assert profiles == [[ProfilerActivity.CPU]]
  assert [(parts, capacity, profiling) for _, parts, capacity, profiling in ppo.steps] == (
    [([(2, 0, 5)], 24, False)] * 2 + [([(2, 0, 5)], 24, True)] * 2
  )
  assert table_cells(table) == [
    ["kernel (cpu self time)", "calls/step", "ms/step", "share"],
    ["---", "---", "---", "---"],
    ["`aten::mm`", "3", "1.500", "65.2%"],
    ["`aten::addmm`", "2", "0.500", "21.7%"],
    [f"`{'x' * 87}...`", "1", "0.250", "10.9%"],
    ["all 4", "-", "2.300", "100%"],
  ]


UPDATE_MS = {("padded", 1): 2.5, ("padded", 2): 4.0, ("packed", 1): 1.5, ("packed", 2): 2.0}
CENSUS = {"padded": (1234.4, 3.2), "packed": (617.6, 1.2)}


def _profile_main(monkeypatch, capsys, missing: tuple[int, ...], *argv) -> tuple[str, dict]:
  """`update_profile.main()` on 8 Crawler worlds with `argv`, its stage minibatches faked (None for the stages in
  `missing`), step times from `UPDATE_MS` (doubled under bf16), censuses from `CENSUS`, kernel tables named by their
  layout, and every build_batch 0.125 s of the fake clock; (stdout, what the fakes saw)."""
  up = bench("update_profile")
  clock = Clock()
  seen = dict(learners=[], batches=[], orders=[], minibatches=[], steps=[], census=[], tables=[])

  class Learner(up.BodyGenPPO):
    def __init__(self, *args, **kwargs):
      super().__init__(*args, **kwargs)
      seen["learners"].append(self)

    def build_batch(self):
      clock.advance(0.125)
      seen["batches"].append(super().build_batch())
      return seen["batches"][-1]

    def stage_orders(self, batch):
      key, orders = super().stage_orders(batch)
      seen["orders"].append(orders)
      return key, orders

  def minibatch(batch, order, stage, size):
    seen["minibatches"].append((batch, order, stage, size))
    return None if stage in missing else f"mb{stage}"

  def precision(ppo):
    return torch.get_float32_matmul_precision(), ppo.cfg.bf16_autocast

  def time_steps(ppo, mb, stage, steps, warmup, layout, capacity):
    seen["steps"].append((mb, stage, steps, warmup, layout, capacity, precision(ppo)))
    return UPDATE_MS[layout, stage] * (2 if ppo.cfg.bf16_autocast else 1)

  def step_census(ppo, mb, stage, layout, capacity):
    seen["census"].append((mb, stage, layout, capacity, precision(ppo)))
    return CENSUS[layout]

  def kernel_table(ppo, mb, steps, top, layout, capacity):
    seen["tables"].append((mb, steps, top, layout, capacity, precision(ppo)))
    return f"kernels of {layout} rows"

  for name, fake in [("BodyGenPPO", Learner), ("stage_minibatch", minibatch), ("time_steps", time_steps)]:
    monkeypatch.setattr(up, name, fake)
  for name, fake in [("step_census", step_census), ("kernel_table", kernel_table), ("time", clock)]:
    monkeypatch.setattr(up, name, fake)
  before = torch.get_float32_matmul_precision()
  out = run_main(up, monkeypatch, capsys, "--device", "cpu", "--task", "crawler", "--num-worlds", 8, *argv)
  assert torch.get_float32_matmul_precision() == before and not seen["learners"][0].cfg.bf16_autocast
  return out, seen


def test_update_profile_table(monkeypatch, capsys):
  """Batch 160 (horizon 20) of one epoch, minibatch 8, 10 passes; no topology minibatch. Per matmul (highest, bf16:
  TF32 with the learner's bf16 autocast, restored after) and layout, the faked step times (ms) to 2 decimals, '-' for
  topology; the update's s/epoch at the control rate = control ms x 10 passes x (valid states // 8) / 1e3; MB and
  GFLOP of the control step's census and GFLOP / ms = TFLOP/s (3.2 / 4.0 = 0.80, 1.2 / 2.0 = 0.60, and half under
  bf16); valid rows per state of the epoch's batch; row slots 8 x 29 limbs padded, packed the capacity of the update's
  shuffles rounded up to 8; build_batch 0.125 s (the second build, after the epoch's). The minibatches are of the
  epoch's batch and the first shuffle, the timed steps 2 after 1 warm-up, and the kernel tables of the first (highest,
  padded) and the last (bf16, packed) variant, 3 profiled steps, top 4, on the control minibatch."""
  argv = ["--batch", 160, "--minibatch", 8, "--epochs", 1, "--steps", 2, "--warmup", 1, "--profile-steps", 3]
  out, seen = _profile_main(monkeypatch, capsys, (0,), *argv, "--top", 4, "--matmul", "highest", "bf16")
  [ppo], (batch, _), [orders] = seen["learners"], seen["batches"], seen["orders"]
  assert seen["minibatches"] == [(batch, orders[0], st, 8) for st in range(3)]
  capacity = int(ppo._row_capacity(batch, orders))
  steps_per_update = 10 * (int(batch.valid.sum()) // 8)
  assert steps_per_update > 0 and capacity % 8 != 0
  rows = f"{batch.valid_rows[batch.valid].sum(1).float().mean().item():.1f} of 29"
  slots = {"padded": "232", "packed": str(-(-capacity // 8) * 8)}
  cells = table_lines(out)
  assert cells[0] == [
    "task",
    "worlds",
    "device",
    "matmul",
    "rows",
    "minibatch",
    "ms/step topology",
    "ms/step attribute",
    "ms/step control",
    "update s/epoch at control rate",
    "MB moved per control step",
    "GFLOP per control step",
    "control TFLOP/s",
    "valid rows per state",
    "row slots per step",
    "build_batch s",
  ]
  expected = []
  for matmul, layout in itertools.product(["highest", "bf16"], ["padded", "packed"]):
    scale = 2 if matmul == "bf16" else 1
    ms1, ms2 = (UPDATE_MS[layout, st] * scale for st in (1, 2))
    mb, gflop = CENSUS[layout]
    expected.append(
      [
        "crawler",
        "8",
        "cpu",
        matmul,
        layout,
        "8",
        "-",
        f"{ms1:.2f}",
        f"{ms2:.2f}",
        f"{ms2 * steps_per_update / 1e3:.2f}",
      ]
      + [f"{mb:,.0f}", f"{gflop:.1f}", f"{gflop / ms2:.2f}", rows, slots[layout], "0.125"]
    )
  assert cells[2:6] == expected
  assert [c[10:13] for c in cells[2:6]] == [["1,234", "3.2", "0.80"], ["618", "1.2", "0.60"]] + [
    ["1,234", "3.2", "0.40"],
    ["618", "1.2", "0.30"],
  ]
  variants = [("padded", ("highest", False)), ("packed", ("highest", False))]
  variants += [("padded", ("high", True)), ("packed", ("high", True))]
  assert seen["steps"] == [(f"mb{st}", st, 2, 1, lay, capacity, p) for lay, p in variants for st in (1, 2)]
  assert seen["census"] == [("mb2", 2, lay, capacity, p) for lay, p in variants]
  assert seen["tables"] == [("mb2", 3, 4, lay, capacity, p) for lay, p in (variants[0], variants[3])]
  assert "control-stage minibatch step, matmul highest, padded rows, 3 steps:\n\nkernels of padded rows" in out
  assert "control-stage minibatch step, matmul bf16, packed rows, 3 steps:\n\nkernels of packed rows" in out


@pytest.mark.parametrize(("missing", "tables"), [((0, 1, 2), 0), ((0, 1), 1)])
def test_update_profile_without_minibatches(monkeypatch, capsys, missing, tables):
  """Batch 8 (horizon 1), one variant (high, packed). No minibatch of any stage: no step is timed, the row is dashes
  for the step times, the update and the census, and there is no kernel table; a control one only: its kernel table,
  once (the first and the last variant are the same)."""
  argv = ["--batch", 8, "--minibatch", 8, "--epochs", 1, "--matmul", "high", "--rows", "packed"]
  out, seen = _profile_main(monkeypatch, capsys, missing, *argv)
  [cells] = table_lines(out)[2:]
  if tables == 0:
    assert cells[6:13] == ["-"] * 7 and seen["steps"] == [] and seen["census"] == []
  assert len(seen["tables"]) == tables and out.count("control-stage minibatch step") == tables


# ----------------------------------------------------------------------------------------------------- design_commit


def test_design_commit_arithmetic(tmp_path, monkeypatch, capsys):
  """Crawler at 16 and 8 worlds, 4 timed physics steps and 5 commit / set_const repeats. Every `mujoco_warp.step`
  is 2 ms of the fake clock (3 warm-up steps, then the timed ones): 2.000 ms, 16 / 0.002 s = 8,000 (8: 4,000)
  world-steps/s. Commits of all 16 worlds (k = N is measured; 64 and 256 are skipped, as are all three at 8 worlds) take 500 ms
  (the warm-up call, not counted), then 1, 4, 2, 9, 3 ms: median 3.000 (not the mean 3.8); set_const 500, then 3, 12,
  6, 1, 7 ms: median 6.000. --out gets the table and the JSON of the same numbers."""
  dc = bench("design_commit")
  clock = Clock()
  steps, masks = [], []
  commit_s = iter([0.5, 0.001, 0.004, 0.002, 0.009, 0.003])
  set_const_s = iter([0.5, 0.003, 0.012, 0.006, 0.001, 0.007] * 2)
  mjw, commit = dc.mjw, dc.SupersetModel.commit

  def step(m, d):
    steps.append(clock.now)
    clock.advance(0.002)
    mjw.step(m, d)

  def set_const(m, d):
    clock.advance(next(set_const_s))
    mjw.set_const(m, d)

  def timed_commit(sm, state, mask):
    masks.append(mask.clone())
    clock.advance(next(commit_s))
    return commit(sm, state, mask)

  monkeypatch.setattr(dc, "time", clock)
  monkeypatch.setattr(dc, "mjw", SimpleNamespace(step=step, set_const=set_const))
  monkeypatch.setattr(dc.SupersetModel, "commit", timed_commit)
  argv = ["--device", "cpu", "--tasks", "crawler", "--num-worlds", 16, 8, "--repeats", 4, "--commit-repeats", 5]
  out = run_main(dc, monkeypatch, capsys, *argv, "--out", tmp_path)
  cells = table_lines(out)
  assert cells[0] == ["task", "worlds", "device", "physics step ms", "world-steps/s"] + [
    "commit 16 ms",
    "commit 64 ms",
    "commit 256 ms",
    "full set_const ms",
  ]
  assert cells[2:] == [
    ["crawler", "16", "cpu", "2.000", "8,000", "3.000", "-", "-", "6.000"],
    ["crawler", "8", "cpu", "2.000", "4,000", "-", "-", "-", "6.000"],
  ]
  assert len(steps) == 14 and len(masks) == 6
  assert all(m.shape == (16,) and int(m.sum()) == 16 for m in masks)
  assert (tmp_path / "design_commit.md").read_text() == out
  saved = json.loads((tmp_path / "design_commit.json").read_text())
  assert saved["meta"] == dict(argv=sys.argv, torch=torch.__version__, warp=wp.__version__)
  for r, n, c16 in zip(saved["results"], (16, 8), (3.0, None), strict=True):
    assert r == dict(
      task="crawler",
      num_worlds=n,
      device="cpu",
      physics_step_ms=pytest.approx(2.0),
      world_steps_per_s=pytest.approx(n / 0.002),
      commit_ms={"16": c16 if c16 is None else pytest.approx(c16), "64": None, "256": None},
      full_set_const_ms=pytest.approx(6.0),
      step_repeats=4,
      commit_repeats=5,
      qpos_finite=True,
    )


def test_design_commit_defaults(monkeypatch, capsys):
  """On the CPU, 5 timed steps and 3 commit repeats; every task x world count in order, seed 0; no --out, no file."""
  dc = bench("design_commit")
  calls = []

  def config(task, num_worlds, device, repeats, commit_repeats, seed):
    calls.append((task, num_worlds, device, repeats, commit_repeats, seed))
    return dict(
      task=task,
      num_worlds=num_worlds,
      device="cpu",
      physics_step_ms=1.0,
      world_steps_per_s=1.0,
      commit_ms=dict.fromkeys(("16", "64", "256"), 0.5),
      full_set_const_ms=2.0,
    )

  monkeypatch.setattr(dc, "bench_config", config)
  out = run_main(dc, monkeypatch, capsys, "--device", "cpu", "--num-worlds", 32, 64)
  tasks = ["crawler", "walker-hard"]
  assert calls == [(t, n, CPU, 5, 3, 0) for t in tasks for n in (32, 64)]
  assert [c[:2] for c in table_lines(out)[2:]] == [[t, str(n)] for t in tasks for n in (32, 64)]


# ------------------------------------------------------------------------------- env_profile and profiler_time


def _event(key="op", cpu=0.0, device=0.0, device_type=DeviceType.CPU, annotation=False):
  """A profiler event of `cpu` self CPU us (its total, children included, 100 us more) and `device` self device us."""
  return SimpleNamespace(
    key=key,
    self_cpu_time_total=cpu,
    cpu_time_total=cpu + 100.0,
    self_device_time_total=device,
    device_type=device_type,
    is_user_annotation=annotation,
  )


def test_self_us():
  """On the CPU an event's self CPU time (its children's excluded); on CUDA its self device time if it is a device-side event, 0 for host ops
  (their self device time is their kernels', counted as those) and user annotations."""
  self_us = bench("profiler_time").self_us
  assert self_us(_event(cpu=5.0, device=7.0), False) == 5.0
  assert self_us(_event(cpu=5.0, device=7.0, device_type=DeviceType.CUDA), True) == 7.0
  assert self_us(_event(cpu=5.0, device=7.0), True) == 0.0
  assert self_us(_event(cpu=5.0, device=7.0, device_type=DeviceType.CUDA, annotation=True), True) == 0.0


def test_event_us():
  """Times by name summed over events (a: 2 + 3), those of 0 left out; on CUDA the device-side ones only."""
  ep = bench("env_profile")
  events = [_event("a", 2.0, 20.0, DeviceType.CUDA), _event("a", 3.0), _event("b", 4.0, 40.0), _event("c", 0.0)]
  assert dict(ep.event_us(events, False)) == {"a": 5.0, "b": 4.0}
  assert dict(ep.event_us(events, True)) == {"a": 20.0}


def test_profiled(monkeypatch):
  """One CPU-only profiler session around `fn()`, whose events are timed by `event_us`."""
  ep = bench("env_profile")
  sessions = []

  class Profile:
    def __init__(self, activities):
      sessions.append([activities])

    def __enter__(self):
      return self

    def __exit__(self, *exc):
      return False

    def events(self):
      return [_event("a", 2.0), _event("a", 1.0)]

  monkeypatch.setattr(ep, "profile", Profile)
  assert ep.profiled(lambda: sessions[-1].append("ran"), False) == Counter({"a": 3.0})
  assert sessions == [[[ProfilerActivity.CPU], "ran"]]


def test_env_profile_table(monkeypatch, capsys):
  """Crawler, 8 worlds, 3 warm-up and 2 profiled steps (faked profiles): the env steps' session gives a 600, b 200,
  c 80 and a 100-character kernel 120 us, so per step 300, 100, 40, 60 (500 us = 0.500 ms); each of the 2 replayed
  steps' substeps gives a 250 and d 30 us, per step 250 and 30 (0.280 ms); difference 0.220 ms, replayed exactly (0).
  The top 3 by difference (a 50, b 100, c 40, long 60: b, long, a) with env and physics us per step; d, which the env
  does not run, is not listed."""
  ep = bench("env_profile")
  long_name = "k" * 100
  profiles, envs = [], []

  def profiled(fn, cuda):
    before = envs[0].steps
    fn()
    profiles.append((envs[0].steps - before, cuda))
    if len(profiles) == 1:
      return Counter({"a": 600.0, "b": 200.0, "c": 80.0, long_name: 120.0})
    return Counter({"a": 250.0, "d": 30.0})

  monkeypatch.setattr(ep, "CoDesignEnv", counted_env(ep.CoDesignEnv, envs))
  monkeypatch.setattr(ep, "profiled", profiled)
  argv = ["--device", "cpu", "--tasks", "crawler", "--num-worlds", 8, "--warmup", 3, "--steps", 2, "--top", 3]
  out = run_main(ep, monkeypatch, capsys, *argv, "--seed", 4)
  [env] = envs
  assert env.kwargs == {"seed": 4, "cuda_graph": False} and env.steps == 3 + 2 + 2
  assert profiles == [(2, False), (0, False), (0, False)]
  assert (
    "crawler, 8 worlds, cpu: env step 0.500 ms torch-op CPU time, raw physics 0.280 ms, difference 0.220 ms"
    " (replay max |dq|, |dv| 0)"
  ) in out
  assert table_lines(out) == [
    ["kernel", "env us/step", "physics us/step", "difference us/step"],
    ["---", "---", "---", "---"],
    ["`b`", "100.0", "0.0", "100.0"],
    [f"`{'k' * 87}...`", "60.0", "0.0", "60.0"],
    ["`a`", "300.0", "250.0", "50.0"],
  ]


# -------------------------------------------------------------------------------------------------- physics_capacity


def test_physics_capacity_step_ms(monkeypatch):
  """Three rounds of 5 steps (2, 1 and 3 ms each, a sync around each round): the best round's ms per step, 1.000."""
  pc = bench("physics_capacity")
  clock, syncs = Clock(), []
  per_step = iter([0.002] * 5 + [0.001] * 5 + [0.003] * 5)
  monkeypatch.setattr(pc, "time", clock)
  monkeypatch.setattr(pc, "mjw", SimpleNamespace(step=lambda m, d: clock.advance(next(per_step))))
  monkeypatch.setattr(pc.wp, "synchronize", lambda: syncs.append(clock.now))
  env = SimpleNamespace(sim=SimpleNamespace(model="m", data="d", wp_device="cpu"))
  assert pc.step_ms(env) == pytest.approx(1.0)
  assert syncs == pytest.approx([0.0, 0.01, 0.01, 0.015, 0.015, 0.03])


def test_physics_capacity_table(monkeypatch, capsys):
  """Crawler (S = 29 slots, nv = 34) at 4 worlds: the previous capacities are nconmax 4 x 29 + 16 = 132 pooled
  contacts and njmax 4 x 132 + 34 = 562 rows per world, the defaults (None: the env's S + 16 = 45 and 8 x 29 + 34 =
  266). Each env runs 30 random-action steps before `step_ms` (faked: 1.5 then 0.75 ms); the row shows the contacts
  per world, the rows, the ms, the most constraint rows of any world (not their sum: more than one world has rows)
  and the overflow flag."""
  pc = bench("physics_capacity")
  space = DesignSpace("crawler")
  assert (space.num_slots, compile_slot_model(space).nv) == (29, 34)
  envs = []

  times = iter([1.5, 0.75])
  monkeypatch.setattr(pc, "CoDesignEnv", counted_env(pc.CoDesignEnv, envs))
  monkeypatch.setattr(pc, "step_ms", lambda env: next(times))
  out = run_main(pc, monkeypatch, capsys, "--tasks", "crawler", "--num-worlds", 4, "--device", "cpu")
  assert [e.kwargs for e in envs] == [
    {"device": "cpu", "nconmax": 132, "njmax": 562},
    {"device": "cpu", "nconmax": None, "njmax": None},
  ]
  assert [e.steps for e in envs] == [30, 30]
  rows = [wp.to_torch(e.sim.data.nefc) for e in envs]
  assert all(int((r > 0).sum()) > 1 for r in rows)
  nefc = [str(int(r.max())) for r in rows]
  overflow = [str(int(e.overflow.max())) for e in envs]
  cells = table_lines(out)
  assert cells[0] == ["task", "worlds", "device", "capacity", "nconmax", "njmax", "physics step ms", "max nefc"] + [
    "overflow"
  ]
  assert cells[2:] == [
    ["crawler", "4", "cpu", "previous", "132", "562", "1.500", nefc[0], overflow[0]],
    ["crawler", "4", "cpu", "default", "45", "266", "0.750", nefc[1], overflow[1]],
  ]


# -------------------------------------------------------------------------------------------------------- sync_check


def test_counting_warp_syncs(monkeypatch):
  """Every Warp host synchronisation inside the block is counted by name and still runs (with its arguments); the
  originals are back after the block, an exception in it included."""
  sc = bench("sync_check")
  ran = []
  for name in sc._WARP_SYNCS:
    monkeypatch.setattr(wp, name, lambda *args, name=name: ran.append((name, args)))
  originals = {name: getattr(wp, name) for name in sc._WARP_SYNCS}
  calls = []
  with pytest.raises(KeyError), sc.counting_warp_syncs(calls):
    wp.synchronize()
    wp.synchronize_device("cpu")
    wp.synchronize_stream("s")
    wp.synchronize_event("e")
    wp.synchronize()
    raise KeyError
  assert calls == ["synchronize", "synchronize_device", "synchronize_stream", "synchronize_event", "synchronize"]
  assert ran == [("synchronize", ()), ("synchronize_device", ("cpu",)), ("synchronize_stream", ("s",))] + [
    ("synchronize_event", ("e",)),
    ("synchronize", ()),
  ]
  assert {name: getattr(wp, name) for name in sc._WARP_SYNCS} == originals


@pytest.mark.parametrize(
  ("argv", "message"),
  [
    (["--steps", "0"], "--steps must be at least 1, got 0"),
    (["--warmup", "0"], "--warmup 0 is too small: it must be at least 1 (kernel loading and graph capture)"),
    (["--warmup", "2", "--step-graph"], "--warmup 2 is too small: it must be at least 3"),
  ],
)
def test_sync_check_usage_errors(monkeypatch, capsys, argv, message):
  """No checked step (a vacuous proof) or a warm-up too short to load the kernels and capture the graphs (3 steps with
  --step-graph), which would put them in the checked window: usage errors, before the CUDA check."""
  assert message in usage_error(bench("sync_check"), "CoDesignEnv", monkeypatch, capsys, *argv)


def test_sync_check_needs_cuda(monkeypatch, capsys):
  """Valid arguments on a machine without CUDA: the script exits with its message, before building any env."""
  sc = bench("sync_check")
  monkeypatch.setattr(sc.torch.cuda, "is_available", lambda: False)
  with pytest.raises(SystemExit, match="sync_check needs CUDA"):
    run_main(sc, monkeypatch, capsys, "--warmup", 3, "--step-graph")


# ------------------------------------------------------------------------------------------------------- rae_dataset


def test_rae_dataset_table(monkeypatch, capsys):
  """One row per task: designs, device, the data set's class count (as `MorphologyDataset` finds it) and the two
  timings, the second of a table rebuilt from the data set's class codes."""
  rd = bench("rae_dataset")
  built = []

  class Table(rd.TreeDistanceTable):
    def __init__(self, codes, device):
      super().__init__(codes, device)
      built.append((codes, self.table))

  monkeypatch.setattr(rd, "TreeDistanceTable", Table)
  out = run_main(rd, monkeypatch, capsys, "--tasks", "cheetah", "walker-regular", "--designs", 300)
  head, _, *rows = table_lines(out)
  assert head == ["task", "designs", "device", "classes", "data set s", "distance table s"]
  space = DesignSpace(get_task("cheetah"), CPU)
  data = rd.MorphologyDataset(space, 300, torch.Generator().manual_seed(0))
  assert rows[0][:4] == ["cheetah", "300", "cpu", str(data.num_classes)]
  assert [row[0] for row in rows] == ["cheetah", "walker-regular"]
  assert all(float(v) >= 0 for row in rows for v in row[4:])
  assert built[0][0] == data.class_codes and torch.equal(built[0][1], data.distances.table)


@pytest.mark.parametrize(("argv", "seed"), [([], 0), (["--seed", 3], 3)])
def test_rae_dataset_defaults_seed_and_timings(monkeypatch, capsys, argv, seed):
  """By default crawler and walker-hard, each of the paper's 100 000 designs, drawn from a generator seeded with
  `--seed` (default 0). The data set column times the data set alone (faked: 12 s, on a 40-design data set), the
  table column the rebuilt table alone (faked: 0.25 s)."""
  rd = bench("rae_dataset")
  clock, drawn = Clock(), []
  real = rd.MorphologyDataset

  def dataset(space, size, generator):
    drawn.append((size, generator.initial_seed()))
    clock.advance(12.0)
    return real(space, 40, generator)

  class Table(rd.TreeDistanceTable):
    def __init__(self, codes, device):
      super().__init__(codes, device)
      clock.advance(0.25)

  monkeypatch.setattr(rd, "time", clock)
  monkeypatch.setattr(rd, "MorphologyDataset", dataset)
  monkeypatch.setattr(rd, "TreeDistanceTable", Table)
  _, _, *rows = table_lines(run_main(rd, monkeypatch, capsys, *argv))
  assert drawn == [(100_000, seed)] * 2
  assert [row[:3] for row in rows] == [["crawler", "100,000", "cpu"], ["walker-hard", "100,000", "cpu"]]
  assert [row[4:] for row in rows] == [["12.0", "0.25"]] * 2
