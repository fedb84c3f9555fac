"""Train co-design end to end: `python -m gecode_warp.train --task crawler --num-worlds 4096`.

Each epoch collects one rollout of all worlds (horizon = ceil(batch / num_worlds)), builds the
batch (control GAE + the design states whose episodes ended) and runs the PPO passes. The run
directory holds `config.json`, TensorBoard events and `checkpoint.pt` (written atomically).
`--resume RUN_DIR` continues exactly from the last checkpoint; `--eval CHECKPOINT` runs the
deterministic policy (Gaussian means, argmax topology) and exports the best designs as MJCF.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import torch
import warp as wp

from . import distributed
from .cli import make_dir, parse_config
from .config import GeCodeConfig, PPOConfig, TrainConfig
from .devices import default_device, simulation_device
from .env import CoDesignEnv
from .export import export_mjcf
from .morphogene.genes import MorphogeneConfig
from .morphogene.rae import load_encoder, read_encoder
from .ppo.bodygen import BodyGenPPO
from .ppo.gecode import GeCodePPO
from .tasks import get_task, paper_variant
from .torch_io import file_sha256, load_saved, save_atomic

CHECKPOINT = "checkpoint.pt"
RESUME_FLAGS = ("interactions", "log_every", "checkpoint_every", "eval_every", "eval_episodes", "gecode.encoder")
"""The fields a resumed run takes from its command line (besides `MACHINE_FLAGS`); the rest is its saved config."""
EVAL_FLAGS = ("eval_episodes", "gecode.encoder")
"""The fields an evaluation takes from its command line (besides `MACHINE_FLAGS`)."""
MACHINE_FLAGS = ("device", "step_graph")
"""The fields of how a run executes, not what it computes: a resumed or evaluated run takes them from its command line
(not given: the device it trained on, or the default device for an evaluation; the step graph wherever available)."""


def resolve(cfg: TrainConfig) -> TrainConfig:
  """Fill the defaults: CUDA if available, else CPU with a small world count; the step graph on CUDA where the task
  allows it; GeCode's encoder path (checked: a readable encoder of the task)."""
  device = cfg.device or default_device()
  simulation_device(device)  # ValueError names a device the env cannot run on
  cuda = device.startswith("cuda")
  if cfg.step_graph and not cuda:
    raise ValueError(f"--step-graph replays the env step from a CUDA graph: it needs a CUDA device, not {device}")
  step_graph = cfg.step_graph if cfg.step_graph is not None else cuda
  worlds = cfg.num_worlds if cfg.num_worlds is not None else (4096 if cuda else 16)
  gecode = cfg.gecode
  if cfg.algo == "gecode":
    encoder = gecode.encoder or f"runs/rae/{cfg.task}/encoder.pt"
    if not Path(encoder).is_file():
      raise FileNotFoundError(
        f"GeCode needs the frozen Morphogene encoder of {cfg.task!r}, and {encoder} is not a file: train it with "
        f"`python -m gecode_warp.rae --task {cfg.task}` (writes runs/rae/{cfg.task}/encoder.pt), pass "
        "--gecode.encoder PATH, or train BodyGen with --algo bodygen"
      )
    trained_on = read_encoder(encoder)["task"]
    if trained_on != cfg.task:
      raise ValueError(f"the encoder {encoder} was trained on {trained_on!r}, this run trains {cfg.task!r}")
    gecode = dataclasses.replace(gecode, encoder=encoder)
  return dataclasses.replace(cfg, device=device, step_graph=step_graph, num_worlds=worlds, gecode=gecode)


def add_pending(pending: dict[str, torch.Tensor], values: dict[str, torch.Tensor]) -> None:
  """Add an epoch's device scalars (episode stats, losses) to the logging window, on the device: per key [2] the sum
  of its finite values and their count (an update without a minibatch step has NaN losses)."""
  for k, v in values.items():
    finite = torch.isfinite(v)
    pending[k] = pending.get(k, torch.zeros(2, device=v.device)) + torch.stack([torch.where(finite, v, 0), finite])


