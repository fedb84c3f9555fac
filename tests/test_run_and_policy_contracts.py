"""Contracts of run management (log line, TensorBoard, atomic checkpoints, resume and --eval flags, evaluation) and of
the limb-token networks (stage parameters, head initialisation, padding, packing) that the other suites left open."""

import dataclasses
import json
import os
import re
import types

import pytest
import torch
import torch.utils.tensorboard
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from gecode_warp import DesignSpace, torch_io, train
from gecode_warp.config import GeCodeConfig, PPOConfig, TrainConfig
from gecode_warp.env import CoDesignEnv
from gecode_warp.export import export_mjcf
from gecode_warp.morphogene.rae import RAE, RAEConfig, save_encoder
from gecode_warp.policies import BodyGenCritic, BodyGenPolicy, GeneConditioning, LimbTransformer
from gecode_warp.policies.transformer import RowPacking
from gecode_warp.ppo.gecode import GeCodePPO
from gecode_warp.tasks import get_task
from gecode_warp.train import (
  CHECKPOINT,
  Trainer,
  _check_flags,
  _clock,
  _with_fields,
  add_pending,
  main,
  pending_totals,
  resolve,
)

CRAWLER = get_task("crawler")
TINY = [  # an epoch is horizon 10 x 2 worlds = 20 transitions: each world finishes a 9-step episode (`short_cheetah`)
  "--algo",
  "bodygen",
  "--task",
  "cheetah",
  "--num-worlds",
  "2",
  "--ppo.batch",
  "20",
  "--ppo.minibatch",
  "10",
  "--ppo.passes",
  "1",
  "--seed",
  "3",
]


@pytest.fixture
def short_cheetah(monkeypatch):
  """`train.get_task("cheetah")` with episodes truncated after 3 control steps (9 steps with the design stage)."""
  short = dataclasses.replace(get_task("cheetah"), max_control_steps=3)
  monkeypatch.setattr(train, "get_task", lambda name: short)


class _Writer:
  """A SummaryWriter stand-in that records scalars and flushes."""

  def __init__(self):
    self.scalars, self.flushes = {}, 0

  def add_scalar(self, tag, value, step):
    self.scalars[tag] = (value, step)

  def flush(self):
    self.flushes += 1


def _log(values: dict, steps_per_s: float = 60.0, remaining: int = 3725 * 60):
  """`Trainer._log` of `values` at epoch 7, 420 interactions, without a GeCode pool; returns the writer."""
  writer = _Writer()
  fake = types.SimpleNamespace(epoch=7, interactions=420, ppo=object(), run_dir=None, _writer=writer)
  Trainer._log(fake, dict(values), steps_per_s, remaining)
  return writer


WINDOW = {
  "episodes": 4.0,
  "return_sum": 10.0,
  "length_sum": 36.0,
  "limb_sum": 14.0,
  "overflow_episodes": 3.0,
  "non_finite_episodes": 0.0,
  "policy_loss": -0.25,
  "value_loss": 0.5,
  "gecode/hit_rate": 0.75,
}


def test_a_log_window_sums_every_epoch():
  """`add_pending` accumulates each epoch's scalars with their count of finite values (an epoch without an update step
  has NaN losses); `pending_totals` hands the window's (sum, count) to the host (one rank)."""
  pending = {}
  add_pending(pending, {"episodes": torch.tensor(2.0), "policy_loss": torch.tensor(1.5)})
  add_pending(pending, {"episodes": torch.tensor(1.0), "policy_loss": torch.tensor(float("nan"))})
  add_pending(pending, {"episodes": torch.tensor(0.0), "policy_loss": torch.tensor(0.25)})
  assert pending_totals(pending) == {"episodes": (3.0, 3), "policy_loss": (1.75, 2)}


def test_a_window_without_an_update_says_so(capsys):
  """NaN losses (no minibatch step in the window): the line says there was no update instead of printing losses, and
  TensorBoard gets no loss/ scalars."""
  writer = _log({**WINDOW, "policy_loss": float("nan"), "value_loss": float("nan")})
  line = capsys.readouterr().out.strip()
  assert "| no update: fewer trainable states than --ppo.minibatch" in line and "| policy" not in line
  assert not {"loss/policy_loss", "loss/value_loss"} & set(writer.scalars)


