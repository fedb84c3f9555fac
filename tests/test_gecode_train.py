"""A short GeCode run: RAE encoder, Morphogene-conditioned training, anchor logs, exact resume."""

import dataclasses
import json
import shutil

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from test_host_sync import HostSyncGuard

from gecode_warp.cli import parse_config
from gecode_warp.config import PPOConfig, TrainConfig
from gecode_warp.env import STAGE_CONTROL, CoDesignEnv
from gecode_warp.morphogene.genes import MorphogeneConfig, proximity_hit
from gecode_warp.morphogene.rae import MorphologyEncoder, RAEConfig, load_encoder
from gecode_warp.ppo.gecode import GeCodePPO
from gecode_warp.rae import main as rae_main
from gecode_warp.tasks import get_task
from gecode_warp.torch_io import file_sha256
from gecode_warp.train import CHECKPOINT, Trainer, _finish
from gecode_warp.train import main as train_main


@pytest.fixture(scope="module")
def encoder(tmp_path_factory):
  out = tmp_path_factory.mktemp("rae")
  rae_main(
    [
      "--task",
      "cheetah",
      "--epochs",
      "2",
      "--dataset-size",
      "2000",
      "--batch",
      "256",
      "--eval-size",
      "200",
      "--spearman-pairs",
      "200",
      "--out",
      str(out),
    ]
  )
  return out / "encoder.pt"


def args(encoder, run, interactions):
  return [
    "--algo",
    "gecode",
    "--gecode.encoder",
    str(encoder),
    "--task",
    "cheetah",
    "--num-worlds",
    "6",
    "--ppo.batch",
    "60",
    "--ppo.minibatch",
    "32",
    "--ppo.passes",
    "2",
    "--seed",
    "2",
    "--gecode.min-hits",
    "1",
    "--interactions",
    str(interactions),
    "--run-dir",
    str(run),
  ]


def test_gecode_run_logs_anchor_updates_and_resumes(encoder, tmp_path, capsys):
  straight, split = tmp_path / "straight", tmp_path / "split"
  train_main(args(encoder, straight, 360))
  out = capsys.readouterr().out
  assert "hits" in out and "genes" in out
  records = [json.loads(line) for line in (straight / "genes.jsonl").read_text().splitlines()]
  assert len(records) == 6 and len(records[0]["genes"]) == 5 and abs(sum(records[-1]["p"]) - 1) < 1e-5
  assert records[0]["genes"] != records[-1]["genes"]  # the anchors moved
  diag = records[-1]["adaconcat"]
  assert set(diag) == {"d_limb", "d_mod", "r_between"} and 0.0 <= diag["r_between"] <= 1.0
  events = EventAccumulator(str(straight))
  events.Reload()
  pool_tags = {"gecode/hit_rate", "gecode/alive", "gecode/p_max", "gecode/judged", "gecode/eliminated"}
  tags = set(events.Tags()["scalars"])
  assert pool_tags <= tags and not {t.replace("gecode/", "loss/") for t in pool_tags} & tags
  alive = [e.value for e in events.Scalars("gecode/alive")]
  assert alive == [float(sum(r["alive"])) for r in records]  # the pool's survivors at each log line
  final = torch.load(straight / CHECKPOINT, weights_only=False)
  train_main(args(encoder, split, 180))
  train_main(["--resume", str(split), "--interactions", "360"])  # the same run, extended
  resumed = torch.load(split / CHECKPOINT, weights_only=False)
  for k, v in final["policy"].items():
    torch.testing.assert_close(resumed["policy"][k], v, rtol=0, atol=0)
  torch.testing.assert_close(resumed["pool"]["genes"], final["pool"]["genes"], rtol=0, atol=0)
  # evaluation acts with the trained anchors: the saved pool's most probable one
  moved = tmp_path / "moved_encoder.pt"  # the same encoder at another path, as on another machine
  shutil.copy(encoder, moved)
  argv = ["--eval", str(straight / CHECKPOINT), "--eval-episodes", "2", "--gecode.encoder", str(moved)]
  cfg, state = parse_config(TrainConfig, argv, finish=_finish)
  assert cfg.num_worlds == 2 and cfg.algo == "gecode" and cfg.gecode.encoder == str(moved)
  trainer = Trainer(cfg)
  trainer.load_weights(state)
  torch.testing.assert_close(trainer.ppo.pool.genes, final["pool"]["genes"], rtol=0, atol=0)
  best = final["pool"]["genes"][final["pool"]["probs"].argmax()]
  torch.testing.assert_close(trainer.ppo.eval_gene(2), best.expand(2, -1), rtol=0, atol=0)


