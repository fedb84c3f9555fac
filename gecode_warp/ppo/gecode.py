"""GeCode: Morphogene-driven co-design on top of BodyGen's PPO [13.3-13.5].

Each episode draws one Morphogene from the pool's sampling distribution when it starts and keeps
it, index and vector, for the whole episode [13.3]: episodes run on across epochs here (the
rollout horizon is far shorter than an episode), and the anchor they drew may move or be
eliminated meanwhile. The gene conditions the design and control stacks (and the critic) through
AdaConcat. When a world commits its design, the frozen RAE encoder codes it, the episode's hit is
judged against its own gene, and the proximity bonus lambda_hit * hit is added to the Monte-Carlo
return of that episode's design states (not to control advantages). After every epoch the pool
gathers the episodes that finished in it; once they hold about an epoch of transitions (the paper's
epoch of whole episodes) it moves its anchors with them (hits, local/global best, adaptive beta),
eliminates and resamples. All of it runs on the device without host synchronisation.
"""

from __future__ import annotations

import dataclasses

import torch

from .. import distributed
from ..config import PPOConfig
from ..env import CoDesignEnv
from ..morphogene.data import morphology_vectors
from ..morphogene.genes import MorphogeneConfig, MorphogenePool, adaconcat_diagnostics, proximity_hit
from ..morphogene.rae import MorphologyEncoder
from ..policies import GeneConditioning
from .bodygen import BodyGenPPO


