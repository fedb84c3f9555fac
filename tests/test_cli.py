"""The dataclass-generated CLI."""

import pytest

from gecode_warp.cli import parse_config
from gecode_warp.config import TrainConfig


def test_defaults_and_nested_flags():
  cfg = parse_config(TrainConfig, [])
  assert cfg == TrainConfig()
  cfg = parse_config(
    TrainConfig, ["--task", "walker-hard", "--num-worlds", "64", "--ppo.clip", "0.1", "--ppo.passes", "3"]
  )
  assert (cfg.task, cfg.num_worlds, cfg.ppo.clip, cfg.ppo.passes) == ("walker-hard", 64, 0.1, 3)


def test_bad_values_are_rejected(capsys):
  with pytest.raises(SystemExit):
    parse_config(TrainConfig, ["--algo", "nope"])
  assert "invalid choice: 'nope'" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    parse_config(TrainConfig, ["--num-worlds", "many"])


def test_help_lists_every_field(capsys):
  with pytest.raises(SystemExit):
    parse_config(TrainConfig, ["--help"])
  out = capsys.readouterr().out
  for flag in ("--task", "--num-worlds", "--ppo.gamma", "--ppo.minibatch", "--resume", "--eval"):
    assert flag in out
  assert "discount of the control-stage GAE (default: 0.995)" in out
