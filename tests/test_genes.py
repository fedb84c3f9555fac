"""Morphogene equations against hand-computed examples [13.3-13.5, 13.8]."""

import math

import pytest
import torch

from gecode_warp.morphogene.genes import (
  AdaConcat,
  MorphogeneConfig,
  MorphogenePool,
  adaconcat_diagnostics,
  proximity_hit,
  proximity_reward,
)


def test_adaconcat_equation_and_direct_ablation():
  ada = AdaConcat(gene_dim=2, num_index=8, embed=3)
  with torch.no_grad():
    ada.embedding.weight.copy_(torch.arange(24, dtype=torch.float32).reshape(8, 3) / 10)
    ada.modulation.weight.zero_()
    ada.modulation.bias.copy_(torch.tensor([2.0, 3.0, 0.5, -1.0, 1.0, 2.0]))  # delta, alpha, beta
  gene = torch.tensor([[1.0, 2.0]])
  out = ada(gene, torch.tensor([[0, 5]]))
  expected = torch.tensor([2.0, 3.0]) * ((1 + torch.tensor([0.5, -1.0])) * gene[0] + torch.tensor([1.0, 2.0]))
  torch.testing.assert_close(out, expected.expand(1, 2, 2))
  direct = AdaConcat(gene_dim=2, num_index=8, embed=3, direct=True)
  torch.testing.assert_close(direct(gene, torch.tensor([[0, 5, 7]])), gene[:, None].expand(1, 3, 2))


def test_diagnostics():
  """Robot 0: limbs (1, 0) and (0, 1) of gene (1, 1), a padded row ignored; robot 1: three limbs of gene (2, 0)."""
  cond = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [9.0, 9.0]], [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]])
  gene = torch.tensor([[1.0, 1.0], [2.0, 0.0]])
  d = adaconcat_diagnostics(cond, gene, torch.tensor([[True, True, False], [True, True, True]]))
  # robot 1: pair distances 2, 4, 2 over 3 pairs / |G| 2; distances to G 2, 0, 2; mu (2, 0): spread 8 of 20
  torch.testing.assert_close(d["d_limb"], torch.tensor([math.sqrt(2) / math.sqrt(2), 8 / 3 / 2]))
  torch.testing.assert_close(d["d_mod"], torch.tensor([1.0 / math.sqrt(2), 4 / 3 / 2]))
  torch.testing.assert_close(d["r_between"], torch.tensor([1.0 / 2.0, 8 / 20]))  # ||(.5,-.5)||^2 * 2 / (1 + 1)


def test_proximity_reward_threshold():
  cfg = MorphogeneConfig()
  genes = torch.tensor([[1.0, 0.0]]).expand(3, 2)
  angle = [math.acos(0.41), math.acos(0.39), 0.0]
  codes = torch.tensor([[math.cos(a), math.sin(a)] for a in angle])
  assert proximity_reward(codes, genes, cfg).tolist() == [1000.0, 0.0, 1000.0]
  assert proximity_hit(codes, genes, cfg).tolist() == [True, False, True]


