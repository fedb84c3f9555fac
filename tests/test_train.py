"""A short CPU training run, its artefacts, exact resume and deterministic evaluation."""

import copy
import dataclasses
import json
import re
import shutil
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from test_codesign_table import run_table, table_cells

from gecode_warp import train
from gecode_warp import train as train_module
from gecode_warp.config import GeCodeConfig, PPOConfig, TrainConfig
from gecode_warp.devices import simulation_device
from gecode_warp.env import CoDesignEnv
from gecode_warp.export import export_mjcf
from gecode_warp.morphogene.genes import MorphogeneConfig
from gecode_warp.morphogene.rae import RAE, RAEConfig, save_encoder
from gecode_warp.ppo.bodygen import BodyGenPPO
from gecode_warp.tasks import get_task
from gecode_warp.train import CHECKPOINT, Trainer, main, make_learner, resolve

ROOT = Path(__file__).resolve().parents[1]
ARGS = [
  "--algo",
  "bodygen",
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
  "3",
]


def params(path):
  state = torch.load(path, map_location="cpu", weights_only=False)
  return state, torch.cat(
    [p.flatten() for p in state["policy"].values()] + [p.flatten() for p in state["critic"].values()]
  )


@pytest.fixture
def short_cheetah(monkeypatch):
  """`train.get_task("cheetah")` with episodes truncated after 3 control steps (9 steps with the design stage)."""
  short = dataclasses.replace(train.get_task("cheetah"), max_control_steps=3)
  monkeypatch.setattr(train, "get_task", lambda name: short)


def small_trainer(run_dir, num_worlds: int) -> Trainer:
  """A BodyGen trainer on the CPU with a 40-transition batch (seed 3)."""
  cfg = TrainConfig(
    algo="bodygen",
    task="cheetah",
    num_worlds=num_worlds,
    ppo=PPOConfig(batch=40, minibatch=32, passes=1),
    seed=3,
    device="cpu",
    run_dir=str(run_dir),
  )
  return Trainer(cfg)


def test_training_run_writes_artefacts_and_resumes_exactly(tmp_path, capsys):
  straight, split = tmp_path / "straight", tmp_path / "split"
  main(ARGS + ["--interactions", "240", "--run-dir", str(straight)])
  out = capsys.readouterr().out
  assert "epoch     4" in out and "steps/s" in out and "return" in out
  assert json.loads((straight / "config.json").read_text())["task"] == "cheetah"
  assert any(p.name.startswith("events.out.tfevents") for p in straight.iterdir())
  table = run_table(straight, "--at", "0.5")
  assert table.returncode == 0, table.stderr
  cells = table_cells(table.stdout)[2]
  assert cells[:4] + cells[6:8] == ["straight", "bodygen", "cheetah", "6", "4", "240"]  # read from the run's events
  state, final = params(straight / CHECKPOINT)
  assert state["epoch"] == 4 and state["interactions"] == 240
  # the same run stopped after 2 epochs, moved, and resumed with a later end gives the same networks
  main(ARGS + ["--interactions", "120", "--run-dir", str(split)])
  moved = tmp_path / "moved"
  shutil.copytree(split, moved)
  main(["--resume", str(moved), "--interactions", "240"])
  state, resumed = params(moved / CHECKPOINT)
  assert state["epoch"] == 4 and state["config"]["run_dir"] == str(moved)
  torch.testing.assert_close(resumed, final, rtol=0, atol=0)
  assert params(split / CHECKPOINT)[0]["epoch"] == 2  # the run it was copied from is untouched
  assert json.loads((moved / "config.json").read_text())["interactions"] == 240


def test_physics_overflows_are_logged(tmp_path, capsys):
  """njmax 2 cannot hold a cheetah's floor contacts: the episodes that overflowed are counted in the log line."""
  main(ARGS + ["--njmax", "2", "--interactions", "600", "--run-dir", str(tmp_path), "--eval-every", "0"])
  out = capsys.readouterr().out
  assert "episodes overflowed the physics capacity" in out
  assert json.loads((tmp_path / "config.json").read_text())["njmax"] == 2


