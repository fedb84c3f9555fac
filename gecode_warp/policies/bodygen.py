"""BodyGen's policy and critic [12.2]: one `LimbTransformer` per stage over the limbs of each robot.

Every method takes the env's observation after the observation normaliser [12.3]:
  obs_rows: [B, L, D] float rows [depth one-hot | simulator block | latents] [6.1],
  index: [B, L] int64 path index (< 256), valid: [B, L] bool (row 0, the root, always valid),
  stage: [B] int64, 0 topology, 1 attribute, 2 control.
Each state uses only its own stage's network. Its log-probability (and entropy) is the sum over its valid rows and
every dimension of its stage's distribution, the root's unused samples and the pad attribute dimensions included;
padded rows contribute nothing [12.2].
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from torch import nn
from torch.distributions import Categorical, Distribution, Independent, Normal

from ..env import STAGE_ATTRIBUTE, STAGE_CONTROL, STAGE_TOPOLOGY, EnvActions
from ..morphogene.genes import AdaConcat
from ..tasks import TaskSpec
from .transformer import LimbTransformer

STAGES = (STAGE_TOPOLOGY, STAGE_ATTRIBUTE, STAGE_CONTROL)
NUM_TOPOLOGY_CLASSES = 3
NUM_ATTRIBUTES = 5


def _scaled_linear(d_in: int, d_out: int) -> nn.Linear:
  """Linear with its default-initialised weights x0.1 and bias 0 [12.2]."""
  layer = nn.Linear(d_in, d_out)
  with torch.no_grad():
    layer.weight.mul_(0.1)
    layer.bias.zero_()
  return layer


def _keep(x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
  """x where `keep` (a bool prefix of x's shape, broadcast over the trailing dims) is True, else 0."""
  return torch.where(keep.reshape(keep.shape + (1,) * (x.dim() - keep.dim())), x, 0)


def _valid_sum(per_limb: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
  """[B, L] per-limb values summed over the valid rows -> [B]."""
  return _keep(per_limb, valid).sum(dim=-1)


def _full(x: torch.Tensor) -> torch.Tensor:
  """x in float32 if autocast left it in a 16-bit float type, else unchanged (float32 and float64 networks)."""
  return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x


def _stage_action(actions: EnvActions, stage: int) -> torch.Tensor:
  """The part of `actions` that `stage` uses: topology [B, L], attributes [B, L, 5] or control [B, L]."""
  return (actions.topology, actions.attributes, actions.control)[stage]


def _draw(dist: Distribution, deterministic: bool) -> torch.Tensor:
  """One action per limb: the mode (Gaussian mean, argmax class) or a sample, without a host sync.

  Classes are drawn by Gumbel-max rather than `Categorical.sample`, whose `torch.multinomial` syncs on CUDA.
  """
  if deterministic:
    return dist.mode
  if isinstance(dist, Categorical):
    return (dist.logits - torch.empty_like(dist.logits).exponential_().log()).argmax(dim=-1)
  return dist.sample()


@dataclass(frozen=True)
class GeneConditioning:
  """Which stacks a Morphogene conditions (GeCode [13.3]); None everywhere means plain BodyGen.

  Attributes:
    gene_dim: Morphogene width g.
    stages: the stages whose stacks get an AdaConcat condition (Gene2Body: 0, 1; Gene2Brain: 2).
    direct: the Direct-Concat ablation (every limb gets G itself).
  """

  gene_dim: int = 32
  stages: tuple[int, ...] = STAGES
  direct: bool = False


def _conditioned_stack(
  d_in: int, stage: int, genes: GeneConditioning | None
) -> tuple[LimbTransformer, nn.Module | None]:
  if genes is None or stage not in genes.stages:
    return LimbTransformer(d_in), None
  return LimbTransformer(d_in, cond_dim=genes.gene_dim), AdaConcat(genes.gene_dim, direct=genes.direct)


def _condition(
  net: nn.Module, stage: int, gene: torch.Tensor | None, index: torch.Tensor
) -> Callable[[torch.Tensor | None], torch.Tensor] | None:
  """The AdaConcat condition of `net`'s stage stack as `LimbTransformer` takes it (None if that stack is
  unconditioned): rows -> [B, L, g] or [R, g], computed for the rows the stack runs on."""
  if not net._conditioned[stage]:
    return None
  if gene is None:
    raise ValueError(f"the stage-{stage} stack is gene-conditioned: pass gene [B, g]")
  return functools.partial(net.ada[stage], gene, index)


class BodyGenPolicy(nn.Module):
  """Topology, attribute and control policies: three independent stacks with their heads [12.2].

  The design stacks see the depth one-hot and the 5 latents (d_in = max_depth + 5), the control stack the full row
  (d_in = D). The Gaussian standard deviations are learnable, state-independent log-std vectors shared by all limbs.
  """

  def __init__(self, spec: TaskSpec, genes: GeneConditioning | None = None):
    super().__init__()
    self.max_depth = spec.max_depth
    self.topology, ada0 = _conditioned_stack(spec.design_obs_dim, STAGE_TOPOLOGY, genes)
    self.attribute, ada1 = _conditioned_stack(spec.design_obs_dim, STAGE_ATTRIBUTE, genes)
    self.control, ada2 = _conditioned_stack(spec.obs_dim, STAGE_CONTROL, genes)
    self.ada = nn.ModuleList(m if m is not None else nn.Identity() for m in (ada0, ada1, ada2))
    self._conditioned = tuple(m is not None for m in (ada0, ada1, ada2))
    width = self.control.width
    self.topology_head = nn.Linear(width, NUM_TOPOLOGY_CLASSES)
    self.attribute_head = _scaled_linear(width, NUM_ATTRIBUTES)
    self.control_head = _scaled_linear(width, 1)
    self.attribute_log_std = nn.Parameter(torch.full((NUM_ATTRIBUTES,), spec.attribute_log_std_init))
    self.control_log_std = nn.Parameter(torch.full((1,), spec.control_log_std_init))

  def stage_parameters(self, stage: int) -> list[nn.Parameter]:
    """The parameters only `stage`'s distribution uses (its stack, conditioning, head and log-std)."""
    stack, head, extra = (
      (self.topology, self.topology_head, []),
      (self.attribute, self.attribute_head, [self.attribute_log_std]),
      (self.control, self.control_head, [self.control_log_std]),
    )[stage]
    return [*stack.parameters(), *self.ada[stage].parameters(), *head.parameters(), *extra]

  def design_rows(self, obs_rows: torch.Tensor) -> torch.Tensor:
    """[B, L, D] -> [B, L, max_depth + 5]: the depth one-hot and the latents of each row [6.3]."""
    return torch.cat([obs_rows[..., : self.max_depth], obs_rows[..., -NUM_ATTRIBUTES:]], dim=-1)

  def distribution(
    self,
    stage: int,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    gene: torch.Tensor | None = None,
    capacity: int | None = None,
  ) -> Distribution:
    """Per-limb distribution of `stage`'s actions, batch shape [B, L] (padded rows included, to be masked).

    Topology: Categorical over 3 classes; attributes: Independent Normal over 5 dims; control: scalar Normal.
    `gene` [B, g] is each state's Morphogene (needed when the stage's stack is gene-conditioned); `capacity` packs
    the stack's per-row layers onto the valid rows (`LimbTransformer`). The distribution's parameters are float32
    (or the networks' float64) even under bfloat16 autocast.
    """
    cond = _condition(self, stage, gene, index)
    if stage == STAGE_TOPOLOGY:
      logits = self.topology_head(self.topology(self.design_rows(obs_rows), index, valid, cond, capacity))
      return Categorical(logits=_full(logits), validate_args=False)
    if stage == STAGE_ATTRIBUTE:
      mean = _full(self.attribute_head(self.attribute(self.design_rows(obs_rows), index, valid, cond, capacity)))
      return Independent(Normal(mean, self.attribute_log_std.exp(), validate_args=False), 1, validate_args=False)
    if stage == STAGE_CONTROL:
      mean = _full(self.control_head(self.control(obs_rows, index, valid, cond, capacity)).squeeze(-1))
      return Normal(mean, self.control_log_std.exp(), validate_args=False)
    raise ValueError(f"stage {stage} not in {STAGES}")

  def _stage_distributions(
    self,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    stage: torch.Tensor,
    gene: torch.Tensor | None = None,
  ) -> Iterator[tuple[int, torch.Tensor, Distribution]]:
    """(stage s, [K] int64 states of stage s, their distribution) for each stage present; syncs with the host."""
    for s in STAGES:
      rows = (stage == s).nonzero().squeeze(1)
      if rows.numel():
        g = None if gene is None else gene[rows]
        yield s, rows, self.distribution(s, obs_rows[rows], index[rows], valid[rows], g)

  def stage_log_prob(
    self,
    stage: int,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    action: torch.Tensor,
    gene: torch.Tensor | None = None,
    capacity: int | None = None,
  ) -> tuple[torch.Tensor, torch.Tensor]:
    """([B] log-probability, [B] entropy) of states that are all in `stage`, for their stage action part
    (topology [B, L], attributes [B, L, 5] or control [B, L]); no host sync. `capacity`: see `distribution`."""
    dist = self.distribution(stage, obs_rows, index, valid, gene, capacity)
    return _valid_sum(dist.log_prob(action), valid), _valid_sum(dist.entropy(), valid)

  def log_prob(
    self,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    stage: torch.Tensor,
    actions: EnvActions,
    gene: torch.Tensor | None = None,
  ) -> torch.Tensor:
    """[B] log-probability of `actions` (each state's stage part, [B, L, ...]) per state."""
    out = obs_rows.new_zeros(stage.shape)
    for s, rows, dist in self._stage_distributions(obs_rows, index, valid, stage, gene):
      out[rows] = _valid_sum(dist.log_prob(_stage_action(actions, s)[rows]), valid[rows])
    return out

  def entropy(
    self,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    stage: torch.Tensor,
    gene: torch.Tensor | None = None,
  ) -> torch.Tensor:
    """[B] entropy of each state's stage distribution, summed like the log-probability."""
    out = obs_rows.new_zeros(stage.shape)
    for _, rows, dist in self._stage_distributions(obs_rows, index, valid, stage, gene):
      out[rows] = _valid_sum(dist.entropy(), valid[rows])
    return out

  def sample(
    self,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    stage: torch.Tensor,
    deterministic: bool = False,
    gene: torch.Tensor | None = None,
  ) -> tuple[EnvActions, torch.Tensor]:
    """Actions of each state's stage and their [B] log-probability, evaluating each stage on its own states only.

    Returns `EnvActions` (topology [B, L] int64, attributes [B, L, 5], control [B, L]) that are 0 outside each
    state's stage part and on padded rows. Indexes by stage, so it syncs with the host; see `sample_all_stages`.
    """
    b, n = valid.shape
    actions = EnvActions(
      topology=torch.zeros(b, n, dtype=torch.int64, device=valid.device),
      attributes=obs_rows.new_zeros(b, n, NUM_ATTRIBUTES),
      control=obs_rows.new_zeros(b, n),
    )
    log_prob = obs_rows.new_zeros(b)
    for s, rows, dist in self._stage_distributions(obs_rows, index, valid, stage, gene):
      action = _keep(_draw(dist, deterministic), valid[rows])
      _stage_action(actions, s)[rows] = action
      log_prob[rows] = _valid_sum(dist.log_prob(action), valid[rows])
    return actions, log_prob

  def sample_all_stages(
    self,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    stage: torch.Tensor,
    deterministic: bool = False,
    gene: torch.Tensor | None = None,
  ) -> tuple[EnvActions, torch.Tensor]:
    """`sample` without a host sync: runs all three stacks on every state and selects by stage (for rollouts)."""
    parts, log_probs = [], []
    for s in STAGES:
      dist = self.distribution(s, obs_rows, index, valid, gene)
      action = _keep(_draw(dist, deterministic), valid)
      parts.append(_keep(action, stage == s))
      log_probs.append(_valid_sum(dist.log_prob(action), valid))
    log_prob = torch.stack(log_probs, dim=-1).gather(-1, stage[:, None]).squeeze(-1)
    return EnvActions(*parts), log_prob


class BodyGenCritic(nn.Module):
  """One value network per stage: a stack on the full row, then a per-limb MLP 64 -> 512 -> 256 (tanh after each)
  and a 0.1-scaled Linear(256 -> 1); the state value is the output at the root row [12.2].

  Only the root row's output is used, so the stack's last block and the MLP are evaluated on that row alone.
  """

  def __init__(self, spec: TaskSpec, genes: GeneConditioning | None = None):
    super().__init__()
    built = [_conditioned_stack(spec.obs_dim, s, genes) for s in STAGES]
    self.stacks = nn.ModuleList(stack for stack, _ in built)
    self.ada = nn.ModuleList(ada if ada is not None else nn.Identity() for _, ada in built)
    self._conditioned = tuple(ada is not None for _, ada in built)
    width = self.stacks[0].width
    self.heads = nn.ModuleList(
      nn.Sequential(nn.Linear(width, 512), nn.Tanh(), nn.Linear(512, 256), nn.Tanh(), _scaled_linear(256, 1))
      for _ in STAGES
    )

  def stage_parameters(self, stage: int) -> list[nn.Parameter]:
    """The parameters only `stage`'s value network uses (its stack, conditioning and head)."""
    return [*self.stacks[stage].parameters(), *self.ada[stage].parameters(), *self.heads[stage].parameters()]

  def stage_value(
    self,
    stage: int,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    gene: torch.Tensor | None = None,
    capacity: int | None = None,
  ) -> torch.Tensor:
    """[B] value of every state under `stage`'s network (`gene` [B, g] when it is gene-conditioned; `capacity`
    packs the stack's per-row layers onto the valid rows, see `LimbTransformer`); float32 even under autocast."""
    cond = _condition(self, stage, gene, index)
    root = self.stacks[stage](obs_rows, index, valid, cond, capacity, root_only=True)
    return _full(self.heads[stage](root).squeeze(-1))

  def forward(
    self,
    obs_rows: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    stage: torch.Tensor,
    gene: torch.Tensor | None = None,
  ) -> torch.Tensor:
    """[B] value of each state under its own stage's network; all stages run on all states (no host sync)."""
    values = torch.stack([self.stage_value(s, obs_rows, index, valid, gene) for s in STAGES], dim=-1)
    return values.gather(-1, stage[:, None]).squeeze(-1)