def test_update_beta_elimination_and_sampling():
  cfg = MorphogeneConfig(num_genes=3, min_hits=2, top_n=2, eta=0.1, window_steps=0)
  genes = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
  pool = MorphogenePool(genes, cfg)
  # gene 0: hits with returns 10, 4 (codes near (1,0)); gene 1: hits 20, 2, 1; gene 2: one hit only
  z = torch.tensor([[1.0, 0.1], [1.0, -0.1], [0.1, 1.0], [0.0, 1.0], [-0.1, 1.0], [-1.0, 0.0], [0.0, -1.0]])
  gi = torch.tensor([0, 0, 1, 1, 1, 2, 0])  # the last one is a miss (cos 0 < 0.4)
  ret = torch.tensor([10.0, 4.0, 20.0, 2.0, 1.0, 50.0, 99.0])
  valid = torch.ones(7, dtype=torch.bool)
  hit = proximity_hit(z, genes[gi], cfg)
  assert hit.tolist() == [True] * 6 + [False]
  out = pool.update(gi, z, ret, torch.full((7,), 30), hit, valid)
  assert out["judged"].item()
  assert out["hits"].tolist() == [2, 3, 1]
  # global best is gene 2's single hit (R 50); beta_0 = min(1, (50 - 10) / 50) = 0.8, beta_1 = (50 - 20) / 50 = 0.6
  torch.testing.assert_close(out["beta"], torch.tensor([0.8, 0.6, 0.0]))
  g0 = 0.9 * genes[0] + 0.1 * (0.2 * z[0] + 0.8 * z[5])
  g1 = 0.9 * genes[1] + 0.1 * (0.4 * z[2] + 0.6 * z[5])
  g2 = 0.9 * genes[2] + 0.1 * z[5]
  torch.testing.assert_close(pool.genes, torch.stack([g0, g1, g2]))
  # gene 2 has 1 < 2 hits: eliminated; p = softmax of the mean top-2 returns (7 and 11)
  assert pool.alive.tolist() == [True, True, False] and out["eliminated"].tolist() == [False, False, True]
  torch.testing.assert_close(pool.probs, torch.cat([torch.softmax(torch.tensor([7.0, 11.0]), 0), torch.zeros(1)]))
  assert pool.best() == 1
  draws = pool.sample(4000, torch.Generator().manual_seed(0))
  assert (draws != 2).all() and abs((draws == 1).float().mean().item() - pool.probs[1].item()) < 0.03
  # episodes of an eliminated anchor are ignored; with no hits at all the best-ranked survivor is kept
  out = pool.update(
    torch.tensor([2, 0]),
    torch.tensor([[-1.0, 0.0], [0.0, -1.0]]),
    torch.tensor([1.0, 1.0]),
    torch.tensor([30, 30]),
    torch.tensor([True, False]),
    torch.ones(2, dtype=torch.bool),
  )
  assert out["hits"].tolist() == [0, 0, 0]
  assert pool.alive.sum().item() == 1 and pool.probs.sum().item() == 1.0


def test_hit_sets_are_the_episodes_own_hits():
  """K_i holds the episodes judged hits against the gene that conditioned them, not against where the anchor is now:
  an episode of anchor 1 whose code is orthogonal to it counts, one whose code equals it but missed does not."""
  cfg = MorphogeneConfig(num_genes=2, min_hits=1, top_n=1, window_steps=0)
  pool = MorphogenePool(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), cfg)
  codes = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
  hit = torch.tensor([True, False])
  lengths, valid = torch.tensor([30, 30]), torch.ones(2, dtype=torch.bool)
  out = pool.update(torch.tensor([1, 1]), codes, torch.tensor([3.0, 9.0]), lengths, hit, valid)
  assert out["hits"].tolist() == [0, 1] and out["q"].tolist() == [0.0, 3.0]
  torch.testing.assert_close(pool.genes[1], torch.tensor([0.1, 0.9]))  # moved towards the hit's code


def test_an_epoch_without_finished_episodes_changes_nothing():
  cfg = MorphogeneConfig(num_genes=3, window_steps=0)
  pool = MorphogenePool(torch.eye(3)[:, :2] + 0.1, cfg)
  before = {k: v.clone() for k, v in pool.state_dict().items()}
  none = torch.zeros(4, dtype=torch.bool)
  pool.update(torch.zeros(4, dtype=torch.long), torch.ones(4, 2), torch.ones(4), torch.full((4,), 30), ~none, none)
  for k, v in pool.state_dict().items():
    assert torch.equal(v, before[k])