def pending_totals(pending: dict[str, torch.Tensor]) -> dict[str, tuple[float, int]]:
  """The window's (sum, count) per key over all ranks, in one host transfer."""
  keys = list(pending)
  totals = distributed.all_reduce_sum(torch.stack([pending[k] for k in keys])).cpu().tolist()
  return {k: (total, int(count)) for k, (total, count) in zip(keys, totals, strict=True)}


def _to_cpu(obj):
  """`obj` with every tensor moved to the CPU (checkpoints and cross-rank gathers)."""
  if isinstance(obj, torch.Tensor):
    return obj.detach().cpu()
  if isinstance(obj, dict):
    return {k: _to_cpu(v) for k, v in obj.items()}
  return obj


def make_learner(env: CoDesignEnv, cfg: TrainConfig) -> BodyGenPPO:
  """BodyGen's PPO, or GeCode's (which loads the frozen RAE encoder); `cfg` comes from `resolve`."""
  if cfg.algo == "bodygen":
    return BodyGenPPO(env, cfg.ppo)
  g = cfg.gecode
  genes = MorphogeneConfig(
    num_genes=g.num_genes,
    tau_sim=g.tau_sim,
    lambda_hit=g.lambda_hit,
    eta=g.eta,
    min_hits=g.min_hits,
    top_n=g.top_n,
    temperature=g.temperature,
    window_steps=g.window_steps,
  )
  return GeCodePPO(
    env,
    cfg.ppo,
    load_encoder(g.encoder, env.device),
    genes,
    gene2body=g.gene2body,
    gene2brain=g.gene2brain,
    direct_concat=g.direct_concat,
    update_genes=g.gene_update,
    seed=cfg.seed + 1000 * distributed.rank(),  # anchors are broadcast from rank 0; draws differ per rank
  )


