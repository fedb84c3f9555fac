"""The regularised autoencoder (RAE) that builds the Morphogene space, its losses and diagnostics [13.1, 13.2, 13.8].

Encoder E_psi: each slot's morphology row m_u (12 numbers, `data.MORPH_DIM`) joined with a learned
embedding of its slot id goes through a token MLP to width 128; a 2-layer pre-LN transformer runs
over the present slots (absent ones are masked out as keys), the tokens are mean-pooled over the
present slots and a linear head gives the code z (32). Decoder D_psi: per slot, an MLP of
[z || slot embedding] predicts the slot's 12 numbers and a presence logit.

Losses (§13.2, unweighted components; the total weights them with `RAEConfig`):
  attr  ||chi (M_hat - M)||^2 / ||chi||_1          mask  BCE(chi_hat, chi)        reg  mean ||z||^2
  topo  supervised contrastive loss over topology classes on l2-normalised codes
  tree  triplet margin loss with d(u, v) = 1 - u.v, positives/negatives by tree-edit distance

After training only the encoder is kept (`save_encoder` / `load_encoder`); it is frozen for co-design.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import _COUNT, _NON_NEGATIVE, _POSITIVE, _check, _help
from ..design import DesignSpace
from ..torch_io import load_saved, save_atomic
from .data import MORPH_DIM, MorphologyDataset, TreeDistanceTable

LOSS_KEYS = ("total", "attr", "mask", "reg", "topo", "tree")
"""Names of `rae_losses`' entries, in the order of the paper's table (§14.5)."""


@dataclass(kw_only=True)
class RAEConfig:
  """The RAE and its training (defaults: the paper's hyper-parameters [13.6])."""

  token_dim: int = _help("width of the per-slot limb tokens", default=128)
  code_dim: int = _help("width d_g of the code z (the Morphogene dimension)", default=32)
  layers: int = _help("transformer layers of the encoder", default=2)
  heads: int = _help("attention heads of the encoder", default=4)
  lambda_mask: float = _help("weight of the presence BCE", default=1.0)
  lambda_reg: float = _help("weight of the code regulariser mean ||z||^2", default=0.01)
  lambda_topo: float = _help("weight of the topology contrastive loss", default=8e-3)
  tau_topo: float = _help("temperature of the topology contrastive loss", default=0.1)
  lambda_tree: float = _help("weight of the tree metric (triplet) loss", default=0.01)
  delta_tree: float = _help("margin of the tree metric loss", default=0.2)
  max_triplets: int = _help("anchors (= triplets) per batch of the tree metric loss", default=64)
  tree_candidates: int = _help("batch samples searched for each anchor's positive and negative", default=64)
  use_topo_loss: bool = _help("train with the topology contrastive loss (ablation: off)", default=True)
  use_tree_loss: bool = _help("train with the tree metric loss (ablation: off)", default=True)
  lr: float = _help("Adam learning rate", default=5e-4)
  batch: int = _help("designs per batch (a data set of fewer designs is one batch)", default=2048)
  epochs: int = _help("passes over the data set", default=100)
  dataset_size: int = _help("random valid designs to train on", default=100_000)

  def __post_init__(self):
    _check(
      self,
      heads=_COUNT,  # before token_dim, whose rule divides by it
      token_dim=(lambda v: v >= 1 and v % self.heads == 0, f"a positive multiple of heads ({self.heads})"),
      code_dim=_COUNT,
      layers=_COUNT,
      lambda_mask=_NON_NEGATIVE,
      lambda_reg=_NON_NEGATIVE,
      lambda_topo=_NON_NEGATIVE,
      tau_topo=_POSITIVE,
      lambda_tree=_NON_NEGATIVE,
      delta_tree=_NON_NEGATIVE,
      max_triplets=_COUNT,
      tree_candidates=_COUNT,
      lr=_POSITIVE,
      batch=(lambda v: v >= 2, ">= 2 (the contrastive and triplet losses compare designs within a batch)"),
      epochs=_COUNT,
      dataset_size=(lambda v: v >= 2, ">= 2"),
    )


# ------------------------------------------------------------------------------------------ model
class RAEEncoder(nn.Module):
  """E_psi: (vec [N, S, 12] float32, presence [N, S] bool) -> z [N, code_dim]."""

  def __init__(self, num_slots: int, cfg: RAEConfig):
    super().__init__()
    width = cfg.token_dim
    self.slot_embed = nn.Embedding(num_slots, width)
    self.token = nn.Sequential(nn.Linear(MORPH_DIM + width, width), nn.SiLU(), nn.Linear(width, width))
    layer = nn.TransformerEncoderLayer(
      width, cfg.heads, dim_feedforward=2 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
    )
    self.blocks = nn.TransformerEncoder(layer, cfg.layers, norm=nn.LayerNorm(width), enable_nested_tensor=False)
    self.head = nn.Linear(width, cfg.code_dim)

  def forward(self, vec: torch.Tensor, presence: torch.Tensor) -> torch.Tensor:
    n, num_slots, _ = vec.shape
    slots = self.slot_embed.weight.expand(n, num_slots, -1)
    h = self.blocks(self.token(torch.cat([vec, slots], -1)), src_key_padding_mask=~presence)  # [N, S, W]
    weight = presence[..., None].to(h.dtype)
    return self.head((h * weight).sum(1) / weight.sum(1).clamp_min(1.0))


class RAEDecoder(nn.Module):
  """D_psi: z [N, code_dim] -> (vec_hat [N, S, 12], presence logits [N, S])."""

  def __init__(self, num_slots: int, cfg: RAEConfig):
    super().__init__()
    width = cfg.token_dim
    self.slot_embed = nn.Embedding(num_slots, width)
    self.mlp = nn.Sequential(
      nn.Linear(cfg.code_dim + width, width),
      nn.SiLU(),
      nn.Linear(width, width),
      nn.SiLU(),
      nn.Linear(width, MORPH_DIM + 1),
    )

  def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n, num_slots = z.shape[0], self.slot_embed.num_embeddings
    x = torch.cat([z[:, None].expand(n, num_slots, -1), self.slot_embed.weight.expand(n, num_slots, -1)], -1)
    out = self.mlp(x)
    return out[..., :MORPH_DIM], out[..., MORPH_DIM]


class RAE(nn.Module):
  """Encoder and decoder of one task's S slots."""

  def __init__(self, num_slots: int, cfg: RAEConfig):
    super().__init__()
    self.encoder = RAEEncoder(num_slots, cfg)
    self.decoder = RAEDecoder(num_slots, cfg)

  def forward(self, vec: torch.Tensor, presence: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(z [N, code_dim], vec_hat [N, S, 12], presence logits [N, S]) of vec [N, S, 12], presence [N, S] bool."""
    z = self.encoder(vec, presence)
    return (z, *self.decoder(z))


# ----------------------------------------------------------------------------------------- losses
def attribute_loss(vec_hat: torch.Tensor, vec: torch.Tensor, presence: torch.Tensor) -> torch.Tensor:
  """L_attr = ||chi (vec_hat - vec)||^2 / ||chi||_1 of each morphology (squared error of its present slots per present
  slot), averaged over the batch.

  Args:
    vec_hat, vec: [N, S, 12]; presence: [N, S] bool (chi; every morphology has its root).
  """
  chi = presence.to(vec.dtype)
  per_morphology = ((vec_hat - vec).square().sum(-1) * chi).sum(1) / chi.sum(1).clamp_min(1.0)
  return per_morphology.mean()


def topology_contrastive_loss(unit: torch.Tensor, classes: torch.Tensor, tau: float) -> torch.Tensor:
  """Supervised contrastive L_topo: positives of i = the other samples of its topology class.

  Args:
    unit: [B, D] l2-normalised codes.
    classes: [B] int64 topology class ids.
    tau: temperature.

  Returns:
    Scalar: -mean over anchors with >= 1 positive of the mean log-softmax (over k != i) of their
    positives; 0 (with a graph) when no sample has a positive.
  """
  eye = torch.eye(unit.shape[0], dtype=torch.bool, device=unit.device)
  logits = (unit @ unit.T / tau).masked_fill(eye, -math.inf)
  log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
  positive = (classes[:, None] == classes[None, :]) & ~eye
  num_pos = positive.sum(1)
  per_anchor = torch.where(positive, log_prob, 0.0).sum(1) / num_pos.clamp_min(1)
  anchor = (num_pos > 0).to(unit.dtype)
  return -(per_anchor * anchor).sum() / anchor.sum().clamp_min(1.0)


def tree_triplet_loss(
  unit: torch.Tensor, anchors: torch.Tensor, candidates: torch.Tensor, ted: torch.Tensor, margin: float
) -> torch.Tensor:
  """Tree metric L_tree: mean of max(0, d(i, i+) - d(i, i-) + margin) with d(u, v) = 1 - u.v.

  For anchor i, i+ is the candidate (other than i itself) of smallest tree-edit distance (0 for an
  isomorphic tree) and i- the one of largest; ties go to the first candidate. Anchors whose
  candidates are all equally far (no strictly larger negative) form no triplet.

  Args:
    unit: [B, D] l2-normalised codes.
    anchors: [A] int64 batch rows of the anchors.
    candidates: [C] int64 batch rows searched for positives and negatives.
    ted: [A, C] tree-edit distances between anchors and candidates (float).
    margin: delta_tree.

  Returns:
    Scalar mean over the formed triplets; 0 (with a graph) when none is formed.
  """
  itself = anchors[:, None] == candidates[None, :]
  d_pos, pos = ted.masked_fill(itself, math.inf).min(1)
  d_neg, neg = ted.masked_fill(itself, -math.inf).max(1)
  formed = (d_neg > d_pos).to(unit.dtype)
  anchor = unit[anchors]
  gap = (anchor * unit[candidates[neg]]).sum(-1) - (anchor * unit[candidates[pos]]).sum(-1)  # d(i, i+) - d(i, i-)
  hinge = F.relu(gap + margin)
  return (hinge * formed).sum() / formed.sum().clamp_min(1.0)


def rae_losses(
  model: RAE,
  cfg: RAEConfig,
  vec: torch.Tensor,
  presence: torch.Tensor,
  classes: torch.Tensor,
  distances: TreeDistanceTable,
  generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
  """The RAE objective of one batch.

  Args:
    model: the RAE.
    cfg: weights and loss settings.
    vec: [B, S, 12] morphology vectors; presence: [B, S] bool; classes: [B] int64 topology class ids.
    distances: tree-edit distances between the class ids.
    generator: draws the tree loss's anchors and candidates (on the batch's device).

  Returns:
    Scalars "attr", "mask", "reg", "topo", "tree" (unweighted) and "total" = attr + lambda_mask mask
    + lambda_reg reg + lambda_topo topo + lambda_tree tree, the last two only where enabled.
  """
  z, vec_hat, logit = model(vec, presence)
  unit = F.normalize(z, dim=-1)
  batch, dev = z.shape[0], z.device
  anchors = torch.randperm(batch, generator=generator, device=dev)[: cfg.max_triplets]
  candidates = torch.randperm(batch, generator=generator, device=dev)[: cfg.tree_candidates]
  out = {
    "attr": attribute_loss(vec_hat, vec, presence),
    "mask": F.binary_cross_entropy_with_logits(logit, presence.to(logit.dtype)),
    "reg": z.square().sum(-1).mean(),
    "topo": topology_contrastive_loss(unit, classes, cfg.tau_topo),
    "tree": tree_triplet_loss(
      unit, anchors, candidates, distances.lookup(classes[anchors], classes[candidates]), cfg.delta_tree
    ),
  }
  total = out["attr"] + cfg.lambda_mask * out["mask"] + cfg.lambda_reg * out["reg"]
  if cfg.use_topo_loss:
    total = total + cfg.lambda_topo * out["topo"]
  if cfg.use_tree_loss:
    total = total + cfg.lambda_tree * out["tree"]
  return {"total": total, **out}


# ---------------------------------------------------------------------------------------- metrics
def topology_1nn(z: torch.Tensor, classes: torch.Tensor, chunk: int = 4096) -> float:
  """Topology 1-NN consistency: fraction of samples whose cosine-nearest other sample shares their class.

  Args:
    z: [N, D] codes (N >= 2); classes: [N] int64 topology class ids; chunk: rows per similarity block.
  """
  unit = F.normalize(z, dim=-1)
  n = unit.shape[0]
  nearest = torch.empty(n, dtype=torch.int64, device=unit.device)
  for start in range(0, n, chunk):
    rows = torch.arange(start, min(start + chunk, n), device=unit.device)
    sim = unit[rows] @ unit.T
    sim[torch.arange(len(rows), device=unit.device), rows] = -math.inf
    nearest[rows] = sim.argmax(1)
  return float((classes[nearest] == classes).to(torch.float32).mean())


def _average_ranks(x: np.ndarray) -> np.ndarray:
  """0-based ranks of `x` [P], ties sharing their average rank."""
  order = np.argsort(x, kind="stable")
  _, start, count = np.unique(x[order], return_index=True, return_counts=True)
  ranks = np.empty(len(x), dtype=np.float64)
  ranks[order] = np.repeat(start + 0.5 * (count - 1), count)
  return ranks


def spearman_correlation(x: np.ndarray, y: np.ndarray) -> float:
  """Spearman rank correlation of two [P] samples (average ranks for ties); nan if either is constant."""
  rx = _average_ranks(np.asarray(x, dtype=np.float64))
  ry = _average_ranks(np.asarray(y, dtype=np.float64))
  rx, ry = rx - rx.mean(), ry - ry.mean()
  denom = math.sqrt(float((rx * rx).sum() * (ry * ry).sum()))
  return float((rx * ry).sum() / denom) if denom > 0.0 else math.nan


def spearman_latent_ted(
  z: torch.Tensor,
  classes: torch.Tensor,
  distances: TreeDistanceTable,
  pairs: int = 10_000,
  generator: torch.Generator | None = None,
) -> float:
  """Spearman correlation between cosine latent distance and tree-edit distance over random pairs.

  Args:
    z: [N, D] codes (N >= 2).
    classes: [N] int64 topology class ids of the samples, on z's device.
    distances: tree-edit distances between the class ids (on z's device).
    pairs: number of random pairs (i, j), i != j, drawn with `generator` (on z's device).
  """
  n = z.shape[0]
  i = torch.randint(0, n, (pairs,), generator=generator, device=z.device)
  j = (i + torch.randint(1, n, (pairs,), generator=generator, device=z.device)) % n
  unit = F.normalize(z, dim=-1)
  latent = 1.0 - (unit[i] * unit[j]).sum(-1)
  ted = distances.table[classes[i], classes[j]]
  both = torch.stack([latent, ted]).cpu().numpy()  # one host transfer
  return spearman_correlation(both[0], both[1])


# --------------------------------------------------------------------------------------- training
def _batches(
  n: int, batch: int, generator: torch.Generator | None, device: torch.device, keep_remainder: bool
) -> list[torch.Tensor]:
  """Shuffled index batches of size `batch`; the last n % batch indices form a smaller last batch with
  `keep_remainder` (evaluation: every design counts), else they are dropped (training: a fresh shuffle each epoch
  drops others). One batch of all n if n < batch."""
  perm = torch.randperm(n, generator=generator, device=device)
  if n < batch:
    return [perm]
  full = list(perm[: n // batch * batch].view(-1, batch))
  return full + [perm[n // batch * batch :]] if keep_remainder and n % batch else full


def _mean_losses(
  model: RAE, cfg: RAEConfig, data: MorphologyDataset, generator: torch.Generator | None, step: Callable | None
) -> dict[str, float]:
  """Mean losses over one shuffled pass of `data`, batches weighted by their size; `step(total)` is called per
  batch if given (training, which drops the remainder batch; evaluation keeps it)."""
  sums = torch.zeros(len(LOSS_KEYS), device=data.vec.device)
  batches = _batches(len(data), cfg.batch, generator, data.vec.device, keep_remainder=step is None)
  for idx in batches:
    losses = rae_losses(model, cfg, data.vec[idx], data.presence[idx], data.classes[idx], data.distances, generator)
    if step is not None:
      step(losses["total"])
    sums += len(idx) * torch.stack([losses[k].detach() for k in LOSS_KEYS])
  count = sum(len(idx) for idx in batches)
  return dict(zip(LOSS_KEYS, (sums / count).tolist(), strict=True))  # one host transfer


def train_rae(
  space: DesignSpace,
  cfg: RAEConfig,
  generator: torch.Generator | None = None,
  log: Callable[[str], object] = print,
  data: MorphologyDataset | None = None,
) -> tuple[RAE, list[dict[str, float]]]:
  """Train an RAE with Adam on `cfg.dataset_size` random designs of `space` (or on `data` if given).

  The model's initial weights come from torch's global generator; `generator` (on `space.device`)
  draws the data set, the batch order and the tree triplets.

  Returns:
    (the trained model on `space.device`, in train mode; one dict per epoch with "epoch", "seconds"
    and the mean of every `LOSS_KEYS` entry over the epoch's batches).
  """
  t0 = time.perf_counter()
  if data is None:
    data = MorphologyDataset(space, cfg.dataset_size, generator)
  log(
    f"[rae] {space.spec.name}: {len(data)} designs, {data.num_classes} topology classes, "
    f"{space.num_slots} slots on {space.device} ({time.perf_counter() - t0:.1f} s)"
  )
  model = RAE(space.num_slots, cfg).to(space.device)
  optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)

  def step(total: torch.Tensor) -> None:
    optimiser.zero_grad(set_to_none=True)
    total.backward()
    optimiser.step()

  history = []
  model.train()
  for epoch in range(1, cfg.epochs + 1):
    t_epoch = time.perf_counter()
    means = _mean_losses(model, cfg, data, generator, step)
    history.append({"epoch": epoch, "seconds": time.perf_counter() - t_epoch, **means})
    log(
      f"epoch {epoch:4d}/{cfg.epochs} | total {means['total']:.4f} | attr {means['attr']:.4f} | "
      f"mask {means['mask']:.4f} | reg {means['reg']:.4f} | topo {means['topo']:.4f} | tree {means['tree']:.4f} | "
      f"{history[-1]['seconds']:.1f} s"
    )
  return model, history


@torch.no_grad()
def encode_dataset(encoder: nn.Module, data: MorphologyDataset, batch: int = 8192) -> torch.Tensor:
  """[N, code_dim] codes of all of `data`'s designs, in batches of `batch`."""
  return torch.cat([encoder(data.vec[s : s + batch], data.presence[s : s + batch]) for s in range(0, len(data), batch)])


@torch.no_grad()
def evaluate_rae(
  model: RAE,
  data: MorphologyDataset,
  cfg: RAEConfig,
  generator: torch.Generator | None = None,
  pairs: int = 10_000,
) -> dict:
  """Held-out diagnostics [13.8] on `data` (model in eval mode; its mode is restored).

  Returns:
    {"losses": mean `LOSS_KEYS` over all of `data` in batches of `cfg.batch`, "topology_1nn": float in [0, 1],
    "spearman": float in [-1, 1] over `pairs` random pairs, "classes": number of topology classes}.
  """
  was_training = model.training
  model.eval()
  losses = _mean_losses(model, cfg, data, generator, None)
  z = encode_dataset(model.encoder, data, cfg.batch)
  model.train(was_training)
  return {
    "losses": losses,
    "topology_1nn": topology_1nn(z, data.classes),
    "spearman": spearman_latent_ted(z, data.classes, data.distances, pairs, generator),
    "classes": data.num_classes,
  }


# ------------------------------------------------------------------------------------ persistence
class MorphologyEncoder(nn.Module):
  """A frozen E_psi for co-design: forward(vec [N, S, 12] float32, presence [N, S] bool) -> z [N, code_dim].

  Attributes:
    task: the task it was trained on; config: its `RAEConfig`; encoder: the `RAEEncoder`.
  """

  def __init__(self, num_slots: int, cfg: RAEConfig, task: str):
    super().__init__()
    self.task = task
    self.config = cfg
    self.encoder = RAEEncoder(num_slots, cfg)

  @torch.no_grad()
  def forward(self, vec: torch.Tensor, presence: torch.Tensor) -> torch.Tensor:
    return self.encoder(vec, presence)


def save_encoder(path: str | Path, model: RAE, cfg: RAEConfig, task: str) -> Path:
  """Write the encoder of `model` with its config and task to `path` atomically (`save_atomic`)."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  payload = {
    "task": task,
    "num_slots": model.encoder.slot_embed.num_embeddings,
    "config": dataclasses.asdict(cfg),
    "encoder": {k: v.detach().cpu() for k, v in model.encoder.state_dict().items()},
  }
  return save_atomic(payload, path)


ENCODER_KEYS = ("task", "num_slots", "config", "encoder")
"""Entries of the file `save_encoder` writes."""


def read_encoder(path: str | Path) -> dict:
  """The contents of an encoder file written by `save_encoder` (tensors on the CPU; errors: `load_saved`)."""
  return load_saved(path, ENCODER_KEYS, "encoder file", "an RAE encoder file (python -m gecode_warp.rae writes them)")


def load_encoder(path: str | Path, device: torch.device | str = "cpu") -> MorphologyEncoder:
  """The frozen encoder saved by `save_encoder`, on `device` in eval mode (errors: `read_encoder`)."""
  payload = read_encoder(path)
  encoder = MorphologyEncoder(payload["num_slots"], RAEConfig(**payload["config"]), payload["task"])
  encoder.encoder.load_state_dict(payload["encoder"])
  return encoder.to(device).eval().requires_grad_(False)