def test_log_line_and_scalars_are_the_windows_means(capsys):
  """A window of 4 episodes (sums 10, 36, 14; 3 overflowed, none non-finite): the line and TensorBoard show means
  2.5, 9, 3.5 and the counts, losses under loss/, pool statistics under gecode/, at the run's interaction count, and
  the writer is flushed once; the eta of 3725 min at 60 steps/s is 1:02:05."""
  writer = _log(WINDOW)
  line = capsys.readouterr().out.strip()
  assert "| return      2.50 | length    9.0 | limbs  3.50 |" in line
  assert "| policy -0.2500 | value 0.5000" in line and "| eta 1:02:05 |" in line
  assert "| 3 episodes overflowed the physics capacity" in line and "non-finite" not in line
  assert writer.scalars == {
    "episode/return": (2.5, 420),
    "episode/length": (9.0, 420),
    "design/limbs": (3.5, 420),
    "episode/physics_overflows": (3, 420),
    "episode/non_finite": (0, 420),
    "perf/steps_per_s": (60.0, 420),
    "loss/policy_loss": (-0.25, 420),
    "loss/value_loss": (0.5, 420),
    "gecode/hit_rate": (0.75, 420),
  }
  assert writer.flushes == 1


def test_a_window_without_episodes_logs_no_episode_means(capsys):
  """No episode ended in the window: the means are NaN on the line and absent from TensorBoard (not 0); 2
  non-finite episodes are reported without an overflow note."""
  writer = _log({**WINDOW, "episodes": 0.0, "return_sum": 0.0, "overflow_episodes": 0.0, "non_finite_episodes": 2.0})
  line = capsys.readouterr().out.strip()
  assert "| return       nan | length    nan | limbs   nan |" in line
  assert "| 2 episodes ended on a non-finite state" in line and "overflowed" not in line
  assert not {"episode/return", "episode/length", "design/limbs"} & set(writer.scalars)
  assert writer.scalars["episode/non_finite"] == (2, 420) and writer.scalars["episode/physics_overflows"] == (0, 420)


def test_a_gecode_log_line_appends_the_pool_to_genes_jsonl(tmp_path, capsys):
  """A GeCode log line appends the pool (2 anchors of width 3, their probabilities and survivors) and the AdaConcat
  diagnostics (None where no robot had two limbs) to genes.jsonl, and prints the hit rate and live anchors."""
  ppo = GeCodePPO.__new__(GeCodePPO)  # only the pool and the diagnostics are read
  ppo.pool = types.SimpleNamespace(
    genes=torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]),
    probs=torch.tensor([0.0, 1.0]),
    alive=torch.tensor([False, True]),
  )
  ppo.adaconcat_diagnostics = lambda: {"d_limb": torch.tensor(0.5), "d_mod": torch.tensor(float("nan"))}
  fake = types.SimpleNamespace(epoch=7, interactions=420, ppo=ppo, run_dir=tmp_path, _writer=_Writer())
  Trainer._log(fake, {**WINDOW, "gecode/alive": 1.0}, 60.0, 0)
  assert "| hits 0.75 | genes 1 |" in capsys.readouterr().out
  record = json.loads((tmp_path / "genes.jsonl").read_text())
  assert record == {
    "epoch": 7,
    "interactions": 420,
    "genes": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
    "p": [0.0, 1.0],
    "alive": [False, True],
    "adaconcat": {"d_limb": 0.5, "d_mod": None},
  }


def test_a_run_closes_its_event_file(tmp_path, monkeypatch):
  """`Trainer.train` closes its TensorBoard writer once, at the end (a CLI run exits right after, so whatever the
  writer still holds would be lost), after the log line of its one epoch."""
  writers = []

  class Recording(torch.utils.tensorboard.SummaryWriter):
    def __init__(self, *args, **kwargs):
      super().__init__(*args, **kwargs)
      self.closes = 0
      writers.append(self)

    def close(self):
      self.closes += 1
      super().close()

  monkeypatch.setattr(torch.utils.tensorboard, "SummaryWriter", Recording)
  ppo = PPOConfig(batch=4, minibatch=2, passes=1)
  cfg = TrainConfig(
    task="cheetah",
    algo="bodygen",
    device="cpu",
    num_worlds=2,
    interactions=4,
    eval_every=0,
    run_dir=str(tmp_path),
    ppo=ppo,
  )
  Trainer(cfg).train()
  assert [w.closes for w in writers] == [1]
  events = EventAccumulator(str(tmp_path))
  events.Reload()
  assert [s.step for s in events.Scalars("perf/steps_per_s")] == [4]


def test_clock_rounds_to_seconds_and_carries_minutes_into_hours():
  assert [_clock(s) for s in (0.4, 59.6, 3599.6, 3725.0, 36000.0)] == [
    "0:00:00",
    "0:01:00",
    "1:00:00",
    "1:02:05",
    "10:00:00",
  ]