def test_resume_and_eval_take_only_the_encoder_the_run_trained_with(encoder, tmp_path, capsys):
  """A GeCode checkpoint records its encoder file's SHA-256: another encoder (a rerun of the RAE, another code size)
  or a missing one is a usage error that names the run's encoder, before any env is built."""
  run = tmp_path / "run"
  train_main(args(encoder, run, 60))
  capsys.readouterr()
  assert torch.load(run / CHECKPOINT, weights_only=False)["encoder_sha256"] == file_sha256(encoder)
  payload = torch.load(encoder, weights_only=False)
  first = next(iter(payload["encoder"]))
  payload["encoder"][first] = payload["encoder"][first] + 1.0  # same task and sizes, other weights
  other, missing = tmp_path / "other_encoder.pt", tmp_path / "moved_away.pt"
  torch.save(payload, other)
  for source in (["--resume", str(run), "--interactions", "120"], ["--eval", str(run / CHECKPOINT)]):
    for path, message in [
      (other, f"{other} is not the Morphogene encoder the run of {source[0]} {source[1]} trained with ({encoder},"),
      (missing, f"trained with the Morphogene encoder {encoder}, and {missing} is not a file: pass --gecode.encoder"),
    ]:
      with pytest.raises(SystemExit) as exit_info:
        train_main([*source, "--gecode.encoder", str(path)])
      assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_ablation_flags_and_missing_encoder(encoder, tmp_path, monkeypatch, capsys):
  run = tmp_path / "abl"
  train_main(args(encoder, run, 60) + ["--no-gecode.gene2body", "--gecode.direct-concat", "--no-gecode.gene-update"])
  state = torch.load(run / CHECKPOINT, weights_only=False)
  assert not any(k.startswith("ada.0") or k.startswith("ada.1") for k in state["policy"])
  monkeypatch.chdir(tmp_path)  # GeCode is the default algorithm; its default encoder path does not exist here
  for argv, message in [
    (["--num-worlds", "4"], "runs/rae/cheetah/encoder.pt is not a file"),
    (["--gecode.encoder", str(tmp_path / "nope.pt")], "nope.pt is not a file"),
  ]:
    with pytest.raises(SystemExit) as exit_info:
      train_main(["--task", "cheetah", "--run-dir", str(tmp_path / "x"), *argv])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_each_episode_keeps_the_gene_it_drew(encoder):
  """An episode is conditioned on the Morphogene vector it drew for its whole length [13.3], though its anchor moves
  meanwhile (here: by hand, as an epoch's update would); its hit is judged against that vector when it commits."""
  env = CoDesignEnv("cheetah", 6)
  ppo = GeCodePPO(env, PPOConfig(batch=60, minibatch=32, passes=1), load_encoder(encoder), MorphogeneConfig())
  env.reset()
  drawn = ppo.current_gene().clone()
  torch.testing.assert_close(drawn, ppo.pool.genes[ppo.gene_of_world], rtol=0, atol=0)
  ppo.pool.genes.add_(1.0)
  ppo.collect()  # 10 steps: every world commits its design at step 6, none ends its episode
  assert not ppo.episodes["done"].any()
  torch.testing.assert_close(ppo.store["gene"][:10], drawn.expand(10, -1, -1), rtol=0, atol=0)
  torch.testing.assert_close(ppo.current_gene(), drawn, rtol=0, atol=0)
  assert torch.equal(ppo.hit, proximity_hit(ppo.code, drawn, ppo.gene_cfg))
  assert torch.equal(ppo.episodes["hit"][-1], ppo.hit)


def test_gecode_rollout_and_gene_update_make_no_host_round_trip(encoder):
  env = CoDesignEnv("cheetah", 6)
  ppo = GeCodePPO(env, PPOConfig(batch=60, minibatch=32, passes=1), load_encoder(encoder), MorphogeneConfig(min_hits=1))
  assert ppo.gene_cfg.window_steps == ppo.pool.cfg.window_steps == 60  # one epoch: horizon 10 x 6 worlds
  env.reset()
  ppo.collect()  # a warm-up epoch
  ppo.update(ppo.build_batch())
  ppo.end_epoch()
  with HostSyncGuard():
    ppo.collect()
    ppo.build_batch()
    stats = ppo.end_epoch()
  assert stats["alive"].shape == () and 1 <= float(stats["alive"]) <= 5