class GeCodePPO(BodyGenPPO):
  """BodyGenPPO with a Morphogene pool.

  Args:
    env, cfg: as for `BodyGenPPO`.
    encoder: the frozen RAE encoder of the task (`load_encoder`).
    genes: pool hyper-parameters (`window_steps=None`: one epoch's transitions, horizon x worlds over all ranks).
    gene2body / gene2brain: condition the design / control stacks (ablations turn one off).
    direct_concat: Direct-Concat ablation instead of AdaConcat.
    update_genes: move, eliminate and resample anchors (off: the `--no-gecode.gene-update` ablation).
    seed: seed of the anchor draws.
  """

  def __init__(
    self,
    env: CoDesignEnv,
    cfg: PPOConfig,
    encoder: MorphologyEncoder,
    genes: MorphogeneConfig,
    *,
    gene2body: bool = True,
    gene2brain: bool = True,
    direct_concat: bool = False,
    update_genes: bool = True,
    seed: int = 0,
  ):
    if encoder.task != env.spec.name:
      raise ValueError(f"the encoder was trained on {encoder.task!r}, the env runs {env.spec.name!r}")
    stages = (0, 1) * gene2body + (2,) * gene2brain
    code_dim = encoder.config.code_dim
    super().__init__(env, cfg, GeneConditioning(code_dim, stages=tuple(stages), direct=direct_concat))
    dev, n, H = env.device, env.num_worlds, self.horizon
    if genes.window_steps is None:  # the paper's epoch: about one batch of transitions, over all ranks
      genes = dataclasses.replace(genes, window_steps=H * n * distributed.world_size())
    self.encoder, self.gene_cfg, self.update_genes = encoder, genes, update_genes
    self.generator = torch.Generator(device=dev).manual_seed(seed)
    initial = self.encode(env.space.random(genes.num_genes, self.generator))  # anchors from the latent space
    self.pool = MorphogenePool(initial, genes).to(dev)
    distributed.broadcast_state(self.pool)
    self.gene_of_world = self.pool.sample(n, self.generator)  # [N] anchor index of each world's episode
    self.gene_vector = self.pool.genes[self.gene_of_world]  # [N, g] its Morphogene, fixed for the episode
    self.hit = torch.zeros(n, dtype=torch.bool, device=dev)  # [N] the committed design hit its gene
    self.code = torch.zeros(n, code_dim, device=dev)  # [N, g] RAE code of each world's committed design
    self.episodes = {
      "gene": torch.zeros(H, n, dtype=torch.int64, device=dev),
      "code": torch.zeros(H, n, code_dim, device=dev),
      "return": torch.zeros(H, n, device=dev),
      "length": torch.zeros(H, n, dtype=torch.int64, device=dev),
      "done": torch.zeros(H, n, dtype=torch.bool, device=dev),
      "hit": torch.zeros(H, n, dtype=torch.bool, device=dev),
    }

  def encode(self, state) -> torch.Tensor:
    """[N, g] RAE codes of designs."""
    vec, presence = morphology_vectors(self.env.space, state)
    return self.encoder(vec, presence)

  def current_gene(self) -> torch.Tensor:
    return self.gene_vector

  def eval_gene(self, n: int) -> torch.Tensor:
    """Deterministic evaluation uses the anchor with the largest sampling probability."""
    return self.pool.genes[self.pool.probs.argmax()].expand(n, -1)

  def after_step(self, t: int, info: dict) -> torch.Tensor:
    committed, done = info["design_committed"], info["episode_done"]
    code = self.encode(self.env.design)
    self.code.copy_(torch.where(committed[:, None], code, self.code))
    self.hit.copy_(torch.where(committed, proximity_hit(code, self.gene_vector, self.gene_cfg), self.hit))
    ep = self.episodes
    ep["gene"][t].copy_(self.gene_of_world)
    ep["code"][t].copy_(self.code)
    ep["return"][t].copy_(info["episode_return"])
    ep["length"][t].copy_(info["episode_length"])
    ep["done"][t].copy_(done)
    ep["hit"][t].copy_(self.hit)
    target = info["episode_return"] + self.gene_cfg.lambda_hit * self.hit
    # new episodes of finished worlds draw their Morphogene now
    self.gene_of_world.copy_(
      torch.where(done, self.pool.sample(self.env.num_worlds, self.generator), self.gene_of_world)
    )
    self.gene_vector.copy_(torch.where(done[:, None], self.pool.genes[self.gene_of_world], self.gene_vector))
    self.hit.copy_(self.hit & ~done)
    return target

  def adaconcat_diagnostics(self, max_robots: int = 16) -> dict[str, torch.Tensor]:
    """Mean D_limb, D_mod and R_between [13.8] of the control stack's conditions under the most probable anchor,
    over up to `max_robots` current robots with >= 2 limbs (device scalars, NaN without such a robot; logging)."""
    stage = 2 if self.policy._conditioned[2] else 0
    if not self.policy._conditioned[stage]:
      return {}
    obs = self.env.obs
    eligible = obs.limb_valid.sum(1) >= 2
    worlds = torch.argsort((~eligible).to(torch.int8), stable=True)[:max_robots]  # eligible robots first
    keep = eligible[worlds].float()
    gene = self.eval_gene(worlds.shape[0])  # the most probable anchor
    valid = obs.limb_valid[worlds] & eligible[worlds, None]
    with torch.no_grad():
      cond = self.policy.ada[stage](gene, obs.limb_index[worlds])
      values = adaconcat_diagnostics(cond, gene, valid)
    return {k: (torch.nan_to_num(v) * keep).sum() / keep.sum() for k, v in values.items()}

  def end_epoch(self) -> dict[str, torch.Tensor]:
    """The Morphogene update with this epoch's finished episodes (`MorphogenePool.update`); device scalars for
    logging."""
    ep = {k: distributed.gather_cat(v.flatten(0, 1)) for k, v in self.episodes.items()}  # every rank's episodes
    done = ep["done"]
    hit_rate = (ep["hit"] & done).sum() / done.sum().clamp_min(1)
    out = {"hit_rate": hit_rate}
    if self.update_genes:
      stats = self.pool.update(ep["gene"], ep["code"], ep["return"], ep["length"], ep["hit"], done)
      out["judged"] = stats["judged"].float()
      out["eliminated"] = stats["eliminated"].sum().float()
    out["alive"] = self.pool.alive.sum().float()
    out["p_max"] = self.pool.probs.max()
    return out
