"""Morphogene-driven co-design [13.3-13.5]: AdaConcat conditioning, the proximity reward and the
per-epoch Morphogene update (hits, local/global best, adaptive beta, elimination, sampling).

Everything is tensor code on the device with fixed shapes (no host synchronisation): the pool
holds `num_genes` anchors and an `alive` mask; eliminated anchors keep their slot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..config import _GENE_RULES, _NON_NEGATIVE, _check, _optional


@dataclass(frozen=True, kw_only=True)
class MorphogeneConfig:
  """GeCode's co-design hyper-parameters [13.6].

  `window_steps`: transitions of finished episodes the pool gathers per judgment. The paper updates after every
  epoch, and its sampler fills an epoch with whole episodes, about a batch of transitions. N parallel worlds with a
  short horizon finish a varying number of episodes per epoch (a few, the shortest, in their first epochs, all
  starting together; a handful in some later ones), too few for H_min hits, and such an epoch would eliminate all
  anchors but one. So the pool gathers the finished episodes' hits and returns until their lengths sum to
  `window_steps`, then moves, eliminates and resamples its anchors from them (the paper's epoch) and starts a new
  window. `GeCodePPO` resolves None to one epoch's transitions over all ranks; 0 judges every epoch in which an
  episode finished.
  """

  num_genes: int = 5
  tau_sim: float = 0.4
  lambda_hit: float = 1000.0
  eta: float = 0.1
  min_hits: int = 5
  top_n: int = 5
  temperature: float = 1.0
  window_steps: int | None = None

  def __post_init__(self):
    _check(self, **_GENE_RULES, window_steps=_optional(_NON_NEGATIVE))


class AdaConcat(nn.Module):
  """Limb-wise condition of a Morphogene [13.3]: e_i = Emb(index_i), [Delta, alpha, beta] = f(e_i),
  G_i = Delta * ((1 + alpha) * G + beta). With `direct=True` (the ablation) every limb gets G.

  forward(gene [B, g], index [B, L] int64) -> [B, L, g], or, given `rows` [R] int64 (flat indices into the B x L
  rows, e.g. `RowPacking.read`), the conditions of those rows alone, [R, g].
  """

  def __init__(self, gene_dim: int = 32, num_index: int = 256, embed: int = 64, direct: bool = False):
    super().__init__()
    self.gene_dim, self.direct = gene_dim, direct
    self.embedding = nn.Embedding(num_index, embed)
    self.modulation = nn.Linear(embed, 3 * gene_dim)

  def forward(self, gene: torch.Tensor, index: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    if rows is None:
      g = gene[:, None, :].expand(index.shape + (self.gene_dim,))
    else:
      g, index = gene[rows // index.shape[1]], index.reshape(-1)[rows]
    if self.direct:
      return g
    delta, alpha, beta = self.modulation(self.embedding(index)).chunk(3, dim=-1)
    return delta * ((1.0 + alpha) * g + beta)


def adaconcat_diagnostics(cond: torch.Tensor, gene: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor]:
  """D_limb, D_mod and R_between [13.8] of R robots' limb conditions, each [R] (no host sync).

  Args: cond [R, L, g] limb conditions, gene [R, g] the Morphogene of each robot, valid [R, L] bool (each robot's
  N_L = valid.sum(1) >= 2).
  """
  w = valid.to(cond.dtype)
  n = w.sum(1)
  norm = gene.norm(dim=-1).clamp_min(1e-12)
  pair = torch.cdist(cond, cond) * (w[:, :, None] * w[:, None, :])  # [R, L, L], valid pairs only
  d_limb = pair.sum((1, 2)) / (n * (n - 1)) / norm  # each pair counted twice: sum_{i<j} * 2 / (N_L (N_L - 1))
  d_mod = ((cond - gene[:, None]).norm(dim=-1) * w).sum(1) / n / norm
  mu = (cond * w[..., None]).sum(1) / n[:, None]
  spread = ((cond - mu[:, None]).pow(2).sum(-1) * w).sum(1)
  r_between = spread / ((cond.pow(2).sum(-1) * w).sum(1)).clamp_min(1e-12)
  return {"d_limb": d_limb, "d_mod": d_mod, "r_between": r_between}


def proximity_hit(codes: torch.Tensor, genes: torch.Tensor, cfg: MorphogeneConfig) -> torch.Tensor:
  """1[cos(z, G) >= tau_sim] per episode, whether its design lies in its Morphogene's local region: codes [K, g],
  genes [K, g] -> [K] bool [13.4]."""
  return F.cosine_similarity(codes, genes, dim=-1) >= cfg.tau_sim


def proximity_reward(codes: torch.Tensor, genes: torch.Tensor, cfg: MorphogeneConfig) -> torch.Tensor:
  """lambda_hit * 1[cos(z, G) >= tau_sim] per episode: codes [K, g], genes [K, g] -> [K] [13.4]."""
  return cfg.lambda_hit * proximity_hit(codes, genes, cfg).to(codes.dtype)


class MorphogenePool(nn.Module):
  """N_G Morphogene anchors with their sampling distribution and the statistics of the open window (buffers: they
  checkpoint).

  Buffers: genes [N_G, g], alive [N_G] bool, probs [N_G] (0 for eliminated anchors); of the open window:
  gathered_steps [] int64 (its finished episodes' lengths, summed), gathered_hits [N_G] int64, best_return [N_G] and
  best_code [N_G, g] (each anchor's best hit so far; -inf: none), top_returns [N_G, top_n] (its best hit returns,
  -inf padded).
  """

  def __init__(self, initial: torch.Tensor, cfg: MorphogeneConfig):
    super().__init__()
    if initial.dim() != 2 or initial.shape[0] != cfg.num_genes:
      raise ValueError(f"initial genes must be [{cfg.num_genes}, g], got {list(initial.shape)}")
    if cfg.window_steps is None:
      raise ValueError("the pool needs a resolved window_steps (GeCodePPO sets it to one epoch's transitions)")
    self.cfg = cfg
    ng, dev = cfg.num_genes, initial.device
    self.register_buffer("genes", initial.clone().float())
    self.register_buffer("alive", torch.ones(ng, dtype=torch.bool, device=dev))
    self.register_buffer("probs", torch.full((ng,), 1.0 / ng, device=dev))
    self.register_buffer("gathered_steps", torch.zeros((), dtype=torch.int64, device=dev))
    self.register_buffer("gathered_hits", torch.zeros(ng, dtype=torch.int64, device=dev))
    self.register_buffer("best_return", torch.full((ng,), -math.inf, device=dev))
    self.register_buffer("best_code", torch.zeros_like(self.genes))
    self.register_buffer("top_returns", torch.full((ng, cfg.top_n), -math.inf, device=dev))

  def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """[n] int64 anchor indices drawn from `probs` (Gumbel-max: no host sync)."""
    u = torch.rand(n, self.cfg.num_genes, generator=generator, device=self.genes.device).clamp_min(1e-20)
    return (self.probs.clamp_min(1e-30).log() - (-u.log()).log()).argmax(-1)

  def best(self) -> int:
    """The anchor deterministic evaluation uses: argmax p."""
    return int(self.probs.argmax())

  def update(
    self,
    gene_index: torch.Tensor,
    codes: torch.Tensor,
    returns: torch.Tensor,
    lengths: torch.Tensor,
    hit: torch.Tensor,
    valid: torch.Tensor,
  ) -> dict[str, torch.Tensor]:
    """Add one epoch's finished episodes to the window; when it holds `window_steps` transitions, judge [13.5] (in
    place): move the anchors with hits, eliminate those with fewer than H_min, set p, and open a new window.

    Args:
      gene_index: [K] int64 anchor each episode was conditioned on.
      codes: [K, g] encoder codes of the episodes' final designs.
      returns: [K] task returns R (proximity bonus excluded).
      lengths: [K] int64 episode lengths (design and control steps).
      hit: [K] bool, the episode's design was in its Morphogene's local region (`proximity_hit` against the gene
        that conditioned the episode, which the anchor may have left since); the hit set K_i of anchor i is its
        hits in the window, those of eliminated anchors ignored.
      valid: [K] bool, the entries that are finished episodes of this epoch.
    Returns:
      device tensors: judged [] bool, hits [N_G] (the window's, before a judgment resets them), eliminated [N_G]
      bool, beta [N_G] and q [N_G] (0 unless judged).
    """
    cfg, genes = self.cfg, self.genes
    ng = cfg.num_genes
    hit = valid & hit & self.alive[gene_index]
    member = hit[None, :] & (gene_index[None, :] == torch.arange(ng, device=genes.device)[:, None])  # [N_G, K]
    scores = torch.where(member, returns[None, :].float(), -math.inf)
    self.gathered_hits += member.sum(1)
    self.gathered_steps += torch.where(valid, lengths, 0).sum()
    epoch_r, epoch_k = scores.max(1)
    better = epoch_r > self.best_return
    self.best_code.copy_(torch.where(better[:, None], codes[epoch_k].float(), self.best_code))
    self.best_return.copy_(torch.maximum(epoch_r, self.best_return))
    self.top_returns.copy_(torch.cat([self.top_returns, scores], 1).topk(cfg.top_n, dim=1).values)
    judged = (self.gathered_steps > 0) & (self.gathered_steps >= cfg.window_steps)
    counts, local_r, local_z = self.gathered_hits.clone(), self.best_return, self.best_code
    has = counts > 0
    glob_gene = torch.argmax(torch.where(has, local_r, -math.inf))
    glob_r, glob_z = local_r[glob_gene], local_z[glob_gene]
    beta = torch.where(has, ((glob_r - local_r) / glob_r.abs().clamp_min(1.0)).clamp(max=1.0), 0.0)
    target = (1.0 - beta[:, None]) * local_z + beta[:, None] * glob_z[None, :]
    moved = (1.0 - cfg.eta) * genes + cfg.eta * target
    genes.copy_(torch.where((judged & has)[:, None], moved, genes))
    # q: mean of the top-N returns of each anchor's hits
    finite = torch.isfinite(self.top_returns)
    q = torch.where(finite, self.top_returns, 0.0).sum(1) / finite.sum(1).clamp_min(1)
    # eliminate anchors with fewer than H_min hits, never the last: keep the most hits (ties: higher q)
    keep = self.alive & (counts >= cfg.min_hits)
    most = torch.where(self.alive, counts, -1).max()
    best = torch.where(self.alive & (counts == most), q, -math.inf).argmax()
    fallback = torch.zeros_like(keep).scatter_(0, best.reshape(1), True)
    keep = torch.where(judged, torch.where(keep.any(), keep, fallback), self.alive)
    eliminated = self.alive & ~keep
    logits = torch.where(keep, q / cfg.temperature, -math.inf)
    self.probs.copy_(torch.where(judged, torch.softmax(logits, 0), self.probs))
    self.alive.copy_(keep)
    # a judgment opens a new window
    self.gathered_steps.copy_(torch.where(judged, 0, self.gathered_steps))
    self.gathered_hits.copy_(torch.where(judged, 0, self.gathered_hits))
    self.best_return.copy_(torch.where(judged, -math.inf, self.best_return))
    self.top_returns.copy_(torch.where(judged, -math.inf, self.top_returns))
    zero = torch.zeros_like(q)
    return {
      "judged": judged,
      "hits": counts,
      "eliminated": eliminated,
      "beta": torch.where(judged, beta, zero),
      "q": torch.where(judged, q, zero),
    }