def test_anchors_are_judged_once_the_window_holds_its_transitions():
  """Five anchors, 10 finished 30-step episodes per epoch, 2 hits per anchor each: an epoch alone has too few hits for
  H_min 5, so a per-epoch judgment would eliminate all anchors but one. A 900-step window gathers three epochs: then
  the anchors move once, with their window's best hits, all six-hit anchors are kept, p is set from their top returns,
  and the next window starts empty."""
  cfg = MorphogeneConfig(num_genes=5, min_hits=5, top_n=2, window_steps=900)
  genes = torch.eye(5)
  pool = MorphogenePool(genes, cfg)
  gi = torch.arange(10) % 5
  lengths, valid = torch.full((10,), 30), torch.ones(10, dtype=torch.bool)
  for epoch in range(3):
    returns = torch.arange(10.0) + 10 * epoch  # anchor a: returns a + 10 e and a + 5 + 10 e
    out = pool.update(gi, genes[gi] + 0.1 * epoch, returns, lengths, valid, valid)
    assert out["hits"].tolist() == [2 * (epoch + 1)] * 5 and out["judged"].item() == (epoch == 2)
    if epoch < 2:
      assert pool.gathered_steps.item() == 300 * (epoch + 1)
      torch.testing.assert_close(pool.genes, genes)
      torch.testing.assert_close(pool.probs, torch.full((5,), 0.2))
  assert out["eliminated"].sum().item() == 0 and pool.alive.all()
  # q_a = mean of the two best returns, a + 25 and a + 20; every anchor's local best is its epoch-2 hit a + 25 at
  # code e_a + 0.2, the global best anchor 4's (R 29): beta_a = (29 - (a + 25)) / 29
  q = torch.arange(5.0) + 22.5
  torch.testing.assert_close(out["q"], q)
  torch.testing.assert_close(pool.probs, torch.softmax(q, 0))
  beta = (29 - (torch.arange(5.0) + 25)) / 29
  torch.testing.assert_close(out["beta"], beta)
  target = (1 - beta[:, None]) * (genes + 0.2) + beta[:, None] * (genes[4] + 0.2)
  torch.testing.assert_close(pool.genes, 0.9 * genes + 0.1 * target)
  assert pool.gathered_steps.item() == 0 and pool.gathered_hits.sum().item() == 0
  assert torch.isinf(pool.best_return).all() and torch.isinf(pool.top_returns).all()
  with pytest.raises(ValueError, match="window_steps must be None or >= 0, got -1"):
    MorphogeneConfig(window_steps=-1)
  with pytest.raises(ValueError, match="resolved window_steps"):
    MorphogenePool(genes, MorphogeneConfig(num_genes=5, window_steps=None))


def test_q_averages_the_hits_an_anchor_has_and_p_divides_it_by_the_temperature():
  """q_i is the mean of anchor i's top-N hit returns, over the hits it has when fewer than N; p = softmax(q / T).
  Anchor 0: hits 10, 8, 6 -> top 2 -> q_0 = 9; anchor 1: a single hit 4 -> q_1 = 4 (not 4 / 2). With T = 2:
  p = softmax(4.5, 2), p_0 = 1 / (1 + e^-2.5)."""
  cfg = MorphogeneConfig(num_genes=2, min_hits=1, top_n=2, temperature=2.0, window_steps=0)
  pool = MorphogenePool(torch.eye(2), cfg)
  gi = torch.tensor([0, 0, 0, 1])
  every = torch.ones(4, dtype=torch.bool)
  out = pool.update(gi, torch.eye(2)[gi], torch.tensor([10.0, 8.0, 6.0, 4.0]), torch.full((4,), 30), every, every)
  assert out["judged"].item() and pool.alive.tolist() == [True, True]
  torch.testing.assert_close(out["q"], torch.tensor([9.0, 4.0]))
  p0 = 1.0 / (1.0 + math.exp(-2.5))
  torch.testing.assert_close(pool.probs, torch.tensor([p0, 1.0 - p0]))
  assert pool.probs[0].item() == pytest.approx(0.924142, abs=1e-6)


def test_when_every_anchor_misses_h_min_the_best_ranked_one_survives():
  """Three anchors with one hit each (returns 1, 9, 50) and H_min 5: none has enough hits, so the one with the most
  hits is kept, ties broken by the higher q: anchor 2 (q = 50), which then has p = 1."""
  cfg = MorphogeneConfig(num_genes=3, min_hits=5, top_n=2, window_steps=0)
  pool = MorphogenePool(torch.eye(3), cfg)
  gi = torch.arange(3)
  every = torch.ones(3, dtype=torch.bool)
  out = pool.update(gi, torch.eye(3), torch.tensor([1.0, 9.0, 50.0]), torch.full((3,), 30), every, every)
  assert out["judged"].item() and out["hits"].tolist() == [1, 1, 1]
  assert pool.alive.tolist() == [False, False, True] and out["eliminated"].tolist() == [True, True, False]
  assert pool.probs.tolist() == [0.0, 0.0, 1.0] and pool.best() == 2