@pytest.mark.parametrize(
  ("argv", "message"),
  [
    (ARGS + ["--device", "foo"], "device must be cpu or cuda[:index] (the devices Warp simulates on), got 'foo'"),
    (ARGS + ["--device", "meta"], "got 'meta'"),
    (  # --interactions: a run the check let through would end after one epoch
      ARGS + ["--gecode.num-genes", "3", "--interactions", "60"],
      "--algo bodygen has no Morphogenes: --gecode.num-genes would be ignored",
    ),
    (["--resume", "nowhere"], "no checkpoint at nowhere/checkpoint.pt"),
    (["--eval", "nowhere.pt", "--resume", "nowhere"], "--resume nowhere and --eval nowhere.pt exclude each other"),
    (  # on the CPU the flag would do nothing
      ARGS + ["--step-graph", "--device", "cpu", "--interactions", "60"],
      "--step-graph replays the env step from a CUDA graph: it needs a CUDA device, not cpu",
    ),
  ],
)
def test_bad_runs_are_usage_errors(capsys, argv, message, tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)  # where a run the checks let through would write
  with pytest.raises(SystemExit) as exit_info:
    main(argv)
  assert exit_info.value.code == 2
  assert message in capsys.readouterr().err


def test_usage_names_the_command(capsys):
  with pytest.raises(SystemExit):
    main(["--help"])
  assert capsys.readouterr().out.startswith("usage: python -m gecode_warp.train [-h]")


def test_eval_under_torchrun_is_a_usage_error(capsys, monkeypatch):
  monkeypatch.setenv("WORLD_SIZE", "2")
  with pytest.raises(SystemExit) as exit_info:
    main(["--eval", "nowhere.pt"])
  assert exit_info.value.code == 2
  assert "--eval runs in one process, not under torchrun (WORLD_SIZE 2)" in capsys.readouterr().err


def test_a_log_window_averages_its_own_epochs(tmp_path, capsys):
  """Over 4 epochs, a --log-every 2 line shows the mean losses of its epochs that ran an update (those of the same
  seeded run logged every epoch); epoch 1 (24 control states, minibatch 32) runs none, says so and is left out of
  its window's means; with --log-every 3 the last line covers epoch 4 alone."""

  def lines(log_every: int) -> list[str]:
    run = tmp_path / str(log_every)
    main(ARGS + ["--interactions", "240", "--log-every", str(log_every), "--eval-every", "0", "--run-dir", str(run)])
    return [line for line in capsys.readouterr().out.splitlines() if line.startswith("epoch")]

  def loss(line: str, name: str) -> float:
    return float(re.search(rf"\| {name} ([+-]?[0-9.]+)", line).group(1))

  every, pairs, threes = lines(1), lines(2), lines(3)
  assert every[0].endswith("| no update: fewer trainable states than --ppo.minibatch")
  assert all("| policy " in line for line in every[1:])
  assert every[-1].split("| policy")[1] == threes[-1].split("| policy")[1]
  assert [line[:11] for line in pairs] == ["epoch     2", "epoch     4"]
  assert pairs[0].split("| policy")[1] == every[1].split("| policy")[1]  # epoch 2's alone, not halved by epoch 1
  for name in ("policy", "value"):
    mean = (loss(every[2], name) + loss(every[3], name)) / 2
    assert loss(pairs[1], name) == pytest.approx(mean, abs=1.01e-4), name  # each printed to 4 decimals
  assert loss(every[1], "value") > 2e-4  # the epoch-2 value loss is not lost in the rounding


def test_the_first_rollout_is_reported_before_its_update(tmp_path, capsys):
  """A first epoch can take minutes on CPU, so its end of rollout is reported once, before the first log line."""
  main(ARGS + ["--interactions", "240", "--log-every", "2", "--eval-every", "0", "--run-dir", str(tmp_path)])
  out = capsys.readouterr().out.splitlines()
  progress = [i for i, line in enumerate(out) if " rollout collected in " in line]
  assert len(progress) == 1
  assert re.fullmatch(
    r"\[gecode_warp\] epoch 1: rollout collected in [0-9.]+ s, updating \(2 passes over 60 transitions\)",
    out[progress[0]],
  )
  assert progress[0] < min(i for i, line in enumerate(out) if line.startswith("epoch"))