class Trainer:
  """One run: env, learner, logging and checkpoints."""

  def __init__(self, cfg: TrainConfig):
    self.cfg = cfg = resolve(cfg)
    self.rank = distributed.rank()
    torch.set_float32_matmul_precision(cfg.matmul)
    torch.manual_seed(cfg.seed)  # identical networks on every rank
    self.spec = paper_variant(get_task(cfg.task)) if cfg.paper_variant else get_task(cfg.task)
    self.env = CoDesignEnv(
      self.spec,
      cfg.num_worlds,
      device=cfg.device,
      seed=cfg.seed + 1000 * self.rank,
      step_graph=cfg.step_graph,
      nconmax=cfg.nconmax,
      njmax=cfg.njmax,
    )
    self.ppo = make_learner(self.env, cfg)
    self.encoder_sha256 = file_sha256(cfg.gecode.encoder) if cfg.algo == "gecode" else None
    for net in (self.ppo.policy, self.ppo.critic):
      distributed.broadcast_state(net)
    torch.manual_seed(cfg.seed + 1000 * self.rank)  # each rank samples its own actions
    self.epoch = 0
    self.interactions = 0
    self.run_dir = Path(cfg.run_dir)
    self._writer = None

  # ------------------------------------------------------------------------------ checkpoints
  def _rank_state(self) -> dict:
    """What differs between ranks: the env, its waiting design states, RNG, per-world genes."""
    p = self.ppo
    rng = {"torch": torch.get_rng_state()}
    if self.env.device.type == "cuda":
      rng["cuda"] = torch.cuda.get_rng_state(self.env.device)
    d = p.design
    state = {
      "env": self.env.state_dict(),
      "rng": rng,
      "design_returns": {"data": d.data, "filled": d.filled, "ready": d.ready, "target": d.target, "slot": d.slot},
    }
    if isinstance(p, GeCodePPO):
      state["gecode"] = {
        "gene_of_world": p.gene_of_world,
        "gene_vector": p.gene_vector,
        "hit": p.hit,
        "code": p.code,
        "generator": p.generator.get_state(),
      }
    return _to_cpu(state)

  def state_dict(self) -> dict:
    """The run's checkpoint (a collective call under torch.distributed: every rank's state is gathered)."""
    p = self.ppo
    state = {
      "config": dataclasses.asdict(self.cfg),
      "epoch": self.epoch,
      "interactions": self.interactions,
      "policy": p.policy.state_dict(),
      "critic": p.critic.state_dict(),
      "obs_norm": p.obs_norm.state_dict(),
      "design_scale": p.design_scale.state_dict(),
      "control_scale": p.control_scale.state_dict(),
      "policy_opt": p.policy_opt.state_dict(),
      "value_opt": p.value_opt.state_dict(),
      "ranks": distributed.gather_objects(self._rank_state()),
    }
    if isinstance(p, GeCodePPO):
      state["pool"] = p.pool.state_dict()
      state["encoder_sha256"] = self.encoder_sha256
    return state

  def load_weights(self, state: dict) -> None:
    """What acting needs from a checkpoint: networks, normalisers and GeCode's Morphogene pool."""
    p = self.ppo
    for name in ("policy", "critic", "obs_norm", "design_scale", "control_scale"):
      getattr(p, name).load_state_dict(state[name])
    if isinstance(p, GeCodePPO):
      p.pool.load_state_dict(state["pool"])

  def load_state_dict(self, state: dict) -> None:
    p = self.ppo
    _check_ranks(state, str(self.run_dir))
    self.load_weights(state)
    p.load_optimizers(state["policy_opt"], state["value_opt"])
    mine = state["ranks"][self.rank]
    dev = self.env.device
    self.env.load_state_dict(
      {k: v.to(dev) if isinstance(v, torch.Tensor) and k != "generator" else v for k, v in mine["env"].items()}
    )
    buf = mine["design_returns"]
    for k, v in buf["data"].items():
      p.design.data[k].copy_(v)
    for k in ("filled", "ready", "target", "slot"):
      getattr(p.design, k).copy_(buf[k])
    if isinstance(p, GeCodePPO):
      g = mine["gecode"]
      for k in ("gene_of_world", "gene_vector", "hit", "code"):
        getattr(p, k).copy_(g[k])
      p.generator.set_state(g["generator"])
    torch.set_rng_state(mine["rng"]["torch"])
    if "cuda" in mine["rng"] and dev.type == "cuda":  # a CUDA run resumed on the CPU has no CUDA generator
      torch.cuda.set_rng_state(mine["rng"]["cuda"], dev)
    self.epoch, self.interactions = state["epoch"], state["interactions"]

  def save(self) -> Path:
    """Write the checkpoint atomically (`save_atomic`); rank 0 writes."""
    state = self.state_dict()
    path = self.run_dir / CHECKPOINT
    if self.rank == 0:
      self.run_dir.mkdir(parents=True, exist_ok=True)
      save_atomic(state, path)
    return path

  # ---------------------------------------------------------------------------------- training
  def train(self) -> None:
    cfg = self.cfg
    lead = self.rank == 0  # only rank 0 logs and checkpoints
    if lead:
      self.run_dir.mkdir(parents=True, exist_ok=True)
      (self.run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
      from torch.utils.tensorboard import SummaryWriter

      self._writer = SummaryWriter(str(self.run_dir))
    world = distributed.world_size()
    per_epoch = self.ppo.horizon * cfg.num_worlds * world  # transitions of all ranks
    epochs = math.ceil(cfg.interactions / per_epoch)
    if self.epoch == 0:
      self.env.reset()
    if lead:
      print(
        f"[gecode_warp] {cfg.task}: {cfg.num_worlds} worlds x {world} ranks on {self.env.device}, "
        f"horizon {self.ppo.horizon}, {epochs} epochs of {per_epoch} transitions -> {self.run_dir}",
        flush=True,
      )
    pending: dict[str, torch.Tensor] = {}
    t_log = time.perf_counter()
    steps_since = 0
    first_epoch = self.epoch
    while self.epoch < epochs:
      stats = self.ppo.collect()
      if lead and self.epoch == first_epoch:  # the first epoch can take minutes on CPU: say where it is
        if self.env.device.type == "cuda":
          torch.cuda.synchronize(self.env.device)
        print(
          f"[gecode_warp] epoch {self.epoch + 1}: rollout collected in {time.perf_counter() - t_log:.1f} s, "
          f"updating ({self.ppo.cfg.passes} passes over {per_epoch} transitions)",
          flush=True,
        )
      losses = self.ppo.update(self.ppo.build_batch())
      losses.update({f"gecode/{k}": v for k, v in self.ppo.end_epoch().items()})  # the Morphogene pool's
      self.epoch += 1
      self.interactions += per_epoch
      steps_since += per_epoch
      add_pending(pending, {**stats, **losses})
      if self.epoch % cfg.log_every == 0 or self.epoch == epochs:
        # episode stats: sums; losses and pool statistics: means over the ranks and epochs of the window that have
        # them (NaN if none: no minibatch step ran, the batch held fewer states than a minibatch)
        values = {
          k: total if k in stats else (total / count if count else math.nan)
          for k, (total, count) in pending_totals(pending).items()
        }
        elapsed = time.perf_counter() - t_log
        if lead:
          self._log(values, steps_since / max(elapsed, 1e-9), epochs * per_epoch - self.interactions)
        pending, steps_since, t_log = {}, 0, time.perf_counter()
      t_aside = time.perf_counter()  # evaluations and checkpoints are left out of the logged steps/s
      if lead and cfg.eval_every and self.epoch % cfg.eval_every == 0:
        result = self.evaluate(cfg.eval_episodes, top=0)
        print(f"eval  {self.epoch:5d} | deterministic return {result['mean_return']:9.2f}", flush=True)
        self._writer.add_scalar("eval/return", result["mean_return"], self.interactions)
      if self.epoch % cfg.checkpoint_every == 0 or self.epoch == epochs:
        self.save()
      t_log += time.perf_counter() - t_aside
    if lead:
      self._writer.close()

  def _log(self, values: dict[str, float], steps_per_s: float, remaining: int) -> None:
    """Print the log line of `values` (host floats); the eta is `remaining` interactions at `steps_per_s`."""
    episodes = values.pop("episodes")
    mean = lambda k: values.pop(k) / episodes if episodes else float("nan")  # noqa: E731
    ret, length, limbs = mean("return_sum"), mean("length_sum"), mean("limb_sum")
    overflows = int(values.pop("overflow_episodes"))
    non_finite = int(values.pop("non_finite_episodes"))
    print(
      f"epoch {self.epoch:5d} | steps {self.interactions:>11,d} | {steps_per_s:9.0f} steps/s"
      f" | eta {_clock(remaining / max(steps_per_s, 1e-9))} | episodes {int(episodes):6d}"
      f" | return {ret:9.2f} | length {length:6.1f} | limbs {limbs:5.2f}"
      + (
        f" | policy {values['policy_loss']:+.4f} | value {values['value_loss']:.4f}"
        if math.isfinite(values["policy_loss"])
        else " | no update: fewer trainable states than --ppo.minibatch"
      )
      + (
        f" | hits {values['gecode/hit_rate']:.2f} | genes {values['gecode/alive']:.0f}"
        if "gecode/alive" in values
        else ""
      )
      + (f" | {overflows} episodes overflowed the physics capacity" if overflows else "")
      + (f" | {non_finite} episodes ended on a non-finite state" if non_finite else ""),
      flush=True,
    )
    if isinstance(self.ppo, GeCodePPO):  # anchor trajectories (for PCA plots), sampling distribution, survivors
      pool, diagnostics = self.ppo.pool, self.ppo.adaconcat_diagnostics()
      parts = [pool.genes.flatten(), pool.probs, pool.alive.float(), *(v.reshape(1) for v in diagnostics.values())]
      host = torch.cat(parts).cpu()  # one transfer
      ng, g = pool.genes.shape
      record = {
        "epoch": self.epoch,
        "interactions": self.interactions,
        "genes": host[: ng * g].view(ng, g).tolist(),
        "p": host[ng * g : ng * (g + 1)].tolist(),
        "alive": host[ng * (g + 1) : ng * (g + 2)].bool().tolist(),
        "adaconcat": {  # None: no current robot had two limbs
          k: v if math.isfinite(v) else None for k, v in zip(diagnostics, host[ng * (g + 2) :].tolist(), strict=True)
        },
      }
      with open(self.run_dir / "genes.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")
    w = self._writer
    for k, v in {
      "episode/return": ret,
      "episode/length": length,
      "design/limbs": limbs,
      "episode/physics_overflows": overflows,
      "episode/non_finite": non_finite,
      "perf/steps_per_s": steps_per_s,
      **{k if k.startswith("gecode/") else f"loss/{k}": v for k, v in values.items()},  # window means
    }.items():
      if math.isfinite(v):
        w.add_scalar(k, v, self.interactions)
    w.flush()  # a run stopped from outside (a time limit, ^C) keeps every logged epoch

  # -------------------------------------------------------------------------------- evaluation
  def evaluate(self, episodes: int, top: int = 3) -> dict:
    """Deterministic episodes in a fresh env of `episodes` worlds: mean return and best designs."""
    cfg = self.cfg
    env = CoDesignEnv(
      self.spec, episodes, device=self.env.device, seed=cfg.seed + 1, nconmax=cfg.nconmax, njmax=cfg.njmax
    )
    obs = env.reset()
    returns = torch.full((episodes,), float("nan"), device=env.device)
    designs = env.space.initial(episodes)
    limit = env.spec.num_topology_steps + env.spec.num_attribute_steps + env.spec.max_control_steps
    gene = self.ppo.eval_gene(episodes)
    for step in range(limit):
      if step % 50 == 0 and not returns.isnan().any():  # every world finished one episode (a host check)
        break
      actions, _ = self.ppo.act(obs, deterministic=True, gene=gene)
      obs, _, _, _, info = env.step(actions)
      committed = info["design_committed"] & returns.isnan()
      keep = committed[:, None]
      designs.slot_active.copy_(torch.where(keep, env.design.slot_active, designs.slot_active))
      designs.latent.copy_(torch.where(keep[..., None], env.design.latent, designs.latent))
      designs.birth.copy_(torch.where(keep, env.design.birth, designs.birth))
      first = info["episode_done"] & returns.isnan()
      returns = torch.where(first, info["episode_return"], returns)
    order = torch.argsort(returns, descending=True)[:top].tolist()
    return {
      "mean_return": float(returns.nanmean()),
      "returns": returns.cpu().tolist(),
      "best": [(float(returns[w]), export_mjcf(env.space, designs, w)) for w in order],
    }


def _clock(seconds: float) -> str:
  """`seconds` as h:mm:ss."""
  minutes, sec = divmod(round(seconds), 60)
  return f"{minutes // 60}:{minutes % 60:02d}:{sec:02d}"


def _saved_config(state: dict, **changes) -> TrainConfig:
  """The TrainConfig stored in a checkpoint, with `changes` applied."""
  saved = dict(state["config"])
  nested = {"ppo": PPOConfig(**saved.pop("ppo")), "gecode": GeCodeConfig(**saved.pop("gecode"))}
  return dataclasses.replace(TrainConfig(**saved, **nested), **changes)


def _with_fields(saved: TrainConfig, source: TrainConfig, names) -> TrainConfig:
  """`saved` with the fields `names` (dotted for nested ones, e.g. "gecode.encoder") taken from `source`."""
  for name in names:
    outer, _, inner = name.partition(".")
    value = getattr(source, outer)
    if inner:
      value = dataclasses.replace(getattr(saved, outer), **{inner: getattr(value, inner)})
    saved = dataclasses.replace(saved, **{outer: value})
  return saved


def _flags(names) -> str:
  return ", ".join("--" + n.replace("_", "-") for n in sorted(names))


CHECKPOINT_KEYS = (
  "config",
  "epoch",
  "interactions",
  "policy",
  "critic",
  "obs_norm",
  "policy_opt",
  "value_opt",
  "ranks",
)
"""Entries every checkpoint `Trainer.state_dict` writes holds (besides the normalisers and GeCode's pool)."""


def _load_checkpoint(path: Path) -> dict:
  """The checkpoint at `path` (errors: `load_saved`)."""
  return load_saved(path, CHECKPOINT_KEYS, "checkpoint", "a gecode_warp training checkpoint", weights_only=False)


def _gecode_flags(given: set[str]) -> set[str]:
  """The --gecode.* flags among `given` (a BodyGen run would ignore them)."""
  return {name for name in given if name.startswith("gecode.")}


def _check_flags(values: dict, given: set[str]) -> None:
  """Reject flags the command does not take, before the config is built from the others' defaults: with --resume or
  --eval any flag but theirs (`RESUME_FLAGS`, `EVAL_FLAGS`, `MACHINE_FLAGS`), with --algo bodygen the --gecode.* flags
  (a resumed or evaluated run's algorithm is its checkpoint's: `_finish` checks those)."""
  for mode, free in (("resume", RESUME_FLAGS), ("eval", EVAL_FLAGS)):
    fixed = given - set(free) - {"resume", "eval", *MACHINE_FLAGS}
    if values[mode] is not None and fixed:
      allowed = _flags({*free, *MACHINE_FLAGS})
      raise ValueError(
        f"--{mode} runs the checkpoint's saved config: with it only {allowed} may be given, not {_flags(fixed)}"
      )
  ignored = _gecode_flags(given)
  if values["algo"] == "bodygen" and ignored and values["resume"] is None and values["eval"] is None:
    raise ValueError(f"--algo bodygen has no Morphogenes: {_flags(ignored)} would be ignored")


def _check_ranks(state: dict, run_dir: str) -> None:
  """A run resumes with the number of ranks it trained on (each rank's worlds and generators are its own)."""
  ranks, here = len(state["ranks"]), distributed.world_size()
  if ranks != here:
    launch = "python -m gecode_warp.train" if ranks == 1 else f"torchrun --nproc-per-node {ranks} -m gecode_warp.train"
    raise ValueError(
      f"the run in {run_dir} trained on {ranks} ranks, and this one has {here}: resume it with `{launch} --resume "
      f"{run_dir}`"
    )


def _check_encoder(path: str, state: dict, source: str) -> None:
  """The encoder at `path` must be the one the checkpoint's run trained with (its file's SHA-256 digest)."""
  saved = state["config"]["gecode"]["encoder"]
  if not Path(path).is_file():
    raise FileNotFoundError(
      f"the run of {source} trained with the Morphogene encoder {saved}, and {path} is not a file: pass"
      " --gecode.encoder with that encoder at its new path"
    )
  recorded = state.get("encoder_sha256")
  if file_sha256(path) != recorded:
    raise ValueError(
      f"{path} is not the Morphogene encoder the run of {source} trained with ({saved}, SHA-256 {recorded}): pass"
      " --gecode.encoder with that encoder"
    )


def _finish(cfg: TrainConfig, given: set[str]) -> tuple[TrainConfig, dict | None]:
  """The run's resolved config and the checkpoint it resumes or evaluates (None for a new run).

  A new run needs a run directory without another run's checkpoint or config (it is created here). A resumed run keeps
  its saved config but for `RESUME_FLAGS` and `MACHINE_FLAGS` given with --resume (its --interactions must exceed those
  done, its ranks must be those it trained on), and writes to the directory it was resumed from; an evaluation uses
  the saved config but for `EVAL_FLAGS` and `MACHINE_FLAGS`, with --eval-episodes worlds. Both
  need the encoder a GeCode run trained with (--gecode.encoder: that file at another path). An evaluation runs in one
  process (under torchrun every rank would evaluate and export).
  """
  if cfg.eval and int(os.environ.get("WORLD_SIZE", "1")) > 1:
    raise ValueError(f"--eval runs in one process, not under torchrun (WORLD_SIZE {os.environ['WORLD_SIZE']})")
  cfg = dataclasses.replace(cfg, device=distributed.setup(cfg.device))  # torchrun: join the process group
  if cfg.resume and cfg.eval:
    raise ValueError(f"--resume {cfg.resume} and --eval {cfg.eval} exclude each other")
  if cfg.resume:
    if Path(cfg.resume).is_file():
      raise ValueError(
        f"--resume takes a run directory, and {cfg.resume} is a file: resume its run with --resume "
        f"{Path(cfg.resume).parent}"
      )
    source = f"--resume {cfg.resume}"
    state = _load_checkpoint(Path(cfg.resume) / CHECKPOINT)
    _check_ranks(state, cfg.resume)
    free = set(RESUME_FLAGS)
    changes = {"run_dir": cfg.resume, "resume": cfg.resume, "device": cfg.device or state["config"]["device"]}
  elif cfg.eval:
    if Path(cfg.eval).is_dir():
      raise ValueError(
        f"--eval takes a checkpoint file, and {cfg.eval} is a directory: evaluate its run with --eval "
        f"{Path(cfg.eval) / CHECKPOINT}"
      )
    source = f"--eval {cfg.eval}"
    state = _load_checkpoint(Path(cfg.eval))
    free = set(EVAL_FLAGS)
    changes = {"eval": cfg.eval, "eval_episodes": cfg.eval_episodes, "num_worlds": cfg.eval_episodes, "resume": None}
    changes["device"] = cfg.device
  else:
    resolved, run_dir = resolve(cfg), Path(cfg.run_dir)
    if (run_dir / CHECKPOINT).exists():
      raise ValueError(
        f"{cfg.run_dir} already holds a run ({run_dir / CHECKPOINT}): continue it with --resume {cfg.run_dir}, or give"
        " another --run-dir"
      )
    if (run_dir / "config.json").exists():
      raise ValueError(
        f"{cfg.run_dir} already holds a run that stopped before its first checkpoint ({run_dir / 'config.json'}):"
        " give another --run-dir, or remove it first"
      )
    make_dir(run_dir, "--run-dir")
    return resolved, None
  saved = _saved_config(state, **changes, step_graph=cfg.step_graph)
  ignored = _gecode_flags(given)
  if saved.algo == "bodygen" and ignored:
    raise ValueError(f"the run of {source} is BodyGen's, which has no Morphogenes: {_flags(ignored)} would be ignored")
  merged = _with_fields(saved, cfg, free & given)
  if merged.algo == "gecode":
    _check_encoder(merged.gecode.encoder, state, source)
  resolved = resolve(merged)
  if cfg.resume and resolved.interactions <= state["interactions"]:
    raise ValueError(
      f"the run in {cfg.resume} has done {state['interactions']:,d} of its {resolved.interactions:,d} interactions:"
      f" pass --interactions above {state['interactions']} to train on"
    )
  return resolved, state


def main(argv: list[str] | None = None) -> None:
  wp.config.log_level = wp.LOG_WARNING  # no per-module load lines of Warp's compiler
  cfg, state = parse_config(
    TrainConfig, argv, description=__doc__, finish=_finish, check_flags=_check_flags, prog="python -m gecode_warp.train"
  )
  trainer = Trainer(cfg)
  if cfg.eval:
    trainer.load_weights(state)
    result = trainer.evaluate(cfg.eval_episodes)
    out = Path(cfg.eval).parent / "eval"
    out.mkdir(exist_ok=True)
    for stale in out.glob("best_*.xml"):  # an earlier evaluation's
      stale.unlink()
    for rank, (ret, xml) in enumerate(result["best"]):
      (out / f"best_{rank}.xml").write_text(xml)
      print(f"design {rank}: return {ret:.2f} -> {out / f'best_{rank}.xml'}")
    print(f"deterministic evaluation over {cfg.eval_episodes} episodes: mean return {result['mean_return']:.2f}")
    return
  if state is not None:
    trainer.load_state_dict(state)
  trainer.train()


if __name__ == "__main__":
  main(sys.argv[1:])
