"""`bench/codesign_table.py`, the GeCode-vs-BodyGen table of BENCHMARKS.md: its arithmetic on run directories with
controlled TensorBoard wall times and anchor records, and its usage errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tensorboard.summary.writer import event_file_writer
from torch.utils.tensorboard import SummaryWriter

ROOT = Path(__file__).resolve().parents[1]


def _fake_run(path: Path, cfg: dict, scalars: dict, start: float, genes: list | None = None) -> Path:
  """A run directory as `gecode_warp.train` leaves it: config.json, TensorBoard events whose file was created at
  `start` ({tag: [(step, value, wall time)]}) and, for GeCode, genes.jsonl records with the anchors' alive flags."""
  path.mkdir()
  (path / "config.json").write_text(json.dumps(cfg))
  with pytest.MonkeyPatch.context() as patch:
    patch.setattr(event_file_writer.time, "time", lambda: start)  # the file-version event: the start of training
    writer = SummaryWriter(str(path))
  for tag, series in scalars.items():
    for step, value, wall in series:
      writer.add_scalar(tag, value, step, walltime=wall)
  writer.close()
  if genes is not None:
    (path / "genes.jsonl").write_text("".join(json.dumps({"epoch": i, "alive": a}) + "\n" for i, a in enumerate(genes)))
  return path


def run_table(*args) -> subprocess.CompletedProcess:
  """`python bench/codesign_table.py *args`, its output captured."""
  return subprocess.run(
    [sys.executable, str(ROOT / "bench" / "codesign_table.py"), *map(str, args)],
    capture_output=True,
    text=True,
    check=False,
  )


def table_cells(markdown: str) -> list[list[str]]:
  """The stripped cells of each line of a markdown table."""
  return [[c.strip() for c in line.strip("|").split("|")] for line in markdown.splitlines()]


def test_codesign_table_arithmetic(tmp_path):
  """A GeCode run of batch 50 on 16 worlds: the horizon is ceil(50 / 16) = 4, so an epoch is 64 transitions, not 50.
  Ten epochs logged at steps 64 k, at wall times 1005 + k, in an event file created at 1000: 640 steps // 64 = 10
  epochs, wall s 1015 - 1000 = 15, train steps/s (640 - 64) / (1015 - 1006) = 64. Returns logged where episodes ended
  (steps 128, 320, 384, 512, 576, 640: 10 .. 60): at 50% the first logged epoch at or after 320 is 320 (20.0), at 90%
  the one at 576 (50.0); the last 3 average (40 + 50 + 60) / 3 = 50.0, their limbs (6 + 7 + 8) / 3 = 7.0. Eval return:
  the last (200.0). Live anchors: the last genes.jsonl record's 2 alive of 5. A run of one logged epoch reports its
  logged rate (123); a run with no logged epoch is a full row of dashes."""
  cfg = {"algo": "gecode", "task": "crawler", "num_worlds": 16, "device": "cuda:0", "seed": 7, "ppo": {"batch": 50}}
  ret_steps = [128, 320, 384, 512, 576, 640]
  scalars = {
    "perf/steps_per_s": [(64 * k, 1.0, 1005.0 + k) for k in range(1, 11)],
    "episode/return": [(s, 10.0 * (i + 1), 1005.0 + s / 64) for i, s in enumerate(ret_steps)],
    "design/limbs": [(s, 3.0 + i, 1005.0 + s / 64) for i, s in enumerate(ret_steps)],
    "eval/return": [(320, 100.0, 1010.0), (640, 200.0, 1015.0)],
  }
  alive = [[True] * 5, [True, False, True, False, False]]
  full = _fake_run(tmp_path / "full", cfg, scalars, 1000.0, alive)
  one = _fake_run(tmp_path / "one", {**cfg, "algo": "bodygen"}, {"perf/steps_per_s": [(64, 123.0, 1006.0)]}, 1000.0)
  empty = _fake_run(tmp_path / "empty", {**cfg, "algo": "bodygen"}, {}, 1000.0)
  result = run_table(full, one, empty, "--at", "0.5", "0.9", "--last", "3")
  assert result.returncode == 0, result.stderr
  cells = table_cells(result.stdout)
  head = ["run", "algo", "task", "worlds", "device", "seed", "epochs", "env steps", "wall s", "train steps/s"]
  head += ["return at 50%", "return at 90%", "return, last 3", "limbs, last 3", "eval return", "live anchors"]
  assert cells[0] == head
  assert cells[2][:10] == ["full", "gecode", "crawler", "16", "cuda:0", "7", "10", "640", "15", "64"]
  assert cells[2][10:] == ["20.0", "50.0", "50.0", "7.0", "200.0", "2"]
  assert cells[3][:10] == ["one", "bodygen", "crawler", "16", "cuda:0", "7", "1", "64", "6", "123"]
  assert cells[4] == ["empty", "bodygen", "crawler", "16", "cuda:0", "7"] + ["-"] * 10
  assert "empty: no logged epoch in its TensorBoard events" in result.stderr


@pytest.mark.parametrize(
  ("argv", "message"),
  [
    (["--at", "0"], "--at fractions must be in (0, 1], got [0.0]"),
    (["--at", "1.5"], "--at fractions must be in (0, 1], got [1.5]"),
    (["--last", "0"], "--last must be >= 1, got 0"),
  ],
)
def test_codesign_table_usage_errors(tmp_path, argv, message):
  (tmp_path / "config.json").write_text("{}")
  result = run_table(tmp_path, *argv)
  assert result.returncode == 2 and message in result.stderr
