"""The Morphogene-space RAE: morphology vectors, data set, losses against hand-computed values, training and CLI."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gecode_warp import rae as rae_cli
from gecode_warp.design import DesignSpace
from gecode_warp.geometry import body_geometry
from gecode_warp.morphogene import rae as rae_module
from gecode_warp.morphogene.data import MORPH_DIM, MorphologyDataset, TreeDistanceTable, morphology_vectors
from gecode_warp.morphogene.rae import (
  RAE,
  RAEConfig,
  RAEEncoder,
  attribute_loss,
  encode_dataset,
  evaluate_rae,
  load_encoder,
  rae_losses,
  save_encoder,
  spearman_correlation,
  spearman_latent_ted,
  topology_1nn,
  topology_contrastive_loss,
  train_rae,
  tree_triplet_loss,
)
from gecode_warp.morphogene.trees import pairwise_tree_edit_distance

TINY = RAEConfig(batch=256, epochs=5, dataset_size=3000)


@pytest.fixture(scope="module")
def walker():
  space = DesignSpace("walker-regular")
  generator = torch.Generator().manual_seed(0)
  torch.manual_seed(0)
  data = MorphologyDataset(space, TINY.dataset_size, generator, chunk=1024)
  model, history = train_rae(space, TINY, generator, log=lambda line: None, data=data)
  return space, generator, data, model, history


# ------------------------------------------------------------------------------------------ data
def test_morphology_vectors_read_the_model_geometry():
  space = DesignSpace("crawler")
  state = space.random(64, torch.Generator().manual_seed(1))
  vec, presence = morphology_vectors(space, state)
  assert vec.shape == (64, space.num_slots, MORPH_DIM) and vec.dtype == torch.float32
  assert torch.equal(presence, state.slot_active)
  assert (vec[~presence] == 0).all()
  geo = body_geometry(space, state.slot_active, space.decode(state))
  p = presence
  torch.testing.assert_close(vec[..., 0:3][p], geo.body_pos[p].float())
  torch.testing.assert_close(vec[..., 3:7][p], geo.iquat[p].float())
  torch.testing.assert_close(vec[..., 7:10][p], geo.ipos[p].float())
  torch.testing.assert_close(vec[..., 10][p], geo.geom_size[..., 0][p].float())
  torch.testing.assert_close(vec[..., 11][p], state.latent[..., 2][p].float())
  torch.testing.assert_close(vec[..., 3:7][p].norm(dim=-1), torch.ones(int(p.sum())))
  assert (vec[:, 0, 11] == 0).all()  # the root has no motor


def test_dataset_classes_codes_and_distances():
  space = DesignSpace("walker-medium")
  data = MorphologyDataset(space, 500, torch.Generator().manual_seed(2), chunk=128)
  assert len(data) == 500 and data.vec.shape == (500, space.num_slots, MORPH_DIM)
  assert torch.equal(data.presence, data.slot_active)
  classes = data.classes.tolist()
  assert sorted(set(classes)) == list(range(data.num_classes))
  for i in range(0, 500, 7):  # classes across chunks agree with the canonical codes
    assert data.codes[i] == data.class_codes[classes[i]]
  assert len(set(data.class_codes)) == data.num_classes
  ids = torch.arange(data.num_classes)
  full = pairwise_tree_edit_distance(data.class_codes)
  table = data.distances.table  # computed once, kept where the classes are: lookups are device gathers
  assert table.shape == (data.num_classes,) * 2 and table.dtype == torch.float32 and table.device == data.classes.device
  np.testing.assert_array_equal(data.distances.lookup(ids, ids).numpy(), full)
  table = TreeDistanceTable(data.class_codes)
  np.testing.assert_array_equal(table.lookup(ids[:3], ids[1:]).numpy(), full[:3, 1:])
  with pytest.raises(ValueError, match="size must be >= 2 designs, got 1"):  # the losses draw pairs
    MorphologyDataset(space, 1, torch.Generator().manual_seed(0))


# ---------------------------------------------------------------------------------------- losses
def test_attribute_loss_counts_present_slots_only():
  presence = torch.tensor([[True, True, False], [True, False, False]])
  vec = torch.zeros(2, 3, MORPH_DIM)
  vec_hat = torch.full((2, 3, MORPH_DIM), 1e3)
  vec_hat[presence] = 0.0
  vec_hat[0, 0, 0], vec_hat[0, 1, 5], vec_hat[1, 0, 11] = 1.0, 2.0, -3.0
  vec_hat.requires_grad_(True)
  loss = attribute_loss(vec_hat, vec, presence)
  assert loss.item() == pytest.approx(((1 + 4) / 2 + 9 / 1) / 2)  # per morphology, then the batch mean
  loss.backward()
  assert (vec_hat.grad[~presence] == 0).all()


def test_topology_contrastive_loss_by_hand():
  unit = torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.0, 1.0], [-1.0, 0.0]])
  classes = torch.tensor([0, 0, 0, 1])  # sample 3 has no positive and is no anchor
  tau = 0.5
  e = math.exp
  a0 = (1.2 + 0.0) / 2 - math.log(e(1.2) + e(0.0) + e(-2.0))
  a1 = (1.2 + 1.6) / 2 - math.log(e(1.2) + e(1.6) + e(-1.2))
  a2 = (0.0 + 1.6) / 2 - math.log(e(0.0) + e(1.6) + e(0.0))
  expected = -(a0 + a1 + a2) / 3
  assert topology_contrastive_loss(unit, classes, tau).item() == pytest.approx(expected, rel=1e-6)
  # two classes of two: every anchor has one positive at similarity 0 among {0, -1, 0}
  square = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
  value = topology_contrastive_loss(square, torch.tensor([0, 0, 1, 1]), 0.1)
  assert value.item() == pytest.approx(math.log(2.0 + math.exp(-10.0)), rel=1e-6)
  alone = topology_contrastive_loss(square.requires_grad_(True), torch.arange(4), 0.1)
  assert alone.item() == 0.0
  alone.backward()


def test_tree_triplet_loss_by_hand():
  unit = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8], [0.8, 0.6]])
  anchors = torch.tensor([0, 3, 1])
  candidates = torch.tensor([0, 1, 2, 3])
  ted = torch.tensor(
    [
      [0.0, 1.0, 3.0, 2.0],  # i+ = 1 (d 1.0), i- = 2 (d 0.4): 1.0 - 0.4 + 0.2 = 0.8
      [2.0, 2.0, 2.0, 0.0],  # all others equally far: no triplet
      [4.0, 0.0, 1.0, 4.0],  # i+ = 2 (d 0.2), i- = 0 (first of the largest, d 1.0): hinge 0
    ]
  )
  assert tree_triplet_loss(unit, anchors, candidates, ted, 0.2).item() == pytest.approx(0.4)
  # an isomorphic other sample (distance 0) is a valid positive; the anchor itself never is
  ted0 = torch.tensor([[0.0, 0.0, 3.0, 2.0]])
  assert tree_triplet_loss(unit, anchors[:1], candidates, ted0, 0.2).item() == pytest.approx(0.8)
  ted_self = torch.tensor([[0.0, 3.0, 1.0, 3.0]])  # i+ = 2 (d 0.4), i- = 1 (d 1.0): hinge 0
  assert tree_triplet_loss(unit, anchors[:1], candidates, ted_self, 0.2).item() == pytest.approx(0.0)
  # candidates in another order than the batch rows: ted's columns follow the candidates, so i+ = row 1 (d 1.0) and
  # i- = row 3 (d 0.2): 1.0 - 0.2 + 0.2 = 1.0 (reading the batch rows by column number would give i- = row 0, 1.2)
  shuffled = torch.tensor([3, 1, 2])
  ted_shuffled = torch.tensor([[3.0, 1.0, 2.0]])
  assert tree_triplet_loss(unit, anchors[:1], shuffled, ted_shuffled, 0.2).item() == pytest.approx(1.0)


def test_code_regulariser_is_the_batch_mean_of_squared_code_norms():
  """L_reg = ||z_morph||_2^2 (eq. rae-objective), averaged over the batch: codes (1, 2, 3) and (0, 0, 2) give
  (14 + 4) / 2 = 9 (a mean over all code entries would give 18 / 6 = 3)."""
  z = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 2.0]])
  vec, presence = torch.zeros(2, 4, MORPH_DIM), torch.ones(2, 4, dtype=torch.bool)

  def model(vec, presence):  # the RAE's (code, reconstruction, presence logits), fixed
    return z, vec, torch.zeros(presence.shape)

  classes = torch.zeros(2, dtype=torch.int64)  # one topology class: no tree-edit distance to compute
  out = rae_losses(model, RAEConfig(), vec, presence, classes, TreeDistanceTable(["unused"]))
  assert out["reg"].item() == pytest.approx(9.0)


# --------------------------------------------------------------------------------------- metrics
def test_topology_1nn_and_spearman_by_hand():
  z = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.1, 0.9], [-1.0, 0.05]])
  # nearest: 0<->1, 2<->3, 4 -> 2 (cos 0.05/|.|) vs 0 (-1): 4 picks 2
  assert topology_1nn(z, torch.tensor([0, 0, 1, 1, 2]), chunk=2) == pytest.approx(4 / 5)
  assert topology_1nn(z, torch.tensor([0, 0, 1, 1, 1]), chunk=3) == pytest.approx(1.0)
  # ranks (0, 1, 2, 3) and (0, 1.5, 1.5, 3): centred products sum to 4.5, squares to 5 and 4.5
  rho = spearman_correlation(np.array([1.0, 2.0, 3.0, 4.0]), np.array([10, 20, 20, 40]))
  assert rho == pytest.approx(4.5 / math.sqrt(5.0 * 4.5))
  assert math.isnan(spearman_correlation(np.arange(4.0), np.ones(4)))
  stats = pytest.importorskip("scipy.stats")
  rng = np.random.default_rng(0)
  x, y = rng.normal(size=300), rng.integers(0, 6, size=300)
  assert spearman_correlation(x, y) == pytest.approx(stats.spearmanr(x, y).statistic, abs=1e-12)


def test_spearman_latent_ted_ranks_cosine_distance_against_tree_edit_distance():
  """Three designs at angles -0.5, 0, 0.5 rad: the pairs (0, 1) and (1, 2) are 1 - cos(0.5) = 0.122 apart in the
  latent and 1 edit apart, the pair (0, 2) 1 - cos(1) = 0.460 and 2 edits: distance ranks agree, rho = 1."""
  th = torch.tensor([-0.5, 0.0, 0.5])
  z = torch.stack([th.cos(), th.sin()], 1)
  table = TreeDistanceTable(["()", "(())", "((()))"])
  assert spearman_latent_ted(z, torch.arange(3), table, 200, torch.Generator().manual_seed(0)) == pytest.approx(1.0)


def test_spearman_latent_ted_draws_distinct_pairs_only():
  """Two designs: every pair i != j is the same pair (latent distance 1, tree-edit distance 2), so both samples are
  constant and the correlation is nan (a self pair would add distance 0 to both)."""
  z = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
  table = TreeDistanceTable(["()", "((()))"])
  assert math.isnan(spearman_latent_ted(z, torch.arange(2), table, 100, torch.Generator().manual_seed(0)))


# -------------------------------------------------------------------------------------- training
def test_short_training_lowers_the_loss_and_gives_metrics(walker):
  space, generator, data, model, history = walker
  assert [h["epoch"] for h in history] == list(range(1, 6))
  for h in history:
    assert all(math.isfinite(h[k]) for k in ("total", "attr", "mask", "reg", "topo", "tree"))
  assert history[-1]["total"] < 0.8 * history[0]["total"]
  assert history[-1]["attr"] < history[0]["attr"]
  held_out = MorphologyDataset(space, 1000, generator)
  metrics = evaluate_rae(model, held_out, TINY, generator, pairs=2000)
  assert model.training
  assert 0.0 <= metrics["topology_1nn"] <= 1.0
  assert -1.0 <= metrics["spearman"] <= 1.0
  assert set(metrics["losses"]) == {"total", "attr", "mask", "reg", "topo", "tree"}


def test_evaluation_losses_count_every_held_out_design(walker):
  """Held-out losses use the remainder batch too: the code regulariser (a per-design mean) over batches of 256, 256
  and 88 equals its value over one batch of all 600."""
  space, generator, _, model, _ = walker
  held_out = MorphologyDataset(space, 600, generator)
  batched = evaluate_rae(model, held_out, dataclasses.replace(TINY, batch=256), generator, pairs=10)
  whole = evaluate_rae(model, held_out, dataclasses.replace(TINY, batch=1024), generator, pairs=10)
  assert batched["losses"]["reg"] == pytest.approx(whole["losses"]["reg"], rel=1e-5)


def test_total_weights_the_components_and_ablations(walker):
  space, generator, data, model, _ = walker
  idx = torch.arange(256)
  args = (data.vec[idx], data.presence[idx], data.classes[idx], data.distances)
  for topo, tree in ((True, True), (False, True), (True, False), (False, False)):
    cfg = RAEConfig(use_topo_loss=topo, use_tree_loss=tree)
    with torch.no_grad():
      out = rae_losses(model, cfg, *args, torch.Generator().manual_seed(3))
    expected = out["attr"] + cfg.lambda_mask * out["mask"] + cfg.lambda_reg * out["reg"]
    expected = expected + topo * cfg.lambda_topo * out["topo"] + tree * cfg.lambda_tree * out["tree"]
    assert out["total"].item() == pytest.approx(expected.item(), rel=1e-6)


def test_save_load_round_trip_gives_identical_codes(walker, tmp_path):
  space, _, data, model, _ = walker
  path = save_encoder(tmp_path / "enc" / "encoder.pt", model, TINY, space.spec.name)
  assert path.exists() and not list(path.parent.glob("*.tmp"))
  encoder = load_encoder(path)
  assert encoder.task == "walker-regular" and encoder.config == TINY
  assert not any(p.requires_grad for p in encoder.parameters())
  model.eval()
  try:
    expected = encode_dataset(model.encoder, data)
  finally:
    model.train()
  got = encoder(data.vec, data.presence)
  assert got.shape == (len(data), TINY.code_dim) and not got.requires_grad
  assert torch.equal(got, expected)
  assert torch.equal(F.normalize(got[:5], dim=-1), F.normalize(expected[:5], dim=-1))


def test_cli_end_to_end(tmp_path, capsys):
  out = tmp_path / "rae"
  argv = ["--task", "glider-regular", "--epochs", "2", "--dataset-size", "600", "--batch", "128"]
  argv += ["--eval-size", "300", "--spearman-pairs", "500", "--no-use-tree-loss", "--device", "cpu", "--out", str(out)]
  rae_cli.main(argv)
  log = capsys.readouterr().out
  assert "epoch    2/2" in log and "1-NN" in log
  metrics = json.loads((out / "metrics.json").read_text())
  assert metrics["task"] == "glider-regular" and len(metrics["history"]) == 2
  assert metrics["config"]["use_tree_loss"] is False and metrics["config"]["epochs"] == 2
  assert set(metrics["final_losses"]) == {"total", "attr", "mask", "reg", "topo", "tree"}
  last = {k: v for k, v in metrics["history"][-1].items() if k not in ("epoch", "seconds")}
  assert metrics["final_losses"] == last  # the last epoch's losses, not the first's
  assert 0.0 <= metrics["eval"]["topology_1nn"] <= 1.0
  encoder = load_encoder(out / "encoder.pt")
  assert encoder.task == "glider-regular" and not encoder.config.use_tree_loss


TINY_ARGV = ["--task", "cheetah", "--epochs", "1", "--dataset-size", "64", "--batch", "32", "--device", "cpu"]
TINY_ARGV += ["--eval-size", "16", "--spearman-pairs", "10"]


def test_cli_writes_to_runs_rae_task_and_a_rerun_reproduces_it(tmp_path, capsys, monkeypatch):
  """README / --out help: the default output is runs/rae/<task> (made with its parents); running the same command
  again writes into it, and with the same seed (model init, data, batches, triplets) trains the same encoder. The held
  out set is --eval-size designs, the Spearman correlation draws --spearman-pairs pairs, and metrics.json keeps the
  whole run config (the run's own fields too), the training time and the numbers of the log line."""
  monkeypatch.chdir(tmp_path)
  sizes, pairs = [], []
  real_dataset, real_evaluate = rae_cli.MorphologyDataset, rae_cli.evaluate_rae

  def dataset_spy(space, size, generator):
    sizes.append(size)
    return real_dataset(space, size, generator)

  def evaluate_spy(model, data, cfg, generator, **kwargs):
    pairs.append(kwargs.get("pairs"))
    return real_evaluate(model, data, cfg, generator, **kwargs)

  monkeypatch.setattr(rae_cli, "MorphologyDataset", dataset_spy)
  monkeypatch.setattr(rae_cli, "evaluate_rae", evaluate_spy)
  first = rae_cli.main(TINY_ARGV)
  log = capsys.readouterr().out
  out = tmp_path / "runs" / "rae" / "cheetah"
  assert (out / "encoder.pt").is_file() and (out / "metrics.json").is_file()
  assert json.loads((out / "metrics.json").read_text()) == first
  assert (sizes, pairs) == ([16], [10])
  config = first["config"]
  assert (config["task"], config["eval_size"], config["spearman_pairs"], config["seed"]) == ("cheetah", 16, 10, 0)
  assert (config["out"], config["epochs"], config["dataset_size"]) == (None, 1, 64)
  assert first["train_seconds"] > 0.0
  ev = first["eval"]
  assert (
    f"1-NN {ev['topology_1nn']:.3f} | Spearman {ev['spearman']:.3f} -> {Path('runs/rae/cheetah/encoder.pt')}" in log
  )
  weights = load_encoder(out / "encoder.pt").state_dict()
  second = rae_cli.main(TINY_ARGV)  # into the directory the first run made
  strip = lambda history: [{k: v for k, v in h.items() if k != "seconds"} for h in history]  # noqa: E731
  assert strip(second["history"]) == strip(first["history"]) and second["eval"] == first["eval"]
  again = load_encoder(out / "encoder.pt").state_dict()
  assert all(torch.equal(again[k], weights[k]) for k in weights)


def test_cli_help_is_the_modules_description(capsys):
  """`python -m gecode_warp.rae --help` describes the command (its module docstring, with the ablation flags), not
  the run config's one-line docstring."""
  with pytest.raises(SystemExit):
    rae_cli.main(["--help"])
  out = " ".join(capsys.readouterr().out.split())
  assert out.startswith("usage: python -m gecode_warp.rae [-h]")
  assert "Ablations: `--no-use-topo-loss`, `--no-use-tree-loss`." in out


def test_cli_checks_its_output_directory_before_training(tmp_path, capsys):
  taken = tmp_path / "a_file"
  taken.write_text("")
  with pytest.raises(SystemExit) as exit_info:
    rae_cli.main(["--task", "cheetah", "--device", "cpu", "--out", str(taken)])
  assert exit_info.value.code == 2
  captured = capsys.readouterr()
  assert f"--out {taken} cannot be made a directory (FileExistsError" in captured.err
  assert captured.out == ""  # no training epoch ran


def test_cli_rejects_a_device_warp_cannot_run_on(capsys):
  with pytest.raises(SystemExit) as exit_info:
    rae_cli.main(["--task", "cheetah", "--device", "meta"])
  assert exit_info.value.code == 2
  assert "device must be cpu or cuda[:index] (the devices Warp simulates on), got 'meta'" in capsys.readouterr().err


SMALL_RAE = RAEConfig(token_dim=8, code_dim=3, layers=1, heads=2)


def test_the_code_mean_pools_the_present_slots():
  """Spec 13.7: per-slot tokens mean-pooled to the code; absent slots are not limbs (the mask chi). The code is the
  head of the mean of the encoder's token features over the present slots: 2 of 4 here, so the sum over them / 2."""
  torch.manual_seed(0)
  enc = RAEEncoder(4, SMALL_RAE).eval()
  vec = torch.randn(1, 4, 12)
  presence = torch.tensor([[True, True, False, False]])
  with torch.no_grad():
    tokens = enc.token(torch.cat([vec, enc.slot_embed.weight[None]], -1))
    h = enc.blocks(tokens, src_key_padding_mask=~presence)
    expected = enc.head((h[0, 0] + h[0, 1]) / 2.0)
    torch.testing.assert_close(enc(vec, presence)[0], expected)


def test_absent_slots_do_not_reach_the_code():
  """Spec 13.1 / 13.7: the morphology vector of a design is its present slots (chi marks them); what an absent slot
  holds must not change the code. The present slots' rows stay fixed while the absent ones are filled with noise."""
  torch.manual_seed(0)
  enc = RAEEncoder(4, SMALL_RAE).eval()
  vec = torch.randn(1, 4, 12)
  presence = torch.tensor([[True, True, False, False]])
  noisy = vec.clone()
  noisy[0, 2:] = 100.0 * torch.randn(2, 12)
  with torch.no_grad():
    torch.testing.assert_close(enc(noisy, presence), enc(vec, presence))


def test_the_tree_loss_draws_at_most_max_triplets_anchors(monkeypatch):
  """Paper table: "Maximum tree triplets per batch 64" (RAEConfig.max_triplets); candidates are a separate count
  (tree_candidates). With max_triplets 2 and tree_candidates 6 on a batch of 8, the tree loss sees 2 anchors and 6
  candidates."""
  seen = {}
  real = rae_module.tree_triplet_loss

  def spy(unit, anchors, candidates, ted, margin):
    seen["anchors"], seen["candidates"] = anchors.shape[0], candidates.shape[0]
    return real(unit, anchors, candidates, ted, margin)

  monkeypatch.setattr(rae_module, "tree_triplet_loss", spy)
  cfg = dataclasses.replace(SMALL_RAE, max_triplets=2, tree_candidates=6)
  torch.manual_seed(0)
  model = RAE(3, cfg)
  presence = torch.tensor([[True, True, True], [True, True, False], [True, False, False], [True, True, True]] * 2)
  classes = torch.tensor([0, 1, 2, 0] * 2)
  table = TreeDistanceTable(["((()))", "(())", "()"])
  rae_losses(model, cfg, torch.randn(8, 3, 12), presence, classes, table, torch.Generator().manual_seed(0))
  assert seen == {"anchors": 2, "candidates": 6}


def test_rae_defaults_are_the_papers_table():
  """Paper App. Hyperparameters (table "Hyperparameters of GeCode"): lambda_topo 8e-3, tau_topo 0.1, lambda_tree
  0.01, delta_tree 0.2, lambda_reg 0.01, lambda_mask 1.0, 64 triplets, token 128, d_g 32, Adam 5e-4, batch 2048,
  100 epochs."""
  cfg = RAEConfig()
  assert (cfg.lambda_topo, cfg.tau_topo, cfg.lambda_tree, cfg.delta_tree) == (8e-3, 0.1, 0.01, 0.2)
  assert (cfg.lambda_reg, cfg.lambda_mask, cfg.max_triplets) == (0.01, 1.0, 64)
  assert (cfg.token_dim, cfg.code_dim, cfg.lr, cfg.batch, cfg.epochs) == (128, 32, 5e-4, 2048, 100)
