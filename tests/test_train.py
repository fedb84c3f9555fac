"""A short CPU training run, its artefacts, exact resume and deterministic evaluation."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gecode_warp.config import TrainConfig
from gecode_warp.train import CHECKPOINT, Trainer, main

ROOT = Path(__file__).resolve().parents[1]
ARGS = [
  "--algo",
  "bodygen",
  "--task",
  "cheetah",
  "--num-worlds",
  "6",
  "--ppo.batch",
  "60",
  "--ppo.minibatch",
  "32",
  "--ppo.passes",
  "2",
  "--seed",
  "3",
]


def params(path):
  state = torch.load(path, map_location="cpu", weights_only=False)
  return state, torch.cat(
    [p.flatten() for p in state["policy"].values()] + [p.flatten() for p in state["critic"].values()]
  )


def test_training_run_writes_artefacts_and_resumes_exactly(tmp_path, capsys):
  straight, split = tmp_path / "straight", tmp_path / "split"
  main(ARGS + ["--interactions", "240", "--run-dir", str(straight)])
  out = capsys.readouterr().out
  assert "epoch     4" in out and "steps/s" in out and "return" in out
  assert json.loads((straight / "config.json").read_text())["task"] == "cheetah"
  assert any(p.name.startswith("events.out.tfevents") for p in straight.iterdir())
  table = subprocess.run(
    [sys.executable, str(ROOT / "bench" / "codesign_table.py"), str(straight), "--at", "0.5"],
    capture_output=True,
    text=True,
    check=True,
  ).stdout
  cells = [c.strip() for c in table.splitlines()[2].strip("|").split("|")]
  assert cells[:4] + cells[6:8] == ["straight", "bodygen", "cheetah", "6", "4", "240"]  # read from the run's events
  state, final = params(straight / CHECKPOINT)
  assert state["epoch"] == 4 and state["interactions"] == 240
  # the same run stopped after 2 epochs and resumed gives the same networks
  main(ARGS + ["--interactions", "120", "--run-dir", str(split)])
  state, _ = params(split / CHECKPOINT)
  state["config"]["interactions"] = 240  # extend the run's target and continue
  torch.save(state, split / CHECKPOINT)
  main(["--resume", str(split)])
  state, resumed = params(split / CHECKPOINT)
  assert state["epoch"] == 4
  torch.testing.assert_close(resumed, final, rtol=0, atol=0)


def test_deterministic_evaluation_exports_designs(tmp_path, capsys):
  run = tmp_path / "run"
  flags = [
    "--interactions",
    "60",
    "--run-dir",
    str(run),
    "--eval-every",
    "1",
    "--eval-episodes",
    "2",
    "--matmul",
    "high",
  ]
  try:
    main(ARGS + flags)
    assert torch.get_float32_matmul_precision() == "high"
  finally:
    torch.set_float32_matmul_precision("highest")
  assert json.loads((run / "config.json").read_text())["matmul"] == "high"
  assert "deterministic return" in capsys.readouterr().out
  main(["--eval", str(run / CHECKPOINT), "--eval-episodes", "3"])
  out = capsys.readouterr().out
  assert "deterministic evaluation over 3 episodes: mean return" in out
  xml = (run / "eval" / "best_0.xml").read_text()
  assert xml.startswith("<mujoco") and "<motor" in xml


def test_paper_variant_trains_the_papers_task(tmp_path):
  """--paper-variant runs the paper's version of the task (spec section 11), in training and in evaluation."""
  base = {"algo": "bodygen", "num_worlds": 2, "run_dir": str(tmp_path)}
  code = Trainer(TrainConfig(task="stepper", **base))
  paper = Trainer(TrainConfig(task="stepper", paper_variant=True, **base))
  assert code.env.spec.timestep * code.env.spec.frame_skip == pytest.approx(0.008)
  assert paper.env.spec.timestep * paper.env.spec.frame_skip == pytest.approx(0.04)
  assert paper.env.spec.height_reference == "ground"
  assert paper.spec is paper.env.spec
