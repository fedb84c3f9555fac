"""BodyGen's co-design PPO on the vectorised env: rollout storage, credit assignment, update.

Rollouts run `horizon` steps of all N worlds with no host synchronisation. Control states train on
GAE; design states wait on the device (`DesignReturns`) until their episode ends and train in the
epoch their Monte-Carlo return becomes known [12.4]. The update follows [12.3-12.5]: the
observation normaliser is updated once per epoch with the batch's rows, values and the old
log-probabilities are recomputed under it, return trackers scale the targets, advantages are
standardised per kind, and each of the passes
shuffles the batch, orders it by stage and takes one critic and one actor step per minibatch.
The only host transfer of an update is one [3] tensor of per-stage state counts, from which every
minibatch's stage slices follow (with `pack_rows`, one [4] tensor: the counts and the most valid rows
any minibatch holds, the capacity into which the minibatch steps pack their per-row layers). On CUDA
(one process), minibatch steps replay CUDA graphs (`MinibatchGraphs`), one per set of stages a minibatch holds, those
of several stages masked (`_graph_step`); with `compile`, their network evaluations are inductor-compiled.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from .. import distributed
from ..config import PPOConfig
from ..env import STAGE_ATTRIBUTE, STAGE_CONTROL, STAGE_TOPOLOGY, CoDesignEnv, EnvActions
from ..policies import BodyGenCritic, BodyGenPolicy, GeneConditioning
from .minibatch_graphs import MinibatchGraphs, Parts
from .normalizer import ObservationNorm, ReturnScale
from .returns import DesignReturns, control_gae

_STAGES = (0, 1, 2)
_LOSSES = ("policy_loss", "value_loss", "entropy", "clip_fraction")
EPISODE_STATS = ("episodes", "return_sum", "length_sum", "limb_sum", "overflow_episodes", "non_finite_episodes")
"""Sums over the episodes that ended in a rollout (`collect`): count, returns, lengths, limb counts, episodes whose
physics overflowed its contact or constraint capacity (`info["physics_overflow"]`), and episodes that ended on a
non-finite state or reward (`info["non_finite"]`)."""


@dataclass
class Batch:
  """Flat training states ([M, ...]; `valid` marks the ones to train), on the device."""

  rows: torch.Tensor  # [M, L, D] raw observation rows
  valid_rows: torch.Tensor  # [M, L] bool
  index: torch.Tensor  # [M, L] int64
  stage: torch.Tensor  # [M] int64
  topology: torch.Tensor  # [M, L] int64
  attributes: torch.Tensor  # [M, L, 5]
  control: torch.Tensor  # [M, L]
  log_prob: torch.Tensor  # [M]
  gene: torch.Tensor  # [M, g] Morphogene conditioning each state (g = 0 for BodyGen)
  advantage: torch.Tensor  # [M]
  target: torch.Tensor  # [M] scaled value target
  valid: torch.Tensor  # [M] bool

  def take(self, idx: torch.Tensor) -> Batch:
    return Batch(**{k: v[idx] for k, v in self.__dict__.items()})


class BodyGenPPO:
  """Policy, critic, normalisers, optimisers and rollout storage of one run.

  Args:
    env: the vectorised env (its device is used for everything).
    cfg: PPO settings; the horizon is ceil(cfg.batch / num_worlds).
  """

  def __init__(self, env: CoDesignEnv, cfg: PPOConfig, genes: GeneConditioning | None = None):
    self.env, self.cfg = env, cfg
    spec, dev = env.spec, env.device
    self.gene_dim = genes.gene_dim if genes is not None else 0
    critic_genes = None if genes is None else GeneConditioning(genes.gene_dim, direct=genes.direct)
    self.policy = BodyGenPolicy(spec, genes).to(dev)
    self.critic = BodyGenCritic(spec, critic_genes).to(dev)
    self.obs_norm = ObservationNorm(spec.obs_dim).to(dev)
    self.design_scale = ReturnScale().to(dev)
    self.control_scale = ReturnScale().to(dev)
    graphs = cfg.cuda_graphs and dev.type == "cuda" and distributed.world_size() == 1
    self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.policy_lr, capturable=graphs, fused=True)
    self.value_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.value_lr, capturable=graphs, fused=True)
    self._loss_sum = torch.zeros(len(_LOSSES), device=dev)  # summed over an update's minibatch steps
    # `cfg.compile` (default: on with CUDA): the network evaluations of single-stage and masked minibatch steps,
    # inductor-compiled. Their shapes are fixed, so each stage compiles once, and once more (with a symbolic size) when
    # the row capacity first changes; sliced mixed-stage steps (without the CUDA graphs), whose slices vary in size and
    # offset, evaluate eagerly
    compiled = cfg.compile if cfg.compile is not None else dev.type == "cuda"
    self._compiled = (
      (torch.compile(self.policy.stage_log_prob), torch.compile(self.critic.stage_value)) if compiled else None
    )
    self.graphs = MinibatchGraphs(self._graph_step) if graphs else None
    self._critic_stream = torch.cuda.Stream(dev) if cfg.critic_stream and dev.type == "cuda" else None
    self._capacity: int | None = None  # packed rows per minibatch step (`cfg.pack_rows`), set by each update
    n, L, D = env.num_worlds, env.num_limbs, env.obs_dim
    self.horizon = max(1, math.ceil(cfg.batch / n))
    H = self.horizon
    f32, i64, b = torch.float32, torch.int64, torch.bool

    def z(shape, dtype):
      return torch.zeros(shape, dtype=dtype, device=dev)

    g = self.gene_dim
    self.store = {
      "gene": z((H + 1, n, g), f32),
      "rows": z((H + 1, n, L, D), f32),
      "valid_rows": z((H + 1, n, L), b),
      "index": z((H + 1, n, L), i64),
      "stage": z((H + 1, n), i64),
      "final_rows": z((H, n, L, D), f32),
      "final_valid": z((H, n, L), b),
      "final_index": z((H, n, L), i64),
      "topology": z((H, n, L), i64),
      "attributes": z((H, n, L, 5), f32),
      "control": z((H, n, L), f32),
      "reward": z((H, n), f32),
      "terminated": z((H, n), b),
      "done": z((H, n), b),
    }
    fields = {
      "gene": ((g,), f32),
      "rows": ((L, D), f32),
      "valid_rows": ((L,), b),
      "index": ((L,), i64),
      "stage": ((), i64),
      "topology": ((L,), i64),
      "attributes": ((L, 5), f32),
      "control": ((L,), f32),
    }
    design_steps = spec.num_topology_steps + spec.num_attribute_steps
    # a world finishes at most ceil(H / (design steps + 1)) episodes per rollout, plus the running one
    episodes = math.ceil(H / (design_steps + 1)) + 1
    self.design = DesignReturns(n, design_steps, fields, dev, episodes=episodes)

  # ------------------------------------------------------------------------------------ rollout
  def _put_obs(self, t: int, obs) -> None:
    s = self.store
    s["rows"][t].copy_(obs.limb_obs)
    s["valid_rows"][t].copy_(obs.limb_valid)
    s["index"][t].copy_(obs.limb_index)
    s["stage"][t].copy_(obs.stage)

  def _g(self, gene: torch.Tensor) -> torch.Tensor | None:
    """The gene argument of the networks: None when nothing is gene-conditioned."""
    return gene if self.gene_dim else None

  def current_gene(self) -> torch.Tensor:
    """[N, g] Morphogene of each world's running episode (g = 0: BodyGen)."""
    return torch.zeros(self.env.num_worlds, 0, device=self.env.device)

  def eval_gene(self, n: int) -> torch.Tensor:
    """[n, g] Morphogene of deterministic evaluation episodes (g = 0: BodyGen)."""
    return torch.zeros(n, 0, device=self.env.device)

  def after_step(self, t: int, info: dict) -> torch.Tensor:
    """Hook after env step t of a rollout; returns the [N] Monte-Carlo target of the design states
    of episodes that ended there (BodyGen: their return; GeCode adds the proximity bonus)."""
    return info["episode_return"]

  def end_epoch(self) -> dict[str, torch.Tensor]:
    """Hook after each update; device scalars to log (GeCode: the Morphogene update)."""
    return {}

  def autocast(self):
    """Context of every policy and critic evaluation: bfloat16 autocast with `cfg.bf16_autocast`, else nothing.
    The weight-cast cache stays off, as CUDA-graph capture of the minibatch steps requires."""
    if not self.cfg.bf16_autocast:
      return contextlib.nullcontext()
    return torch.autocast(self.env.device.type, dtype=torch.bfloat16, cache_enabled=False)

  def act(self, obs, deterministic: bool = False, gene: torch.Tensor | None = None) -> tuple[EnvActions, torch.Tensor]:
    """Actions and [N] log-probabilities for the env's current observation (no host sync)."""
    gene = self.current_gene() if gene is None else gene
    with torch.no_grad(), self.autocast():
      rows = self.obs_norm(obs.limb_obs)
      return self.policy.sample_all_stages(
        rows, obs.limb_index, obs.limb_valid, obs.stage, deterministic, gene=self._g(gene)
      )

  def collect(self) -> dict[str, torch.Tensor]:
    """One rollout of `horizon` steps; returns device scalars of the episodes that ended in it (`EPISODE_STATS`)."""
    env, s = self.env, self.store
    stats = {k: torch.zeros((), device=env.device) for k in EPISODE_STATS}
    obs = env.obs
    for t in range(self.horizon):
      self._put_obs(t, obs)
      gene = self.current_gene()
      s["gene"][t].copy_(gene)
      actions, _ = self.act(obs, gene=gene)
      s["topology"][t].copy_(actions.topology)
      s["attributes"][t].copy_(actions.attributes)
      s["control"][t].copy_(actions.control)
      designing = obs.stage < STAGE_CONTROL
      step = torch.where(obs.stage == STAGE_ATTRIBUTE, env.spec.num_topology_steps, env.topology_steps)
      self.design.record(
        step,
        designing,
        {
          "rows": obs.limb_obs,
          "valid_rows": obs.limb_valid,
          "index": obs.limb_index,
          "stage": obs.stage,
          "topology": actions.topology,
          "attributes": actions.attributes,
          "control": actions.control,
          "gene": gene,
        },
      )
      obs, reward, terminated, truncated, info = env.step(actions)
      done = info["episode_done"]
      s["reward"][t].copy_(reward)
      s["terminated"][t].copy_(terminated)
      s["done"][t].copy_(done)
      final = info["final_obs"]
      s["final_rows"][t].copy_(final.limb_obs)
      s["final_valid"][t].copy_(final.limb_valid)
      s["final_index"][t].copy_(final.limb_index)
      self.design.finish(done, self.after_step(t, info))
      w = done.float()
      stats["episodes"] += w.sum()
      stats["return_sum"] += (w * info["episode_return"]).sum()
      stats["length_sum"] += (w * info["episode_length"].float()).sum()
      stats["limb_sum"] += (w * final.limb_valid.sum(1).float()).sum()
      stats["overflow_episodes"] += (w * (info["physics_overflow"] != 0).float()).sum()
      stats["non_finite_episodes"] += info["non_finite"].float().sum()
    self._put_obs(self.horizon, obs)
    s["gene"][self.horizon].copy_(self.current_gene())
    return stats

  # ------------------------------------------------------------------------------------ update
  def _values(self, rows, index, valid, stage: int, gene) -> torch.Tensor:
    """Critic values in return units ([M]) of `stage`'s network, scaled by that stage's tracker."""
    with torch.no_grad(), self.autocast():
      scale = self.control_scale if stage == STAGE_CONTROL else self.design_scale
      return scale.unscale(self.critic.stage_value(stage, self.obs_norm(rows), index, valid, self._g(gene)))

  def _per_design_stage(
    self, fn: Callable[[int, dict[str, torch.Tensor]], torch.Tensor], ready: dict[str, torch.Tensor], keys: tuple
  ) -> torch.Tensor:
    """[M_d] `fn(stage, states)` over the design buffer's states (`take_ready`'s [N * E * S] layout), each stage's
    network on its own steps only: an episode's S slots hold its topology steps, then its attribute step, so each
    stage is a fixed slice (no host sync). `states` holds the `keys` of `ready`."""
    S, T = self.design.num_steps, self.env.spec.num_topology_steps
    out = []
    for stage, a, b in ((STAGE_TOPOLOGY, 0, T), (STAGE_ATTRIBUTE, T, S)):
      states = {k: ready[k].unflatten(0, (-1, S))[:, a:b].flatten(0, 1) for k in keys}
      out.append(fn(stage, states).view(-1, b - a))
    return torch.cat(out, 1).flatten()

  def build_batch(self) -> Batch:
    """The epoch's control states (GAE) and ready design states (Monte-Carlo), flattened."""
    s, cfg = self.store, self.cfg
    H, n = self.horizon, self.env.num_worlds
    ready, design_target, design_valid = self.design.take_ready()
    control_valid = (s["stage"][:H] == STAGE_CONTROL).flatten()
    # observation normaliser: every valid row of the batch's states, once per epoch
    rows_all = torch.cat([s["rows"][:H].flatten(0, 1), ready["rows"]])
    row_keep = torch.cat(
      [s["valid_rows"][:H].flatten(0, 1) & control_valid[:, None], ready["valid_rows"] & design_valid[:, None]]
    )
    self.obs_norm.update(rows_all.flatten(0, 1), row_keep.flatten())
    flat = lambda k: s[k].flatten(0, 1)  # noqa: E731  (the H + 1 states of rows, index, valid_rows, stage, gene)
    now = lambda k: s[k][:H].flatten(0, 1)  # noqa: E731
    # GAE reads V(s_t) of control states and V' of their successors: V(s_t+1), a control state too, or where the
    # episode ended at t, V of its last state under its gene. s_t+1 is then the next episode's first state, a design
    # state whose entry goes unread, so the last state takes its place and one control-critic pass values all
    done = s["done"]

    def ended(key: str, final: torch.Tensor) -> torch.Tensor:  # [H + 1, n, ...]: s_t+1 replaced where done[t]
      after = s[key][1:]
      return torch.cat([s[key][:1], torch.where(done.view(H, n, *[1] * (after.dim() - 2)), final, after)])

    values = self._values(
      ended("rows", s["final_rows"]).flatten(0, 1),
      ended("index", s["final_index"]).flatten(0, 1),
      ended("valid_rows", s["final_valid"]).flatten(0, 1),
      STAGE_CONTROL,
      ended("gene", s["gene"][:H]).flatten(0, 1),
    ).view(H + 1, n)
    adv, target = control_gae(s["reward"], values[:H], values[1:], s["terminated"], done, cfg.gamma, cfg.gae_lambda)
    adv, target = adv.flatten(), target.flatten()
    design_value = self._per_design_stage(
      lambda st, x: self._values(x["rows"], x["index"], x["valid_rows"], st, x["gene"]),
      ready,
      ("rows", "index", "valid_rows", "gene"),
    )
    design_adv = design_target - design_value
    # return trackers, then targets in units of the updated std; advantages standardised per kind
    self.control_scale.update(target, control_valid)
    self.design_scale.update(design_target, design_valid)
    target = self.control_scale.scale(target)
    design_target = self.design_scale.scale(design_target)
    adv = _standardise(adv, control_valid)
    design_adv = _standardise(design_adv, design_valid)
    rollout = {k: now(k) for k in ("rows", "index", "valid_rows", "gene")} | {"control": flat("control")}
    log_prob = self._old_log_probs(rollout, ready)
    return Batch(
      rows=torch.cat([now("rows"), ready["rows"]]),
      valid_rows=torch.cat([now("valid_rows"), ready["valid_rows"]]),
      index=torch.cat([now("index"), ready["index"]]),
      stage=torch.cat([now("stage"), ready["stage"]]),
      gene=torch.cat([now("gene"), ready["gene"]]),
      topology=torch.cat([flat("topology"), ready["topology"]]),
      attributes=torch.cat([flat("attributes"), ready["attributes"]]),
      control=torch.cat([flat("control"), ready["control"]]),
      log_prob=log_prob,
      advantage=torch.cat([adv, design_adv]),
      target=torch.cat([target, design_target]),
      valid=torch.cat([control_valid, design_valid]),
    )

  def _old_log_probs(self, rollout: dict[str, torch.Tensor], ready: dict[str, torch.Tensor]) -> torch.Tensor:
    """[M] PPO's old log-probabilities of the batch's actions: under the policy as the update starts, on the rows as
    the updated normaliser reads them (as BodyGen recomputes them there), so every ratio starts at 1, that of a
    design state whose episode ran on for epochs included. The control stack runs on the rollout's states (only its
    control states train), each design stack on its own stage's slots of the design buffer."""

    def stage_log_prob(stage: int, states: dict[str, torch.Tensor], action: str) -> torch.Tensor:
      rows = self.obs_norm(states["rows"])
      args = (rows, states["index"], states["valid_rows"], states[action], self._g(states["gene"]))
      return self.policy.stage_log_prob(stage, *args)[0]

    with torch.no_grad(), self.autocast():
      control = stage_log_prob(STAGE_CONTROL, rollout, "control")
      design = self._per_design_stage(
        lambda st, x: stage_log_prob(st, x, "topology" if st == STAGE_TOPOLOGY else "attributes"),
        ready,
        ("rows", "index", "valid_rows", "gene", "topology", "attributes"),
      )
    return torch.cat([control, design]).float()

  def update(self, batch: Batch) -> dict[str, torch.Tensor]:
    """`passes` passes of stage-ordered minibatches; returns device scalars (mean losses; NaN when the batch holds
    fewer trainable states than a minibatch, so that no step runs)."""
    cfg = self.cfg
    dev = batch.stage.device
    key, orders = self.stage_orders(batch)
    needed = [torch.bincount(key, minlength=len(_STAGES) + 1)[: len(_STAGES)]]
    if cfg.pack_rows:
      needed.append(self._row_capacity(batch, orders)[None])
    host = distributed.gather_cat(torch.cat(needed)[None]).cpu().tolist()  # the one host transfer: [ranks][3 or 4]
    mine = host[distributed.rank()]
    counts, rows = mine[: len(_STAGES)], mine[len(_STAGES) :]
    if rows:
      self._set_capacity(rows[0])
    total = sum(counts)
    num_minibatches = distributed.min_over_ranks(total // cfg.minibatch, dev)  # every rank steps together
    self._loss_sum.zero_()
    for order in orders:
      for m in range(num_minibatches):
        lo, hi = m * cfg.minibatch, (m + 1) * cfg.minibatch
        parts = _parts(counts, lo, hi)
        if self.graphs is not None:
          self.graphs.run(tuple(st for st, _, _ in parts), batch, order[lo:hi])
        else:
          self._minibatch_step(batch.take(order[lo:hi]), parts, _idle_stages(host, lo, hi))
    mean = self._loss_sum / (cfg.passes * num_minibatches)  # NaN (0 / 0) without a step
    return dict(zip(_LOSSES, mean.unbind(), strict=True))

  def stage_orders(self, batch: Batch) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """(key [M] int64: each state's stage, 3 for invalid ones; every pass's shuffle of the batch, stably ordered by
    key), drawn from the global generator."""
    key = torch.where(batch.valid, batch.stage, len(_STAGES))
    orders = []
    for _ in range(self.cfg.passes):
      perm = torch.randperm(key.shape[0], device=key.device)
      orders.append(perm[torch.sort(key[perm], stable=True).indices])
    return key, orders

  def _row_capacity(self, batch: Batch, orders: list[torch.Tensor]) -> torch.Tensor:
    """[] int64: the most valid rows any minibatch of these orders holds (an upper bound for every step's states)."""
    rows = batch.valid_rows.sum(1)
    size = self.cfg.minibatch
    whole = batch.stage.shape[0] // size * size
    return torch.stack([rows[order[:whole]].view(-1, size).sum(1).max() for order in orders]).max()

  def _set_capacity(self, rows: int) -> None:
    """Pack the minibatch steps' rows into `rows` slots, rounded up to a multiple of the minibatch size so that it
    changes rarely; a change drops the captured graphs, which baked in the old capacity."""
    capacity = -(-rows // self.cfg.minibatch) * self.cfg.minibatch
    if capacity != self._capacity and self.graphs is not None:
      self.graphs.clear()
    self._capacity = capacity

  def load_optimizers(self, policy_state: dict, value_state: dict) -> None:
    """Load the two Adam states (saved with or without CUDA graphs) and drop graphs captured on the old ones."""
    for optimiser, state in ((self.policy_opt, policy_state), (self.value_opt, value_state)):
      optimiser.load_state_dict(state)
      for group in optimiser.param_groups:
        group["capturable"] = self.graphs is not None  # a saved flag would not fit this run's device
    if self.graphs is not None:
      self.graphs.clear()

  def _graph_step(self, mb: Batch, stages: tuple[int, ...]) -> None:
    """The minibatch step `MinibatchGraphs` captures, on a minibatch whose states are in `stages`: its shapes must
    not depend on where the stages meet, so each stage's networks run on the whole minibatch and every state keeps its
    own stage's outputs (`masked`). The other states' outputs get zero gradients, so the parameters follow the
    sliced step's, with twice or three times its network work."""
    size = mb.stage.shape[0]
    self._minibatch_step(mb, [(st, 0, size) for st in stages], masked=len(stages) > 1)

  def _minibatch_step(self, mb: Batch, parts: Parts, idle: list[int] = (), masked: bool = False) -> None:
    """One critic and one actor step on `mb`, whose states [a, b) are in stage st for each (st, a, b) of `parts`
    (`masked`: every part spans the minibatch, and `mb.stage` picks each state's part); adds (policy loss, value loss,
    entropy, clip fraction) to `_loss_sum`. No host sync. The networks of the `idle` stages (no rank's minibatch holds
    them) take no optimiser step. With a critic stream, the critic step runs there, beside the actor step."""
    rows = self.obs_norm(mb.rows)
    critic_idle = [p for s in idle for p in self.critic.stage_parameters(s)]
    side = self._critic_stream
    if side is None:
      value_loss = self._critic_step(mb, rows, parts, masked, critic_idle)
    else:
      main = torch.cuda.current_stream()
      side.wait_stream(main)
      with torch.cuda.stream(side):
        value_loss = self._critic_step(mb, rows, parts, masked, critic_idle)
    actions = (mb.topology, mb.attributes, mb.control)
    with self.autocast():
      evaluated = [
        self._networks(masked or len(parts) == 1)[0](
          st, rows[a:b], mb.index[a:b], mb.valid_rows[a:b], actions[st][a:b], self._g(mb.gene[a:b]), self._capacity
        )
        for st, a, b in parts
      ]
    log_prob, entropy = (_per_state(list(out), parts, mb.stage, masked) for out in zip(*evaluated, strict=True))
    ratio = (log_prob - mb.log_prob).exp()
    clipped = ratio.clamp(1.0 - self.cfg.clip, 1.0 + self.cfg.clip)
    loss = -torch.min(ratio * mb.advantage, clipped * mb.advantage).mean()
    _step(self.policy_opt, loss, self.cfg.grad_clip, [p for s in idle for p in self.policy.stage_parameters(s)])
    clip_fraction = ((ratio - 1.0).abs() > self.cfg.clip).float().mean()
    if side is not None:
      main.wait_stream(side)
    self._loss_sum += torch.stack([loss, value_loss, entropy.mean(), clip_fraction]).detach()

  def _networks(self, fixed: bool) -> tuple:
    """(stage_log_prob, stage_value) of a minibatch step: compiled where the learner compiles (`cfg.compile`, by
    default with CUDA) and every evaluation of the step has the minibatch's shape (`fixed`: one stage, or a masked
    step)."""
    if self._compiled is not None and fixed:
      return self._compiled
    return self.policy.stage_log_prob, self.critic.stage_value

  def _critic_step(
    self, mb: Batch, rows: torch.Tensor, parts: Parts, masked: bool, idle: list[torch.Tensor]
  ) -> torch.Tensor:
    with self.autocast():
      values = [
        self._networks(masked or len(parts) == 1)[1](
          st, rows[a:b], mb.index[a:b], mb.valid_rows[a:b], self._g(mb.gene[a:b]), self._capacity
        )
        for st, a, b in parts
      ]
    loss = (_per_state(values, parts, mb.stage, masked) - mb.target).pow(2).mean()
    _step(self.value_opt, loss, self.cfg.grad_clip, idle)
    return loss


def _per_state(outputs: list[torch.Tensor], parts: Parts, stage: torch.Tensor, masked: bool) -> torch.Tensor:
  """[B] each state's output from its stage's part: the parts' outputs concatenated, or with `masked` (every part
  [B]) selected by `stage` [B]."""
  if not masked:
    return torch.cat(outputs)
  out = outputs[0]
  for (st, _, _), other in zip(parts[1:], outputs[1:], strict=True):
    out = torch.where(stage == st, other, out)
  return out


def _parts(counts: list[int], lo: int, hi: int) -> Parts:
  """(stage, a, b) of each stage holding states [a, b) of the minibatch [lo, hi) of a stage-ordered batch with
  `counts` states per stage."""
  starts = [sum(counts[:s]) for s in _STAGES]
  parts = [(st, max(lo, starts[st]) - lo, min(hi, starts[st] + counts[st]) - lo) for st in _STAGES]
  return [(st, a, b) for st, a, b in parts if b > a]


def _idle_stages(host: list[list[int]], lo: int, hi: int) -> list[int]:
  """Under torch.distributed, the stages no rank's minibatch [lo, hi) holds (`host`: every rank's stage counts
  first): they take no optimiser step, as in one process, where their gradients stay None. [] in one process."""
  if not distributed.active():
    return []
  used = {st for counts in host for st, _, _ in _parts(counts[: len(_STAGES)], lo, hi)}
  return [s for s in _STAGES if s not in used]


def _step(optimiser: torch.optim.Optimizer, loss: torch.Tensor, grad_clip: float, idle: list[torch.Tensor]) -> None:
  """Backward of `loss`, the gradients of the optimiser's (one group of) parameters averaged over ranks and
  norm-clipped, then one optimiser step. The group's parameter list is reused, not rebuilt from the module tree.
  `idle` parameters, which no rank's loss used, get no gradient and so no Adam step (as in one process), although
  the all-reduce gave them zeros."""
  params = optimiser.param_groups[0]["params"]
  optimiser.zero_grad(set_to_none=True)
  loss.backward()
  distributed.average_gradients(params)
  for p in idle:
    p.grad = None
  torch.nn.utils.clip_grad_norm_(params, grad_clip)
  optimiser.step()


def _standardise(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
  """(x - mean) / std over the valid entries (others unchanged)."""
  w = valid.to(torch.float64)
  xd = torch.where(valid, x.to(torch.float64), 0.0)  # entries left out may be non-finite
  n, s1, s2 = distributed.all_reduce_sum(torch.stack([w.sum(), (w * xd).sum(), (w * xd * xd).sum()]))  # all ranks
  mean = s1 / n.clamp_min(1.0)
  std = ((s2 - n * mean * mean).clamp_min(0.0) / (n - 1).clamp_min(1.0)).sqrt()
  return torch.where(valid, ((xd - mean) / (std + 1e-8)).to(x.dtype), x)
