"""Data-parallel training on CPU with gloo and two processes: identical networks, normalisers and
anchors on every rank, a checkpoint that resumes, and the collective helpers' arithmetic."""

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gecode_warp import distributed

ARGS = [
  "--task",
  "cheetah",
  "--num-worlds",
  "4",
  "--ppo.batch",
  "40",
  "--ppo.minibatch",
  "16",
  "--ppo.passes",
  "2",
  "--seed",
  "5",
  "--log-every",
  "1",
]


def _join(rank: int, port: int) -> None:
  """The torchrun environment of `rank` of 2 on this host."""
  os.environ.update(
    MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank)
  )


def _worker(rank: int, port: int, argv: list[str], out: str) -> None:
  _join(rank, port)
  import dataclasses

  import warp as wp

  from gecode_warp.cli import parse_config
  from gecode_warp.config import TrainConfig
  from gecode_warp.train import CHECKPOINT, Trainer, _saved_config

  wp.config.log_level = wp.LOG_WARNING
  cfg = parse_config(TrainConfig, argv)
  cfg = dataclasses.replace(cfg, device=distributed.setup(cfg.device))
  if cfg.resume:
    state = torch.load(os.path.join(cfg.resume, CHECKPOINT), weights_only=False)
    trainer = Trainer(_saved_config(state, resume=cfg.resume))
    trainer.load_state_dict(state)
  else:
    trainer = Trainer(cfg)
  trainer.train()
  p = trainer.ppo
  torch.save(
    {
      "params": torch.cat([t.detach().flatten() for t in list(p.policy.parameters()) + list(p.critic.parameters())]),
      "obs_mean": p.obs_norm.mean.clone(),
      "design_std": p.design_scale.std.clone(),
      "qpos": trainer.env.qpos.clone(),
      "genes": p.pool.genes.clone() if hasattr(p, "pool") else None,
      "stage_steps": [  # Adam steps each policy stage's parameters took
        max(int(p.policy_opt.state[q]["step"]) if q in p.policy_opt.state else 0 for q in p.policy.stage_parameters(s))
        for s in range(3)
      ],
    },
    os.path.join(out, f"rank{rank}.pt"),
  )
  dist.destroy_process_group()


def _spawn(worker, *args):
  """Run `worker(rank, port, *args)` on two ranks."""
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  mp.spawn(worker, args=(port, *args), nprocs=2, join=True)


def _run(argv, out):
  _spawn(_worker, argv, str(out))
  return [torch.load(out / f"rank{r}.pt") for r in range(2)]


def test_two_ranks_stay_identical_and_resume(tmp_path):
  run = tmp_path / "run"
  # --interactions counts every rank's transitions: 2 epochs of 2 ranks x 40
  r0, r1 = _run(ARGS + ["--algo", "bodygen", "--interactions", "160", "--run-dir", str(run)], tmp_path)
  assert torch.equal(r0["params"], r1["params"])  # gradients averaged: one set of networks
  assert torch.equal(r0["obs_mean"], r1["obs_mean"]) and torch.equal(r0["design_std"], r1["design_std"])
  assert not torch.equal(r0["qpos"], r1["qpos"])  # each rank simulates its own worlds
  # as in one process, a stage no rank's minibatch held took no Adam step (the first epoch has no design states)
  assert r0["stage_steps"] == r1["stage_steps"] and r0["stage_steps"][0] < r0["stage_steps"][2]
  state = torch.load(run / "checkpoint.pt", weights_only=False)
  assert len(state["ranks"]) == 2 and state["epoch"] == 2
  assert state["interactions"] == 160
  state["config"]["interactions"] = 320  # the worker resumes from the saved config
  torch.save(state, run / "checkpoint.pt")
  r0, r1 = _run(["--resume", str(run)], tmp_path)
  assert torch.equal(r0["params"], r1["params"])
  assert torch.load(run / "checkpoint.pt", weights_only=False)["epoch"] == 4


def test_two_gecode_ranks_share_their_anchors(tmp_path):
  from gecode_warp.rae import main as rae_main

  rae_main(
    [
      "--task",
      "cheetah",
      "--epochs",
      "1",
      "--dataset-size",
      "1000",
      "--batch",
      "256",
      "--eval-size",
      "100",
      "--spearman-pairs",
      "100",
      "--out",
      str(tmp_path / "rae"),
    ]
  )
  argv = ARGS + [
    "--algo",
    "gecode",
    "--gecode.encoder",
    str(tmp_path / "rae" / "encoder.pt"),
    "--gecode.min-hits",
    "1",
    "--interactions",
    "240",
    "--run-dir",
    str(tmp_path / "run"),
  ]
  r0, r1 = _run(argv, tmp_path)
  assert torch.equal(r0["params"], r1["params"]) and torch.equal(r0["genes"], r1["genes"])


def _collectives_worker(rank: int, port: int, out: str) -> None:
  _join(rank, port)
  assert distributed.setup("cpu") == "cpu" and distributed.world_size() == 2
  used, unused = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2))
  used.grad = torch.full((3,), float(rank + 1))  # ranks 0 and 1: gradients 1 and 2
  distributed.average_gradients([used, unused])
  net = torch.nn.Linear(2, 1)
  with torch.no_grad():
    net.weight.fill_(10.0 + rank)
    net.bias.fill_(20.0 + rank)
  distributed.broadcast_state(net)
  result = {
    "grad": used.grad.clone(),
    "unused_grad": unused.grad.clone(),
    "min": distributed.min_over_ranks(7 - 3 * rank, torch.device("cpu")),  # 7 and 4
    "weight": net.weight.detach().clone(),
    "bias": net.bias.detach().clone(),
    "gathered": distributed.gather_cat(torch.tensor([[rank, 10 * rank]])),
    "objects": distributed.gather_objects(f"rank{rank}"),
    "sum": distributed.all_reduce_sum(torch.tensor([rank + 1.0])),
  }
  torch.save(result, os.path.join(out, f"rank{rank}.pt"))
  dist.destroy_process_group()


def test_collective_helpers_on_two_ranks(tmp_path):
  """Gradients are averaged ((1 + 2) / 2 = 1.5; an unused parameter joins with 0), min_over_ranks is min(7, 4) = 4,
  broadcast_state gives every rank rank 0's tensors, gathers go in rank order, all_reduce_sum sums (1 + 2 = 3)."""
  _spawn(_collectives_worker, str(tmp_path))
  for rank in range(2):
    r = torch.load(tmp_path / f"rank{rank}.pt")
    assert r["grad"].tolist() == [1.5] * 3 and r["unused_grad"].tolist() == [0.0, 0.0]
    assert r["min"] == 4
    assert r["weight"].tolist() == [[10.0, 10.0]] and r["bias"].tolist() == [20.0]
    assert r["gathered"].tolist() == [[0, 0], [1, 10]] and r["objects"] == ["rank0", "rank1"]
    assert r["sum"].tolist() == [3.0]
