"""The dataclass-generated CLI."""

import dataclasses
import operator
import re
import sys
from dataclasses import dataclass, field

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
    (["--ppo.gae-lambda", "1.5"], "PPOConfig.gae_lambda must be in [0, 1], got 1.5"),
    (["--ppo.value-lr", "0"], "PPOConfig.value_lr must be > 0, got 0.0"),
    (["--ppo.grad-clip", "0"], "PPOConfig.grad_clip must be > 0, got 0.0"),
    # the batch itself is named, not the default minibatch (2048) that a batch of 0 would then break
    (["--ppo.batch", "0"], "PPOConfig.batch must be >= 1, got 0"),
    (["--gecode.top-n", "0"], "GeCodeConfig.top_n must be >= 1, got 0"),
    (["--nconmax", "0"], "TrainConfig.nconmax must be None or >= 1, got 0"),
    (["--njmax", "0"], "TrainConfig.njmax must be None or >= 1, got 0"),
    (["--interactions", "0"], "TrainConfig.interactions must be >= 1, got 0"),
    (["--log-every", "0"], "TrainConfig.log_every must be >= 1, got 0"),
    (["--checkpoint-every", "0"], "TrainConfig.checkpoint_every must be >= 1, got 0"),
    (["--eval-episodes", "0"], "TrainConfig.eval_episodes must be >= 1, got 0"),
    # a number after a `--flag=value` token is no value of that flag
    (["--ppo.clip=0.1", "-5"], "unrecognized arguments: -5"),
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
  ("cls", "argv", "name", "value"),
  [
    (TrainConfig, ["--ppo.gamma", "1"], "ppo.gamma", 1.0),  # [0, 1] is closed at both ends
    (TrainConfig, ["--ppo.gae-lambda", "0"], "ppo.gae_lambda", 0.0),
    (TrainConfig, ["--ppo.batch", "64", "--ppo.minibatch", "64"], "ppo.minibatch", 64),  # minibatch <= batch
    (TrainConfig, ["--gecode.tau-sim", "-1"], "gecode.tau_sim", -1.0),  # a cosine similarity in [-1, 1]
    (TrainConfig, ["--gecode.tau-sim", "1"], "gecode.tau_sim", 1.0),
    (TrainConfig, ["--gecode.min-hits", "0"], "gecode.min_hits", 0),  # >= 0
    (TrainConfig, ["--gecode.lambda-hit", "0"], "gecode.lambda_hit", 0.0),  # >= 0: no proximity reward
    (TrainConfig, ["--gecode.eta", "1"], "gecode.eta", 1.0),  # (0, 1]
    (TrainConfig, ["--gecode.window-steps", "0"], "gecode.window_steps", 0),  # 0: every epoch an episode finished
    (TrainConfig, ["--eval-every", "0"], "eval_every", 0),  # README: "--eval-every epochs (100; 0: never)"
    (RAERunConfig, ["--eval-size", "2"], "eval_size", 2),  # >= 2 (1-NN needs a neighbour)
  ],
)
def test_range_boundaries_are_accepted(cls, argv, name, value):
  assert operator.attrgetter(name)(parse_config(cls, argv)) == value


@pytest.mark.parametrize(
  ("fields", "message"),
  [
    ({"algo": "ppo"}, "TrainConfig.algo must be one of bodygen, gecode, got 'ppo'"),
    ({"matmul": "medium"}, "TrainConfig.matmul must be one of highest, high, got 'medium'"),
    ({"num_worlds": True}, "TrainConfig.num_worlds must be None or an integer, got True"),
    ({"seed": 1.5}, "TrainConfig.seed must be an integer, got 1.5"),
    ({"step_graph": 1}, "TrainConfig.step_graph must be None or a bool, got 1"),
    ({"run_dir": None}, "TrainConfig.run_dir must be a string, got None"),
    # the type is checked before the range rule: a string is named, not compared (`"4" >= 1`)
    ({"num_worlds": "4"}, "TrainConfig.num_worlds must be None or an integer, got '4'"),
    ({"interactions": "many"}, "TrainConfig.interactions must be an integer, got 'many'"),
    # nested configs are checked too: a dict or None would fail later, far from the call
    ({"ppo": {"batch": 10}}, "TrainConfig.ppo must be a PPOConfig, got {'batch': 10}"),
    ({"gecode": None}, "TrainConfig.gecode must be a GeCodeConfig, got None"),
    ({"device": ""}, "TrainConfig.device must be None (the default device) or a torch device such as cpu"),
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
  with pytest.raises(ValueError, match=r"PPOConfig.clip must be a real number, got True"):  # a bool is no number
    PPOConfig(clip=True)
  with pytest.raises(ValueError, match=r"GeCodeConfig.tau_sim must be a real number, got False"):
    GeCodeConfig(tau_sim=False)
  with pytest.raises(ValueError, match=r"RAERunConfig.task must be one of crawler, stepper, "):
    RAERunConfig(task="nope")
  with pytest.raises(ValueError, match=r"RAERunConfig.token_dim must be a positive multiple of heads \(3\), got 128"):
    RAERunConfig(heads=3)
  with pytest.raises(ValueError, match=r"RAERunConfig.heads must be >= 1, got 0"):  # not token_dim % 0
    RAERunConfig(heads=0)
  with pytest.raises(ValueError, match=r"RAERunConfig.device must be None \(the default device\) or a torch device"):
    RAERunConfig(device="")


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
  # README: GeCode is the default algorithm, evaluation every 100 epochs, CUDA-graphed minibatch steps unless
  # --no-ppo.cuda-graphs, packed rows unless --no-ppo.pack-rows, the step graph wherever available (resolved by
  # train.resolve), the ablation flags --no-gecode.gene2body --no-gecode.gene2brain --gecode.direct-concat
  # --no-gecode.gene-update (so on, on, off, on); the paper's 50 M interactions (1000 epochs of 50 000)
  cfg = TrainConfig()
  assert (cfg.algo, cfg.eval_every, cfg.interactions) == ("gecode", 100, 50_000_000)
  assert (cfg.ppo.cuda_graphs, cfg.ppo.pack_rows, cfg.paper_variant, cfg.step_graph) == (True, True, False, None)
  genes = cfg.gecode
  assert (genes.gene2body, genes.gene2brain, genes.direct_concat, genes.gene_update) == (True, True, False, True)


def test_parse_config_reads_sys_argv_after_the_program_name(monkeypatch):
  monkeypatch.setattr(sys, "argv", ["python -m gecode_warp.train", "--seed", "4", "--ppo.clip", "0.1"])
  cfg = parse_config(TrainConfig)
  assert (cfg.seed, cfg.ppo.clip) == (4, 0.1)


@dataclass(kw_only=True)
class _Inner:
  rate: float = field(metadata={"help": "a rate"}, default=0.5)


@dataclass(kw_only=True)
class _Middle:
  inner: _Inner = field(default_factory=_Inner)


@dataclass(kw_only=True)
class _Outer:
  middle: _Middle = field(default_factory=_Middle)


def test_dataclasses_nested_twice_get_dotted_flags():
  """cli: "(nested) config dataclasses: one flag per field" -- a field two levels down is `--middle.inner.rate`."""
  assert parse_config(_Outer, ["--middle.inner.rate", "0.25"]).middle.inner.rate == 0.25
  assert parse_config(_Outer, []) == _Outer()
