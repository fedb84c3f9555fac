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


@pytest.mark.parametrize("direct", [False, True])
def test_adaconcat_of_selected_rows(direct):
  """Given flat row indices, the conditions of those rows alone: each row's own gene and path index."""
  torch.manual_seed(0)
  ada = AdaConcat(gene_dim=4, num_index=8, embed=3, direct=direct)
  gene, index = torch.randn(3, 4), torch.randint(0, 8, (3, 5))
  rows = torch.tensor([14, 0, 7, 7, 3])
  torch.testing.assert_close(ada(gene, index, rows), ada(gene, index).reshape(15, 4)[rows])
  torch.testing.assert_close(ada(gene, index, rows)[0], ada(gene[2:], index[2:, 4:])[0, 0])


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


def _judge(genes, gene_index, codes, returns, hit, lengths=None, valid=None, **cfg):
  """One judged window (window_steps 0) of a pool of `genes`; returns (pool, update stats)."""
  pool = MorphogenePool(torch.tensor(genes), MorphogeneConfig(num_genes=len(genes), window_steps=0, **cfg))
  k = len(gene_index)
  lengths = torch.full((k,), 30) if lengths is None else torch.tensor(lengths)
  valid = torch.ones(k, dtype=torch.bool) if valid is None else torch.tensor(valid)
  out = pool.update(
    torch.tensor(gene_index), torch.tensor(codes), torch.tensor(returns), lengths, torch.tensor(hit), valid
  )
  return pool, out


def test_beta_divides_by_the_magnitude_of_a_negative_global_return():
  """Paper Eq. (update): beta_i = min(1, (R_glob - R_loc_i) / max(|R_glob|, 1)). Anchor 0's best hit returns -5 at
  code (0, 1), anchor 1's -4 at (1, 0): R_glob = -4, so beta_0 = (-4 + 5) / 4 = 0.25 (not 1 / max(-4, 1) = 1) and
  G_0 <- 0.9 (1, 1) + 0.1 (0.75 (0, 1) + 0.25 (1, 0)) = (0.925, 0.975)."""
  pool, out = _judge(
    [[1.0, 1.0], [0.0, 1.0]], [0, 1], [[0.0, 1.0], [1.0, 0.0]], [-5.0, -4.0], [True, True], min_hits=1, top_n=1
  )
  torch.testing.assert_close(out["beta"], torch.tensor([0.25, 0.0]))
  torch.testing.assert_close(pool.genes[0], torch.tensor([0.925, 0.975]))


def test_beta_is_capped_at_one():
  """Paper Eq. (update): beta_i = min(1, ...). Anchor 0's best hit returns -10, the global best 10: (10 + 10) / 10 = 2
  is capped to 1, so the target is z_glob = (0, 2) itself and G_0 <- 0.9 (2, 0) + 0.1 (0, 2) = (1.8, 0.2) (an
  uncapped beta 2 would extrapolate to -z_loc + 2 z_glob)."""
  pool, out = _judge(
    [[2.0, 0.0], [1.0, 1.0]], [0, 1], [[2.0, 0.0], [0.0, 2.0]], [-10.0, 10.0], [True, True], min_hits=1, top_n=1
  )
  torch.testing.assert_close(out["beta"], torch.tensor([1.0, 0.0]))
  torch.testing.assert_close(pool.genes[0], torch.tensor([1.8, 0.2]))


def test_an_anchor_without_hits_does_not_move():
  """Spec 13.5.5: the update applies to every i with K_i non-empty. Anchor 1 has no hit (its episode missed), so it
  stays at (0, 3), while anchor 0 moves to 0.9 (1, 0) + 0.1 (0, 1) = (0.9, 0.1)."""
  pool, _ = _judge(
    [[1.0, 0.0], [0.0, 3.0]], [0, 1], [[0.0, 1.0], [5.0, 5.0]], [1.0, 2.0], [True, False], min_hits=0, top_n=1
  )
  torch.testing.assert_close(pool.genes, torch.tensor([[0.9, 0.1], [0.0, 3.0]]))


def test_the_window_counts_the_lengths_of_finished_episodes_only():
  """MorphogeneConfig.window_steps: the pool gathers the *finished* episodes' lengths until they sum to the window.
  One valid 30-step episode and an invalid entry of length 500 (not a finished episode): 30 of a 100-step window
  gathered, no judgment yet."""
  pool = MorphogenePool(torch.eye(2), MorphogeneConfig(num_genes=2, window_steps=100))
  out = pool.update(
    torch.tensor([0, 1]),
    torch.eye(2),
    torch.tensor([1.0, 2.0]),
    torch.tensor([30, 500]),
    torch.tensor([True, True]),
    torch.tensor([True, False]),
  )
  assert pool.gathered_steps.item() == 30 and not out["judged"].item()
  torch.testing.assert_close(pool.probs, torch.full((2,), 0.5))


def test_the_fallback_survivor_has_the_most_hits_before_the_best_q():
  """Spec 13.7: when all Morphogenes would be eliminated, keep the one with the most hits (ties broken by higher
  q_i). H_min 5; anchor 0 has 2 hits (returns 1, 1: q = 1), anchor 1 one hit (return 50: q = 50): anchor 0 is kept
  although its q is lower, and gets p = 1."""
  pool, out = _judge(
    [[1.0, 0.0], [0.0, 1.0]],
    [0, 0, 1],
    [[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
    [1.0, 1.0, 50.0],
    [True] * 3,
    min_hits=5,
    top_n=2,
  )
  assert out["hits"].tolist() == [2, 1]
  assert pool.alive.tolist() == [True, False] and pool.probs.tolist() == [1.0, 0.0]


def test_a_cosine_equal_to_tau_sim_is_a_hit():
  """Paper Eq. (proximity_reward) and spec 13.4: hit = 1[cos(z, G) >= tau_sim]. cos((1, 1, 1, 1), (1, 0, 0, 0)) = 1/2
  exactly, so with tau_sim = 0.5 it is a hit (and cos 1 / (2 sqrt 3) ~ 0.29 against (1, -1, 1, 0) is not)."""
  cfg = MorphogeneConfig(tau_sim=0.5)
  codes = torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
  genes = torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, -1.0, 1.0, 0.0]])
  assert proximity_hit(codes, genes, cfg).tolist() == [True, False]


def test_episodes_draw_anchors_with_the_sampling_probabilities():
  """Paper Sec. Morphogene-Conditioned Rollout: each rollout samples i ~ p. With p = (0.6, 0.3, 0.1) over three
  anchors (two anchors cannot tell a reversed Gumbel from the right one: their difference is symmetric), 20 000 draws
  hit each anchor with frequency p_i (binomial s.e. <= 0.0035)."""
  pool = MorphogenePool(torch.eye(3), MorphogeneConfig(num_genes=3, window_steps=0))
  pool.probs.copy_(torch.tensor([0.6, 0.3, 0.1]))
  draws = pool.sample(20000, torch.Generator().manual_seed(0))
  freq = torch.bincount(draws, minlength=3).float() / 20000
  torch.testing.assert_close(freq, torch.tensor([0.6, 0.3, 0.1]), rtol=0.0, atol=0.015)