def test_the_proximity_bonus_goes_to_design_targets_not_to_the_pool():
  """With tau_sim = -1 every committed design hits its gene. Each finished episode's design states train on its task
  return (its rewards in the rollout, summed) + lambda_hit, while the pool's episode returns, which rank the anchors,
  are the task returns alone [13.4]."""
  n = 4
  env = CoDesignEnv(dataclasses.replace(get_task("cheetah"), max_control_steps=2), n, seed=0)
  untrained = MorphologyEncoder(env.num_limbs, RAEConfig(), "cheetah").eval().requires_grad_(False)
  ppo = GeCodePPO(env, PPOConfig(batch=n * 8, minibatch=32, passes=1), untrained, MorphogeneConfig(tau_sim=-1.0))
  env.reset()
  ppo.collect()  # 8 steps: one whole episode per world (6 design + 2 control steps)
  s, ep, d = ppo.store, ppo.episodes, ppo.design
  assert ep["hit"][ep["done"]].all()
  assert s["done"][-1].all() and not s["done"][:-1].any()
  returns = s["reward"].sum(0)  # [N] each world's episode: the whole rollout
  assert returns.abs().max() < 100  # the bonus stands out
  torch.testing.assert_close(ep["return"][-1], returns)
  # the episode's design states, in slot 0 of their world's buffer
  assert d.ready[:, 0].all() and not d.ready[:, 1:].any()
  torch.testing.assert_close(d.target[:, 0], (returns + 1000.0)[:, None].expand(n, d.num_steps))


@pytest.fixture
def small_gecode(cheetah_env, learner):
  """A GeCode learner (untrained encoder, default Morphogene settings) on 2 Cheetah worlds, 4-transition batch."""
  torch.manual_seed(0)
  return learner("gecode", cheetah_env(2), PPOConfig(batch=4, minibatch=2, passes=1))


def _info(n, committed, done):
  return {
    "design_committed": torch.full((n,), committed),
    "episode_done": torch.full((n,), done),
    "episode_return": torch.zeros(n),
    "episode_length": torch.full((n,), 7),
  }


def test_the_hit_rate_is_over_finished_episodes(small_gecode):
  """end_epoch's hit rate: hits among the episodes that finished in the epoch. One of two worlds finished (a hit); the
  other world's running episode also hit, but has not finished: the rate is 1 / 1, not 2 / 1."""
  ppo = small_gecode
  ep = ppo.episodes
  ep["done"][0] = torch.tensor([True, False])
  ep["hit"][0] = torch.tensor([True, True])
  assert ppo.end_epoch()["hit_rate"].item() == 1.0


def test_a_finished_episode_reports_the_code_of_its_committed_design(small_gecode):
  """Spec 13.5.2: record the final design's code z_ik for the Morphogene update. At the step an episode ends the env
  has already reset that world, so the code must be the one kept at its commit (7, ..., 7 here), not the code of
  the world's new initial design."""
  ppo = small_gecode
  ppo.code.fill_(7.0)
  ppo.after_step(0, _info(2, committed=False, done=True))
  assert (ppo.episodes["code"][0] == 7.0).all()


def test_a_finished_episodes_last_state_is_valued_under_that_episodes_gene(cheetah_env, learner):
  """Spec 12.4.2: a row that ended an episode bootstraps on V of its stored final observation; under GeCode the
  critic is gene-conditioned (spec 13.7) and that state belongs to the finished episode, so V uses its Morphogene,
  not the one the world drew for its next episode. Cheetah episodes truncated after 2 control steps (t = 7); the
  truncated row's target is r + gamma V(final obs, old gene) (the recursion is cut there), in units of the tracker
  before the batch (its prior, std 1)."""
  torch.manual_seed(0)
  ppo = learner("gecode", cheetah_env(4), PPOConfig(batch=32, minibatch=8, passes=1))
  with torch.no_grad():  # make the gene matter to the control critic's value
    ppo.critic.ada[STAGE_CONTROL].modulation.bias.add_(1.0)
    ppo.critic.heads[STAGE_CONTROL][-1].weight.mul_(100.0)
  ppo.collect()
  s = ppo.store
  t = 7
  assert s["done"][t].all() and not s["terminated"][t].any()
  old, new = s["gene"][t], s["gene"][t + 1]
  assert (old != new).any(1).any()  # some world drew another anchor for its next episode
  batch = ppo.build_batch()
  with torch.no_grad():
    rows = ppo.obs_norm(s["final_rows"][t])
    v_final = ppo.critic.stage_value(STAGE_CONTROL, rows, s["final_index"][t], s["final_valid"][t], old)
  expected = s["reward"][t] + ppo.cfg.gamma * v_final
  target = batch.target[: 8 * 4].view(8, 4)[t] * ppo.control_scale.std.float()
  torch.testing.assert_close(target, expected, rtol=1e-5, atol=1e-4)


def test_deterministic_evaluation_uses_the_most_probable_anchor(small_gecode):
  """Deterministic evaluation conditions every world on the anchor of largest sampling probability p_i [13.5]."""
  ppo = small_gecode
  ppo.pool.probs.copy_(torch.tensor([0.1, 0.2, 0.4, 0.2, 0.1]))
  gene = ppo.eval_gene(3)
  assert gene.shape == (3, ppo.pool.genes.shape[1])
  assert torch.equal(gene, ppo.pool.genes[2].expand(3, -1))
  assert not torch.equal(ppo.pool.genes[2], ppo.pool.genes[1])  # the anchors differ, so the choice shows
