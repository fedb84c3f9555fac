"""Typed configuration of a training run; every field is a CLI flag (`gecode_warp.cli`).

Defaults are BodyGen's recipe [12.1] and the paper's hyper-parameter table.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from .cli import field_type
from .tasks import TASK_NAMES

_Rule = tuple[Callable[[Any], bool], str]  # (test of a field's value, what the test asks for)
_POSITIVE: _Rule = (lambda v: v > 0, "> 0")
_COUNT: _Rule = (lambda v: v >= 1, ">= 1")
_NON_NEGATIVE: _Rule = (lambda v: v >= 0, ">= 0")
_FRACTION: _Rule = (lambda v: 0 <= v <= 1, "in [0, 1]")
_TASK: _Rule = (lambda v: v in TASK_NAMES, f"one of {', '.join(TASK_NAMES)}")
_DEVICE: _Rule = (lambda v: v is None or v != "", "None (the default device) or a torch device such as cpu or cuda:0")


# the Morphogene hyper-parameters, shared by the CLI's `GeCodeConfig` and the algorithm's `MorphogeneConfig`
_GENE_RULES: dict[str, _Rule] = {
  "num_genes": _COUNT,
  "tau_sim": (lambda v: -1 <= v <= 1, "a cosine similarity in [-1, 1]"),
  "lambda_hit": _NON_NEGATIVE,
  "eta": (lambda v: 0 < v <= 1, "in (0, 1]"),
  "min_hits": _NON_NEGATIVE,
  "top_n": _COUNT,
  "temperature": _POSITIVE,
}


def _help(text: str, **kw):
  return field(metadata={"help": text}, **kw)


def _optional(rule: _Rule) -> _Rule:
  return (lambda v: v is None or rule[0](v), f"None or {rule[1]}")


_TYPES: dict[type, _Rule] = {
  bool: (lambda v: isinstance(v, bool), "a bool"),
  int: (lambda v: isinstance(v, numbers.Integral) and not isinstance(v, bool), "an integer"),
  float: (lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool), "a real number"),
  str: (lambda v: isinstance(v, str), "a string"),
}


def _type_rule(annotation) -> _Rule | None:
  """The rule of a field's annotation: its base type (a nested config's class), or its Literal's choices (None allowed
  where optional)."""
  base, choices = field_type(annotation)
  if choices is not None:
    rule = (lambda v: v in choices, "one of " + ", ".join(map(str, choices)))
  elif base in _TYPES:
    rule = _TYPES[base]
  elif dataclasses.is_dataclass(base):
    rule = (lambda v: isinstance(v, base), f"a {base.__name__}")
  else:
    return None
  return _optional(rule) if type(None) in typing.get_args(annotation) else rule


def _check(cfg, **rules: _Rule) -> None:
  """Raise ValueError naming the first field of `cfg` whose value is not of its annotated type (or choices), then the
  first whose value breaks its rule in `rules` (NaN and infinities break every rule)."""
  hints = typing.get_type_hints(type(cfg))
  typed = {f.name: _type_rule(hints[f.name]) for f in dataclasses.fields(cfg)}
  _apply(cfg, {name: rule for name, rule in typed.items() if rule is not None}, finite=False)
  _apply(cfg, rules, finite=True)


def _apply(cfg, rules: dict[str, _Rule], finite: bool) -> None:
  for name, (test, wording) in rules.items():
    value = getattr(cfg, name)
    if not test(value) or (finite and isinstance(value, float) and not math.isfinite(value)):
      raise ValueError(f"{type(cfg).__name__}.{name} must be {wording}, got {value!r}")


@dataclass(kw_only=True)
class PPOConfig:
  """PPO exactly as BodyGen's recipe [12.1-12.5]."""

  gamma: float = _help("discount of the control-stage GAE", default=0.995)
  gae_lambda: float = _help("GAE lambda", default=0.95)
  clip: float = _help("PPO ratio clip epsilon", default=0.2)
  policy_lr: float = _help("Adam learning rate of the policy", default=5e-5)
  value_lr: float = _help("Adam learning rate of the critic", default=3e-4)
  grad_clip: float = _help("global gradient-norm clip, applied to actor and critic separately", default=40.0)
  passes: int = _help("passes (PPO epochs) over each batch", default=10)
  minibatch: int = _help("minibatch size; each pass is shuffled, then ordered by stage", default=2048)
  batch: int = _help("transitions per epoch (num_worlds x horizon; the horizon is derived)", default=50_000)
  cuda_graphs: bool = _help(
    "replay the update's minibatch steps as CUDA graphs, one per set of stages a minibatch holds (mixed-stage ones run"
    " every stage's networks on the whole minibatch; CUDA and one process only)",
    default=True,
  )
  pack_rows: bool = _help(
    "run the update's per-row transformer layers on valid limb rows only (same numbers; the update 1.2x as fast on an"
    " H100; --no-ppo.pack-rows runs them padded)",
    default=True,
  )
  bf16_autocast: bool = _help(
    "run the policy and critic networks under bfloat16 autocast (rollout, batch values and update; log-probabilities,"
    " losses, parameters and optimiser states stay float32; opt-in; with --matmul high and compiled networks, Crawler"
    " trained at 49k steps/s on an H100 against 32k in float32)",
    default=False,
  )
  compile: bool | None = _help(
    "torch.compile the policy and critic evaluations of the update's fixed-shape minibatch steps (forward and"
    " backward; each stage compiles in its first steps, and once more when the packed row capacity first changes: two"
    " pauses of about a minute in an H100 run, whose bfloat16 update then ran 2.0x as fast; default: on with CUDA,"
    " --no-ppo.compile runs them eagerly)",
    default=None,
  )
  critic_stream: bool = _help(
    "run each minibatch step's critic step on a second CUDA stream, concurrently with its actor step (their small"
    " kernels leave most of the GPU idle; the same numbers; a bfloat16 update of eager networks 1.26x as fast on an"
    " H100; CUDA only, elsewhere both run in turn)",
    default=True,
  )

  def __post_init__(self):
    _check(
      self,
      gamma=_FRACTION,
      gae_lambda=_FRACTION,
      clip=_POSITIVE,
      policy_lr=_POSITIVE,
      value_lr=_POSITIVE,
      grad_clip=_POSITIVE,
      passes=_COUNT,
      minibatch=_COUNT,
      batch=_COUNT,
    )
    if self.minibatch > self.batch:
      raise ValueError(f"PPOConfig.minibatch must be <= batch ({self.batch}), got {self.minibatch}")


