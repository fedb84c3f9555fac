"""The dataclass-generated CLI."""

import dataclasses
import re

import pytest

from gecode_warp.cli import parse_config
from gecode_warp.config import GeCodeConfig, PPOConfig, TrainConfig
from gecode_warp.morphogene.genes import MorphogeneConfig
from gecode_warp.morphogene.rae import RAEConfig
from gecode_warp.rae import RAERunConfig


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
  out = " ".join(capsys.readouterr().out.split())  # argparse wraps the help texts
  for flag in ("--task", "--num-worlds", "--ppo.gamma", "--ppo.minibatch", "--resume", "--eval"):
    assert flag in out
  assert "discount of the control-stage GAE (default: 0.995)" in out
  # a help text that words its default keeps it alone
  assert "(default: 4096 on CUDA, 16 on CPU)" in out and "16 on CPU) (default" not in out


@pytest.mark.parametrize(
  ("argv", "message"),
  [
    (["--num-worlds", "0"], "TrainConfig.num_worlds must be None or >= 1, got 0"),
    (["--task", "nope"], "TrainConfig.task must be one of crawler, stepper,"),
    (["--ppo.minibatch", "0"], "PPOConfig.minibatch must be >= 1, got 0"),
    (["--ppo.gamma", "nan"], "PPOConfig.gamma must be in [0, 1], got nan"),
    (["--ppo.policy-lr", "-1e-4"], "PPOConfig.policy_lr must be > 0, got -0.0001"),
    (["--ppo.policy-lr=-1E-4"], "PPOConfig.policy_lr must be > 0, got -0.0001"),
    (["--ppo.policy-lr", "inf"], "PPOConfig.policy_lr must be > 0, got inf"),
    (["--ppo.minibatch", "20", "--ppo.batch", "10"], "PPOConfig.minibatch must be <= batch (10), got 20"),
    (["--gecode.lambda-hit", "inf"], "GeCodeConfig.lambda_hit must be >= 0, got inf"),
    (["--gecode.eta", "0"], "GeCodeConfig.eta must be in (0, 1], got 0.0"),
    (["--gecode.window-steps=-1"], "GeCodeConfig.window_steps must be None or >= 0, got -1"),
    (["--gecode.temperature", "0"], "GeCodeConfig.temperature must be > 0, got 0.0"),
    (["--ppo.clip", "0"], "PPOConfig.clip must be > 0, got 0.0"),
  ],
)
def test_out_of_range_values_are_usage_errors(capsys, argv, message):
  with pytest.raises(SystemExit) as exit_info:
    parse_config(TrainConfig, argv, prog="python -m gecode_warp.train")
  assert exit_info.value.code == 2
  err = capsys.readouterr().err
  assert message in err
  assert "usage:" not in err and err.endswith("(`python -m gecode_warp.train --help` lists every flag)\n")


@pytest.mark.parametrize(
  ("fields", "message"),
  [
    ({"algo": "ppo"}, "TrainConfig.algo must be one of bodygen, gecode, got 'ppo'"),
    ({"matmul": "medium"}, "TrainConfig.matmul must be one of highest, high, got 'medium'"),
    ({"num_worlds": True}, "TrainConfig.num_worlds must be None or an integer, got True"),
    ({"seed": 1.5}, "TrainConfig.seed must be an integer, got 1.5"),
    ({"step_graph": 1}, "TrainConfig.step_graph must be a bool, got 1"),
    ({"run_dir": None}, "TrainConfig.run_dir must be a string, got None"),
    ({"step_graph": True, "task": "terraincrosser"}, "TrainConfig.step_graph is not available for terraincrosser"),
  ],
)
def test_train_config_checks_types_and_choices_when_built_in_code(fields, message):
  with pytest.raises(ValueError, match=re.escape(message)):
    TrainConfig(**fields)


def test_configs_reject_bad_values_when_built_in_code():
  with pytest.raises(ValueError, match=r"PPOConfig.passes must be >= 1, got 0"):
    PPOConfig(passes=0)
  with pytest.raises(ValueError, match=r"GeCodeConfig.num_genes must be >= 1, got 0"):
    dataclasses.replace(GeCodeConfig(), num_genes=0)
  with pytest.raises(ValueError, match=r"MorphogeneConfig.eta must be in \(0, 1\], got 2"):
    MorphogeneConfig(eta=2)
  with pytest.raises(ValueError, match=r"PPOConfig.passes must be an integer, got 2.5"):
    PPOConfig(passes=2.5)
  with pytest.raises(ValueError, match=r"GeCodeConfig.gene2body must be a bool, got 'no'"):
    GeCodeConfig(gene2body="no")
  with pytest.raises(ValueError, match=r"RAEConfig.token_dim must be a positive multiple of heads \(3\), got 128"):
    RAEConfig(heads=3)
  with pytest.raises(ValueError, match=r"RAERunConfig.eval_size must be >= 2"):
    RAERunConfig(eval_size=1)
  with pytest.raises(ValueError, match=r"RAERunConfig.spearman_pairs must be >= 1, got 0"):
    RAERunConfig(spearman_pairs=0)


def test_learning_defaults_are_the_papers_table():
  """Paper App. Hyperparameters and spec 12.1 / 13.6: PPO gamma 0.995, lambda_GAE 0.95, clip 0.2, Adam lr 5e-5 (actor)
  and 3e-4 (critic), gradient-norm clip 40, 10 passes, minibatch 2048, batch 50 000; GeCode N_G 5, tau_sim 0.4,
  lambda_hit 1000, eta 0.1, H_min 5, N_top 5, temperature 1 -- in the CLI's GeCodeConfig and in MorphogeneConfig."""
  ppo = PPOConfig()
  assert (ppo.gamma, ppo.gae_lambda, ppo.clip, ppo.policy_lr, ppo.value_lr) == (0.995, 0.95, 0.2, 5e-5, 3e-4)
  assert (ppo.grad_clip, ppo.passes, ppo.minibatch, ppo.batch) == (40.0, 10, 2048, 50_000)
  for genes in (GeCodeConfig(), MorphogeneConfig()):
    assert (genes.num_genes, genes.tau_sim, genes.lambda_hit, genes.eta) == (5, 0.4, 1000.0, 0.1)
    assert (genes.min_hits, genes.top_n, genes.temperature) == (5, 5, 1.0)