def test_resume_and_eval_take_only_the_flags_given():
  """--device goes with --resume and --eval; a dotted flag (--gecode.encoder) replaces only its own field."""
  _check_flags({"resume": "run", "eval": None, "algo": "bodygen"}, {"resume", "device", "interactions"})
  _check_flags({"resume": None, "eval": "run/checkpoint.pt", "algo": "bodygen"}, {"eval", "device", "eval_episodes"})
  saved = TrainConfig(log_every=5, gecode=GeCodeConfig(num_genes=7, encoder="old.pt"))
  source = TrainConfig(log_every=2, gecode=GeCodeConfig(encoder="new.pt"))
  merged = _with_fields(saved, source, {"gecode.encoder"})
  assert merged.gecode.encoder == "new.pt" and merged.gecode.num_genes == 7 and merged.log_every == 5


def test_gecode_runs_default_to_the_tasks_encoder(tmp_path, monkeypatch, cheetah_env):
  """Without --gecode.encoder a GeCode run resolves runs/rae/<task>/encoder.pt and keeps that path in its config."""
  monkeypatch.chdir(tmp_path)
  default = tmp_path / "runs" / "rae" / "cheetah"
  default.mkdir(parents=True)
  save_encoder(default / "encoder.pt", RAE(cheetah_env(2).num_limbs, RAEConfig()), RAEConfig(), "cheetah")
  assert (
    resolve(TrainConfig(task="cheetah", algo="gecode", device="cpu")).gecode.encoder == "runs/rae/cheetah/encoder.pt"
  )


def test_a_checkpoint_restores_every_normaliser(tmp_path):
  """`load_state_dict` restores the observation normaliser and both return scales (a short resume test has no
  finished episode, so its design scale would never move)."""
  cfg = TrainConfig(task="cheetah", algo="bodygen", device="cpu", num_worlds=2, run_dir=str(tmp_path))
  trained = Trainer(cfg)
  names = ("obs_norm", "design_scale", "control_scale")
  for shift, name in enumerate(names):
    module = getattr(trained.ppo, name)
    module.load_state_dict({k: v + 1.5 + shift for k, v in module.state_dict().items()})
  resumed = Trainer(cfg)
  resumed.load_state_dict(trained.state_dict())
  for name in names:
    for k, v in getattr(trained.ppo, name).state_dict().items():
      assert torch.equal(getattr(resumed.ppo, name).state_dict()[k], v), (name, k)