@dataclass(kw_only=True)
class GeCodeConfig:
  """GeCode's Morphogene settings [13.6] and the paper's ablations."""

  encoder: str | None = _help(
    "frozen RAE encoder of the task (default: runs/rae/<task>/encoder.pt, where python -m gecode_warp.rae writes it)",
    default=None,
  )
  num_genes: int = _help("initial Morphogene count N_G", default=5)
  tau_sim: float = _help("cosine similarity threshold of a hit", default=0.4)
  lambda_hit: float = _help("proximity reward of a hit", default=1000.0)
  eta: float = _help("Morphogene update rate", default=0.1)
  min_hits: int = _help("minimum hits per judgment window to keep an anchor (H_min)", default=5)
  top_n: int = _help(
    "best hit returns averaged into an anchor's score q (N_top; fewer if it has fewer hits: the paper keeps"
    " N_top <= H_min)",
    default=5,
  )
  temperature: float = _help("softmax temperature of the sampling distribution p = softmax(q / T)", default=1.0)
  window_steps: int | None = _help(
    "transitions of finished episodes per anchor judgment (move, eliminate, resample): the pool gathers episodes"
    " over epochs until their lengths sum to this (default: one epoch's transitions over all ranks, the paper's"
    " epoch of whole episodes; 0: every epoch in which an episode finished)",
    default=None,
  )
  gene2body: bool = _help("condition the design policy on the Morphogene", default=True)
  gene2brain: bool = _help("condition the control policy on the Morphogene", default=True)
  direct_concat: bool = _help("ablation: concatenate the Morphogene itself instead of AdaConcat", default=False)
  gene_update: bool = _help("move, eliminate and resample anchors (at every judgment, see window_steps)", default=True)

  def __post_init__(self):
    _check(self, **_GENE_RULES, window_steps=_optional(_NON_NEGATIVE))