def test_tensorboard_scalars_are_the_log_lines_values(tmp_path, capsys, short_cheetah):
  """Episodes truncated after 3 control steps finish within each epoch: the last log line's mean return and limb
  count are the TensorBoard episode/return and design/limbs of its step."""
  main(ARGS + ["--interactions", "120", "--eval-every", "0", "--run-dir", str(tmp_path)])
  line = [line for line in capsys.readouterr().out.splitlines() if line.startswith("epoch")][-1]
  events = EventAccumulator(str(tmp_path))
  events.Reload()
  for tag, field in (("episode/return", "return"), ("design/limbs", "limbs")):
    scalar = events.Scalars(tag)[-1]
    assert scalar.step == 120
    shown = float(re.search(rf"\| {field} +([-0-9.]+) ", line).group(1))
    assert scalar.value == pytest.approx(shown, abs=0.0051), tag  # printed to 2 decimals


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")
@pytest.mark.parametrize("name", ["cpu", "cpu:0", torch.device("cpu", 0)])
def test_the_cpu_is_one_device(name):
  """devices.simulation_device: "cpu:0" is the same device as "cpu", and tensors made on it say "cpu"."""
  device = simulation_device(name)
  assert device == torch.device("cpu") and str(device) == "cpu"


def test_cuda_without_a_gpu_is_a_usage_error(capsys):
  with pytest.raises(SystemExit):
    main(ARGS + ["--device", "cuda"])
  assert "device 'cuda': torch.cuda.is_available() is False" in capsys.readouterr().err