def test_checkpoints_are_written_atomically(tmp_path, short_cheetah, monkeypatch):
  """`Trainer.save` creates its run directory and flushes the new checkpoint to disk before it renames it over the old
  one; a write that fails midway leaves the previous checkpoint whole."""
  trainer = Trainer(
    TrainConfig(task="cheetah", algo="bodygen", device="cpu", num_worlds=2, run_dir=str(tmp_path / "r"))
  )
  trainer.epoch = 5
  synced = []
  monkeypatch.setattr(torch_io.os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")))
  path = trainer.save()
  assert path == tmp_path / "r" / CHECKPOINT and torch.load(path, weights_only=False)["epoch"] == 5
  assert synced == [str(path) + ".tmp"]  # on disk before the rename

  def broken_save(state, f):
    f.write(b"partial")
    raise OSError("disk full")

  monkeypatch.setattr(torch, "save", broken_save)
  trainer.epoch = 6
  with pytest.raises(OSError, match="disk full"):
    trainer.save()
  assert torch.load(path, weights_only=False)["epoch"] == 5


def test_resume_keeps_the_saved_flags_and_eval_exports_the_trained_policy(tmp_path, capsys, short_cheetah):
  """A 1-epoch run (--log-every 2, --eval-every 2, --eval-episodes 1) resumed with only --interactions keeps those
  flags: its first epoch is reported as epoch 2 and evaluated, eval/return logged at 40 interactions with the printed
  value. --eval of 2 episodes then exports both designs, best first, from the checkpoint's networks (not freshly
  initialised ones)."""
  run = tmp_path / "run"
  flags = ["--log-every", "2", "--eval-every", "2", "--eval-episodes", "1"]
  main(TINY + flags + ["--interactions", "20", "--run-dir", str(run)])
  main(["--resume", str(run), "--interactions", "40"])
  out = capsys.readouterr().out
  saved = torch.load(run / CHECKPOINT, weights_only=False)
  assert saved["epoch"] == 2 and saved["interactions"] == 40
  assert [saved["config"][k] for k in ("log_every", "eval_every", "eval_episodes")] == [2, 2, 1]
  assert "[gecode_warp] epoch 2: rollout collected in " in out
  shown = [float(v) for v in re.findall(r"eval +2 \| deterministic return +([-0-9.]+)", out)]
  events = EventAccumulator(str(run))
  events.Reload()
  assert len(shown) == 1 and [(s.step, s.value) for s in events.Scalars("eval/return")] == [
    (40, pytest.approx(shown[0], abs=0.0051))
  ]

  main(["--eval", str(run / CHECKPOINT), "--eval-episodes", "2"])
  shown = [float(v) for v in re.findall(r"design \d: return ([-0-9.]+)", capsys.readouterr().out)]
  cfg = TrainConfig(task="cheetah", algo="bodygen", device="cpu", num_worlds=2, seed=3, run_dir=str(tmp_path / "e"))
  fresh = Trainer(cfg).evaluate(2)
  trained = Trainer(cfg)
  trained.load_weights(saved)
  expected = trained.evaluate(2)
  assert fresh["returns"] != expected["returns"]  # the check below can tell the two apart
  assert len(shown) == 2 and shown == pytest.approx([r for r, _ in expected["best"]], abs=0.0051)
  assert shown[0] > shown[1]
  for rank, (_, xml) in enumerate(expected["best"]):
    assert (run / "eval" / f"best_{rank}.xml").read_text() == xml


class _LateSecondWorld(CoDesignEnv):
  """An env whose `step` keeps its first observation; both worlds commit at step 1, world 0 with its attribute
  latents moved by 0.05; world 0's episode ends at step 2 (return 1), world 1's at step 60 (return 3)."""

  def reset(self):
    self.t, self.first = 0, super().reset()
    return self.first

  def step(self, actions):
    t, self.t = self.t, self.t + 1
    if t == 1:
      lat = self.design.latent
      lat[0] = torch.where(self.space.latent_pad, 0.0, (lat[0] + 0.05).clamp(-1.0, 1.0))
    info = {
      "design_committed": torch.tensor([t == 1, t == 1]),
      "episode_done": torch.tensor([t == 2, t == 60]),
      "episode_return": torch.tensor([1.0 if t == 2 else 0.0, 3.0 if t == 60 else 0.0]),
    }
    return self.first, None, None, None, info


def test_evaluation_waits_for_every_world_and_exports_the_committed_designs(tmp_path, monkeypatch):
  """Trainer.evaluate stops early only once every world has finished an episode: world 1 finishing at step 60 (after
  the step-50 check) still counts. World 0's exported design is the one it committed, latents included."""
  long = dataclasses.replace(get_task("cheetah"), max_control_steps=70)
  monkeypatch.setattr(train, "get_task", lambda name: long)
  trainer = Trainer(TrainConfig(task="cheetah", algo="bodygen", device="cpu", num_worlds=2, run_dir=str(tmp_path)))
  made = []
  monkeypatch.setattr(train, "CoDesignEnv", lambda *a, **k: made.append(_LateSecondWorld(*a, **k)) or made[-1])
  result = trainer.evaluate(2, top=2)
  assert result["returns"] == [1.0, 3.0] and result["mean_return"] == 2.0
  env = made[0]
  committed, initial = export_mjcf(env.space, env.design, 0), export_mjcf(env.space, env.space.initial(1), 0)
  assert committed != initial and [r for r, _ in result["best"]] == [3.0, 1.0] and result["best"][1][1] == committed


def test_export_checks_the_world_and_names_the_model():
  space = DesignSpace("cheetah")
  state = space.initial(2)
  for world in (-1, 2):
    with pytest.raises(ValueError, match=r"world must be in \[0, 2\)"):
      export_mjcf(space, state, world)
  assert export_mjcf(space, state, 1, model_name="best_1").startswith('<mujoco model="best_1"')


# ------------------------------------------------------------------------------------------------ networks
def _batch(seed=0, b=6, n=5):
  g = torch.Generator().manual_seed(seed)
  valid = torch.arange(n) < torch.tensor([n, 2, 3, 1, 4, 5][:b])[:, None]
  obs = torch.randn(b, n, CRAWLER.obs_dim, generator=g, dtype=torch.float64)
  index = torch.where(valid, torch.randint(1, 256, (b, n), generator=g), 0)
  index[:, 0] = 0
  return obs, index, valid, torch.arange(b) % 3, torch.randn(b, 32, generator=g, dtype=torch.float64)


def _touched(net, output):
  net.zero_grad(set_to_none=True)
  output.sum().backward()
  return {id(p) for p in net.parameters() if p.grad is not None and p.grad.abs().sum() > 0}


def test_stage_parameters_are_exactly_what_each_stage_reads():
  """With every stack gene-conditioned, stage s's log-probability and entropy (policy) and value (critic) have
  non-zero gradients on exactly `stage_parameters(s)`, log-stds included; the stages split all parameters."""
  torch.manual_seed(0)
  policy = BodyGenPolicy(CRAWLER, GeneConditioning()).double()
  critic = BodyGenCritic(CRAWLER, GeneConditioning()).double()
  obs, index, valid, _, gene = _batch()
  g = torch.Generator().manual_seed(1)
  actions = (
    torch.randint(0, 3, valid.shape, generator=g),
    torch.randn(*valid.shape, 5, generator=g, dtype=torch.float64),
    torch.randn(valid.shape, generator=g, dtype=torch.float64),
  )
  for net in (policy, critic):
    owned = [{id(p) for p in net.stage_parameters(s)} for s in range(3)]
    assert sum(len(o) for o in owned) == len({id(p) for p in net.parameters()}) == len(set().union(*owned))
    for s in range(3):
      if net is policy:
        out = sum(policy.stage_log_prob(s, obs, index, valid, actions[s], gene))
      else:
        out = critic.stage_value(s, obs, index, valid, gene)
      assert _touched(net, out) == owned[s], (type(net).__name__, s)


def test_per_stage_sampling_reads_each_states_own_gene():
  """`sample`, `log_prob` and `entropy` (states grouped by stage) agree with `sample_all_stages` (every state at
  once) on a gene-conditioned policy."""
  torch.manual_seed(0)
  policy = BodyGenPolicy(CRAWLER, GeneConditioning()).double()
  obs, index, valid, stage, gene = _batch()
  grouped, grouped_lp = policy.sample(obs, index, valid, stage, deterministic=True, gene=gene)
  batched, batched_lp = policy.sample_all_stages(obs, index, valid, stage, deterministic=True, gene=gene)
  torch.testing.assert_close(grouped.control, batched.control)
  torch.testing.assert_close(grouped.attributes, batched.attributes)
  torch.testing.assert_close(grouped_lp, batched_lp)
  torch.testing.assert_close(policy.log_prob(obs, index, valid, stage, batched, gene), batched_lp)
  parts = (grouped.topology, grouped.attributes, grouped.control)
  entropy = torch.stack([policy.stage_log_prob(s, obs, index, valid, parts[s], gene)[1] for s in range(3)], -1)
  torch.testing.assert_close(policy.entropy(obs, index, valid, stage, gene), entropy[torch.arange(6), stage])


def test_head_initialisation_follows_the_spec():
  """Spec 12.2: the topology head keeps PyTorch's default init (U(+-1/8) weights and bias for 64 inputs), the
  critic's output layers are 0.1-scaled (|w| <= 0.1/16) with bias 0; the path-index table is 256 x 64."""
  torch.manual_seed(0)
  policy, critic = BodyGenPolicy(CRAWLER), BodyGenCritic(CRAWLER)
  head = policy.topology_head
  assert 0.1 / 8 < head.weight.abs().max() <= 1 / 8 and 0.1 / 8 < head.bias.abs().max() <= 1 / 8
  for s in range(3):
    out = critic.heads[s][4]
    assert out.weight.abs().max() <= 0.1 / 16 and out.weight.abs().max() > 0.05 / 16 and torch.all(out.bias == 0)
  assert policy.control.index_embedding.weight.shape == (256, 64)


def test_transformer_rejects_depth_0_and_a_robot_without_limbs_has_finite_gradients():
  with pytest.raises(ValueError, match="depth must be >= 1"):
    LimbTransformer(4, depth=0)
  torch.manual_seed(0)
  net = LimbTransformer(4).double()
  x = torch.randn(2, 3, 4, dtype=torch.float64, requires_grad=True)
  valid = torch.tensor([[True, True, False], [False, False, False]])
  out = net(x, torch.zeros(2, 3, dtype=torch.int64), valid)
  out.square().sum().backward()
  assert torch.all(out[1] == 0) and torch.isfinite(x.grad).all() and torch.all(x.grad[1] == 0)
  assert all(torch.isfinite(p.grad).all() for p in net.parameters())


def test_row_packing_drops_surplus_rows():
  """`RowPacking`: valid rows beyond `capacity` are dropped (unpacked as 0), however many there are."""
  valid = torch.tensor([[True, True, True, True]])
  packing = RowPacking(valid, 1)
  x = torch.arange(1.0, 5.0).view(1, 4, 1)
  assert packing.unpack(packing.pack(x)).flatten().tolist() == [1.0, 0.0, 0.0, 0.0]