@dataclass(kw_only=True)
class TrainConfig:
  """One co-design training run."""

  task: str = _help("task name (crawler, stepper, ..., walker-hard)", default="crawler")
  paper_variant: bool = _help(
    "the paper's version of the task where it disagrees with the code (spec section 11): Stepper's 0.04 s control"
    " interval and ground-relative termination, the frozen torso offset of the planar tasks and Swimmer, Pusher's"
    " box-centre cube point (default: the code's versions)",
    default=False,
  )
  algo: Literal["bodygen", "gecode"] = _help(
    "learning algorithm (gecode needs the task's RAE encoder, see --gecode.encoder)", default="gecode"
  )
  num_worlds: int | None = _help("parallel worlds (default: 4096 on CUDA, 16 on CPU)", default=None)
  device: str | None = _help("torch device (default: cuda if available, else cpu)", default=None)
  step_graph: bool | None = _help(
    "replay each env step from one CUDA graph, with the eager step's numbers (default: on with CUDA;"
    " --no-step-graph steps eagerly)",
    default=None,
  )
  nconmax: int | None = _help(
    "contacts per world the physics holds (default: slots + 16); raise it if the log reports physics overflows",
    default=None,
  )
  njmax: int | None = _help(
    "constraint rows per world the physics holds (default: 8 x slots + nv); raise it if the log reports physics"
    " overflows",
    default=None,
  )
  matmul: Literal["highest", "high"] = _help(
    "float32 matmul precision, set process-wide by torch.set_float32_matmul_precision: highest (full fp32) or high"
    " (TF32 tensor cores on CUDA GPUs that have them; no effect on CPU)",
    default="highest",
  )
  seed: int = _help("random seed", default=0)
  interactions: int = _help("total environment transitions to train for (over all ranks)", default=50_000_000)
  run_dir: str = _help("directory of this run (config, checkpoints, TensorBoard events)", default="runs/default")
  log_every: int = _help("epochs between log lines (and host transfers of logging scalars)", default=1)
  checkpoint_every: int = _help("epochs between checkpoints", default=10)
  resume: str | None = _help("continue the run in this run directory from its last checkpoint", default=None)
  eval: str | None = _help(
    "evaluate this checkpoint file deterministically instead of training; the best designs are written as MJCF to"
    " eval/best_<k>.xml beside it",
    default=None,
  )
  eval_episodes: int = _help("episodes per deterministic evaluation", default=64)
  eval_every: int = _help(
    "epochs between deterministic evaluations logged during training (BodyGen's exec_R_eps, TensorBoard"
    " eval/return; each runs --eval-episodes episodes in a fresh env, seconds on a GPU; 0: never)",
    default=100,
  )
  ppo: PPOConfig = field(default_factory=PPOConfig)
  gecode: GeCodeConfig = field(default_factory=GeCodeConfig)

  def __post_init__(self):
    _check(
      self,
      task=_TASK,
      device=_DEVICE,
      num_worlds=_optional(_COUNT),
      nconmax=_optional(_COUNT),
      njmax=_optional(_COUNT),
      interactions=_COUNT,
      log_every=_COUNT,
      checkpoint_every=_COUNT,
      eval_episodes=_COUNT,
      eval_every=_NON_NEGATIVE,
    )