def test_resume_and_eval_refuse_flags_they_would_ignore(tmp_path, capsys):
  run = tmp_path / "run"
  main(ARGS + ["--interactions", "60", "--run-dir", str(run), "--eval-every", "0"])
  capsys.readouterr()
  free = (
    "--checkpoint-every, --device, --eval-episodes, --eval-every, --gecode.encoder, --interactions, --log-every,"
    " --step-graph"
  )
  for argv, message in [
    (
      ["--resume", str(run), "--task", "walker-hard", "--ppo.clip", "0.1"],
      f"only {free} may be given, not --ppo.clip, --task",
    ),
    (
      ["--eval", str(run / CHECKPOINT), "--seed", "4"],
      "only --device, --eval-episodes, --gecode.encoder, --step-graph may be given, not --seed",
    ),
    # reported as a flag --resume does not take, not as the default minibatch (2048) the batch would then break
    (["--resume", str(run), "--ppo.batch", "500"], f"only {free} may be given, not --ppo.batch"),
  ]:
    with pytest.raises(SystemExit) as exit_info:
      main(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize(
  ("task", "device", "flag", "expected"),
  [
    ("crawler", "cuda", None, True),
    ("terraincrosser", "cuda", None, True),  # its reset lift bisects in a fixed number of passes
    ("crawler", "cuda", False, False),
    ("crawler", "cpu", None, False),
  ],
)
def test_the_step_graph_is_on_with_cuda_where_the_task_allows_it(monkeypatch, task, device, flag, expected):
  monkeypatch.setattr(train_module, "simulation_device", lambda name: torch.device(name))  # no GPU needed to resolve
  cfg = resolve(TrainConfig(task=task, algo="bodygen", device=device, step_graph=flag))
  assert cfg.step_graph is expected


def test_resume_and_eval_take_the_step_graph_from_their_command_line(tmp_path, capsys):
  """A GPU run saves step_graph True; resumed or evaluated on the CPU, the step graph is resolved again (off), and
  --step-graph asked for there is the CPU's usage error."""
  run = tmp_path / "run"
  main(ARGS + ["--interactions", "60", "--run-dir", str(run), "--eval-every", "0"])
  state = torch.load(run / CHECKPOINT, weights_only=False)
  state["config"]["step_graph"] = True
  torch.save(state, run / CHECKPOINT)
  for cfg, given in [
    (TrainConfig(resume=str(run), interactions=120), {"resume", "interactions"}),
    (TrainConfig(eval=str(run / CHECKPOINT), device="cpu"), {"eval", "device"}),
  ]:
    assert train._finish(cfg, given)[0].step_graph is False
    with pytest.raises(ValueError, match="--step-graph replays the env step from a CUDA graph"):
      train._finish(dataclasses.replace(cfg, step_graph=True), given | {"step_graph"})


def test_finished_runs_and_foreign_files_are_usage_errors(tmp_path, capsys):
  """A run directory is not overwritten, a finished run is not resumed without more interactions, and files that are
  not checkpoints or encoders are named."""
  run = tmp_path / "run"
  main(ARGS + ["--interactions", "60", "--run-dir", str(run), "--eval-every", "0"])
  before = (run / CHECKPOINT).read_bytes()
  other, tensor = tmp_path / "other.pt", tmp_path / "tensor.pt"
  torch.save({"weights": torch.zeros(2)}, other)
  torch.save(torch.zeros(2), tensor)  # not a dict: it lacks every key
  crawler_encoder = tmp_path / "crawler_encoder.pt"
  stopped = tmp_path / "stopped"  # a run stopped before its first checkpoint
  stopped.mkdir()
  (stopped / "config.json").write_text("{}")
  two_ranks = tmp_path / "two_ranks"  # a checkpoint of two ranks
  two_ranks.mkdir()
  state = torch.load(run / CHECKPOINT, weights_only=False)
  torch.save({**state, "ranks": state["ranks"] * 2}, two_ranks / CHECKPOINT)
  torch.save({"task": "crawler", "num_slots": 29, "config": {}, "encoder": {}}, crawler_encoder)
  # --interactions: a run the checks let through would end after one epoch
  new_run = ["--task", "cheetah", "--interactions", "60", "--run-dir", str(tmp_path / "new"), "--gecode.encoder"]
  for argv, message in [
    (
      ARGS + ["--interactions", "60", "--run-dir", str(run)],
      f"{run} already holds a run ({run / CHECKPOINT}): continue it with --resume",
    ),
    (["--resume", str(run)], f"the run in {run} has done 60 of its 60 interactions: pass --interactions above 60"),
    (["--eval", str(run / "config.json")], f"{run / 'config.json'} is not a readable checkpoint"),
    (["--eval", str(other)], f"{other} is not a gecode_warp training checkpoint: it lacks config, epoch, interactions"),
    (
      ["--eval", str(tensor)],
      f"{tensor} is not a gecode_warp training checkpoint: it lacks config, epoch, interactions",
    ),
    (  # each flag names the path it takes
      ["--eval", str(run)],
      f"--eval takes a checkpoint file, and {run} is a directory: evaluate its run with --eval {run / CHECKPOINT}",
    ),
    (
      ["--resume", str(run / CHECKPOINT)],
      f"--resume takes a run directory, and {run / CHECKPOINT} is a file: resume its run with --resume {run}",
    ),
    (  # a BodyGen run's checkpoint, whatever --algo defaults to
      ["--resume", str(run), "--interactions", "120", "--gecode.encoder", str(other)],
      f"the run of --resume {run} is BodyGen's, which has no Morphogenes: --gecode.encoder would be ignored",
    ),
    (
      ["--eval", str(run / CHECKPOINT), "--gecode.encoder", str(other)],
      f"the run of --eval {run / CHECKPOINT} is BodyGen's, which has no Morphogenes: --gecode.encoder would be",
    ),
    (ARGS + ["--interactions", "60", "--run-dir", str(other)], f"--run-dir {other} cannot be made a directory (File"),
    (ARGS + ["--interactions", "60", "--run-dir", str(stopped)], f"{stopped} already holds a run that stopped before"),
    (
      ["--resume", str(two_ranks), "--interactions", "120"],
      f"the run in {two_ranks} trained on 2 ranks, and this one has 1: resume it with `torchrun --nproc-per-node 2 -m"
      f" gecode_warp.train --resume {two_ranks}`",
    ),
    (new_run + [str(run / CHECKPOINT)], f"{run / CHECKPOINT} is not an RAE encoder file"),
    (new_run + [str(crawler_encoder)], f"the encoder {crawler_encoder} was trained on 'crawler', this run trains"),
  ]:
    with pytest.raises(SystemExit) as exit_info:
      main(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
  assert (run / CHECKPOINT).read_bytes() == before


def test_logged_rate_leaves_out_evaluations_and_checkpoints(tmp_path, capsys, monkeypatch):
  """On a clock that advances 1 s per rollout and 1000 s per evaluation or checkpoint, every epoch logs its 60
  transitions per second."""
  clock = [0.0]
  monkeypatch.setattr(train.time, "perf_counter", lambda: clock[0])

  def advancing(method, seconds):
    def run(*args, **kwargs):
      clock[0] += seconds
      return method(*args, **kwargs)

    return run

  monkeypatch.setattr(BodyGenPPO, "collect", advancing(BodyGenPPO.collect, 1.0))
  monkeypatch.setattr(Trainer, "evaluate", advancing(Trainer.evaluate, 1000.0))
  monkeypatch.setattr(Trainer, "save", advancing(Trainer.save, 1000.0))
  flags = ["--interactions", "180", "--eval-every", "2", "--eval-episodes", "1", "--checkpoint-every", "1"]
  main(ARGS + flags + ["--run-dir", str(tmp_path)])
  out = capsys.readouterr().out
  assert re.findall(r"\|\s+(\d+) steps/s", out) == ["60", "60", "60"]
  assert re.findall(r"\| eta (\S+) \|", out) == ["0:00:02", "0:00:01", "0:00:00"]  # 120, 60, 0 steps to go


def test_deterministic_evaluation_exports_designs(tmp_path, capsys):
  run = tmp_path / "run"
  flags = [
    "--interactions",
    "60",
    "--run-dir",
    str(run),
    "--eval-every",
    "1",
    "--eval-episodes",
    "2",
    "--matmul",
    "high",
  ]
  try:
    main(ARGS + flags)
    assert torch.get_float32_matmul_precision() == "high"
  finally:
    torch.set_float32_matmul_precision("highest")
  assert json.loads((run / "config.json").read_text())["matmul"] == "high"
  assert "deterministic return" in capsys.readouterr().out
  main(["--eval", str(run / CHECKPOINT), "--eval-episodes", "3"])
  out = capsys.readouterr().out
  assert "deterministic evaluation over 3 episodes: mean return" in out
  xml = (run / "eval" / "best_0.xml").read_text()
  assert xml.startswith("<mujoco") and "<motor" in xml
  assert sorted(p.name for p in (run / "eval").iterdir()) == ["best_0.xml", "best_1.xml", "best_2.xml"]
  main(["--eval", str(run / CHECKPOINT), "--eval-episodes", "1"])  # an evaluation's designs only, none of the last's
  assert [p.name for p in (run / "eval").iterdir()] == ["best_0.xml"]


def test_paper_variant_trains_the_papers_task(tmp_path):
  """--paper-variant runs the paper's version of the task (spec section 11), in training and in evaluation."""
  base = {"algo": "bodygen", "num_worlds": 2, "run_dir": str(tmp_path)}
  code = Trainer(TrainConfig(task="stepper", **base))
  paper = Trainer(TrainConfig(task="stepper", paper_variant=True, **base))
  assert code.env.spec.timestep * code.env.spec.frame_skip == pytest.approx(0.008)
  assert paper.env.spec.timestep * paper.env.spec.frame_skip == pytest.approx(0.04)
  assert paper.env.spec.height_reference == "ground"
  assert paper.spec is paper.env.spec


def test_checkpoint_restores_the_design_buffer_slots(tmp_path, short_cheetah):
  """After a rollout in which every world finished an episode (truncated after 3 control steps) and started the next,
  the waiting design transitions (slots, filled, ready, targets) survive a `state_dict` / `load_state_dict` round
  trip into a fresh trainer: each world's next episode keeps writing its own slot."""
  trainer = small_trainer(tmp_path, 4)
  trainer.env.reset()
  trainer.ppo.collect()  # 10 steps: a 9-step episode per world, then the next one's first design step
  before = trainer.ppo.design
  assert (before.slot > 0).all() and before.ready.any() and before.filled.any()
  resumed = small_trainer(tmp_path, 4)
  resumed.load_state_dict(trainer.state_dict())
  for k in ("slot", "filled", "ready", "target"):
    assert torch.equal(getattr(resumed.ppo.design, k), getattr(before, k)), k
  for k, v in before.data.items():
    assert torch.equal(resumed.ppo.design.data[k], v), k


def test_evaluation_is_deterministic_and_exports_the_best_designs(tmp_path, short_cheetah):
  """Two evaluations of the same networks give the same returns (the policy's mean actions), and `best` holds the
  `top` highest returns, highest first."""
  trainer = small_trainer(tmp_path, 2)
  first, second = trainer.evaluate(4, top=2), trainer.evaluate(4, top=2)
  assert first["returns"] == second["returns"]
  assert len(set(first["returns"])) == 4  # distinct returns: the order below is a real check
  assert [r for r, _ in first["best"]] == sorted(first["returns"], reverse=True)[:2]
  assert all(xml.startswith("<mujoco") for _, xml in first["best"])


def test_make_learner_passes_every_morphogene_setting(tmp_path, cheetah_env):
  """GeCodeConfig (the CLI's --gecode.* flags, spec 13.6) reaches the learner's MorphogeneConfig field by field:
  H_min 3 and N_top 2 stay apart (defaults 5 and 5 would hide a swap), temperature 2.5 is kept."""
  env = cheetah_env(2)
  path = save_encoder(tmp_path / "encoder.pt", RAE(env.num_limbs, RAEConfig()), RAEConfig(), "cheetah")
  genes = GeCodeConfig(
    encoder=str(path),
    num_genes=4,
    tau_sim=0.3,
    lambda_hit=7.0,
    eta=0.2,
    min_hits=3,
    top_n=2,
    temperature=2.5,
    window_steps=11,
  )
  cfg = resolve(
    TrainConfig(
      task="cheetah",
      algo="gecode",
      device="cpu",
      num_worlds=2,
      gecode=genes,
      ppo=PPOConfig(batch=4, minibatch=2, passes=1),
    )
  )
  ppo = make_learner(env, cfg)
  expected = MorphogeneConfig(
    num_genes=4, tau_sim=0.3, lambda_hit=7.0, eta=0.2, min_hits=3, top_n=2, temperature=2.5, window_steps=11
  )
  assert ppo.gene_cfg == expected


def test_training_runs_at_least_the_requested_interactions(tmp_path, capsys):
  """TrainConfig.interactions: total transitions to train for. An epoch is horizon x worlds = 2 x 2 = 4 transitions;
  5 interactions need ceil(5 / 4) = 2 epochs (8 transitions), not 1 (4 < 5)."""
  cfg = TrainConfig(
    task="cheetah",
    algo="bodygen",
    device="cpu",
    num_worlds=2,
    interactions=5,
    run_dir=str(tmp_path / "run"),
    eval_every=0,
    checkpoint_every=100,
    ppo=PPOConfig(batch=4, minibatch=2, passes=1, cuda_graphs=False),
  )
  trainer = Trainer(cfg)
  trainer.train()
  assert trainer.epoch == 2 and trainer.interactions == 8


def test_cpu_runs_default_to_16_worlds():
  """TrainConfig.num_worlds: default 4096 on CUDA, 16 on CPU."""
  assert resolve(TrainConfig(algo="bodygen", device="cpu")).num_worlds == 16


class _ScriptedEpisodes(CoDesignEnv):
  """A real env whose `step` reports scripted commits and episode ends (2 worlds, steps 0..8): world 0 commits at
  steps 1 and 5 (after the attribute step: another design) and ends episodes at steps 2 (return 1) and 6 (return 2);
  world 1 commits at 5 and ends at 7 (return 3). `snapshots` keeps the design at each of world 0's commits."""

  def __init__(self, *args, **kwargs):
    super().__init__(*args, **kwargs)
    self.t, self.snapshots = 0, {}

  def step(self, actions):
    obs, reward, terminated, truncated, info = super().step(actions)
    t, self.t = self.t, self.t + 1
    if t in (1, 5):
      self.snapshots[t] = copy.deepcopy(self.design)
    info = dict(info)
    info["design_committed"] = torch.tensor([t in (1, 5), t == 5])
    info["episode_done"] = torch.tensor([t in (2, 6), t == 7])
    info["episode_return"] = torch.tensor([{2: 1.0, 6: 2.0}.get(t, 0.0), 3.0 if t == 7 else 0.0])
    return obs, reward, terminated, truncated, info


def test_evaluation_keeps_each_worlds_first_episode(tmp_path, monkeypatch):
  """Trainer.evaluate: deterministic episodes, one per world -- each world's first episode's return and the design
  it committed, even when a world finishes a second episode before the others finish their first. World 0 returns
  1 (not its second episode's 2) and exports the design of its first commit (step 1, not step 5)."""
  short = dataclasses.replace(get_task("cheetah"), max_control_steps=3)  # an evaluation of at most 6 + 3 steps
  monkeypatch.setattr(train_module, "get_task", lambda name: short)
  trainer = Trainer(TrainConfig(task="cheetah", algo="bodygen", device="cpu", num_worlds=2, run_dir=str(tmp_path)))
  made = []
  monkeypatch.setattr(train_module, "CoDesignEnv", lambda *a, **k: made.append(_ScriptedEpisodes(*a, **k)) or made[-1])
  result = trainer.evaluate(2, top=2)
  assert result["returns"] == [1.0, 3.0]
  env = made[0]
  first, second = (export_mjcf(env.space, env.snapshots[t], 0) for t in (1, 5))
  assert first != second
  assert [r for r, _ in result["best"]] == [3.0, 1.0] and result["best"][1][1] == first
