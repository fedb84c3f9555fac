"""Train a task's Morphogene-space RAE: `python -m gecode_warp.rae --task crawler --out runs/rae/crawler`.

Trains on `--dataset-size` random valid designs, then evaluates on `--eval-size` fresh ones
(held-out losses, topology 1-NN consistency, Spearman correlation of latent and tree-edit
distances [13.8]). Writes `encoder.pt` (the frozen encoder with its config, `load_encoder`) and
`metrics.json` (final training losses, held-out metrics, per-epoch history and the run config).
Ablations: `--no-use-topo-loss`, `--no-use-tree-loss`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import warp as wp

from .cli import make_dir, parse_config
from .config import _COUNT, _DEVICE, _TASK, _check, _help
from .design import DesignSpace
from .devices import default_device, simulation_device
from .morphogene.data import MorphologyDataset
from .morphogene.rae import RAEConfig, evaluate_rae, save_encoder, train_rae

ENCODER = "encoder.pt"
METRICS = "metrics.json"


@dataclass(kw_only=True)
class RAERunConfig(RAEConfig):
  """One RAE training run (every `RAEConfig` field plus the run's own)."""

  task: str = _help("task name (crawler, stepper, ..., walker-hard)", default="crawler")
  out: str | None = _help("output directory (default: runs/rae/<task>)", default=None)
  device: str | None = _help("torch device (default: cuda if available, else cpu)", default=None)
  seed: int = _help("random seed (model init, data, batches, triplets)", default=0)
  eval_size: int = _help("held-out random designs for the evaluation", default=10_000)
  spearman_pairs: int = _help("random design pairs of the Spearman correlation", default=10_000)

  def __post_init__(self):
    super().__post_init__()
    _check(
      self,
      task=_TASK,
      device=_DEVICE,
      eval_size=(lambda v: v >= 2, ">= 2 (1-NN needs a neighbour)"),
      spearman_pairs=_COUNT,
    )


def _write_json(path: Path, value: dict) -> None:
  """Write `value` as JSON atomically (temporary file + rename)."""
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_text(json.dumps(value, indent=2))
  os.replace(tmp, path)


def _finish(run: RAERunConfig, given: set[str]) -> tuple[RAERunConfig, torch.device, Path]:
  """The run, its device and its output directory, created before training (a bad --out would otherwise fail only
  once the training is done)."""
  device = simulation_device(run.device or default_device())
  out = Path(run.out or f"runs/rae/{run.task}")
  return run, device, make_dir(out, "--out")


def main(argv: list[str] | None = None) -> dict:
  """Run the CLI on `argv`; returns the metrics written to `metrics.json`."""
  wp.config.log_level = wp.LOG_WARNING  # no per-module load lines of Warp's compiler
  run, device, out = parse_config(
    RAERunConfig, argv, description=__doc__, finish=_finish, prog="python -m gecode_warp.rae"
  )
  cfg = RAEConfig(**{f.name: getattr(run, f.name) for f in dataclasses.fields(RAEConfig)})
  torch.manual_seed(run.seed)
  generator = torch.Generator(device=device).manual_seed(run.seed)
  space = DesignSpace(run.task, device)
  t0 = time.perf_counter()
  model, history = train_rae(space, cfg, generator, log=lambda line: print(line, flush=True))
  train_seconds = time.perf_counter() - t0
  held_out = MorphologyDataset(space, run.eval_size, generator)
  evaluation = evaluate_rae(model, held_out, cfg, generator, pairs=run.spearman_pairs)
  save_encoder(out / ENCODER, model, cfg, space.spec.name)
  final = {k: v for k, v in history[-1].items() if k not in ("epoch", "seconds")}
  metrics = {
    "task": space.spec.name,
    "device": str(device),
    "train_seconds": train_seconds,
    "final_losses": final,
    "eval": evaluation,
    "history": history,
    "config": dataclasses.asdict(run),
  }
  _write_json(out / METRICS, metrics)
  print(
    f"[rae] held-out: total {evaluation['losses']['total']:.4f} | 1-NN {evaluation['topology_1nn']:.3f} | "
    f"Spearman {evaluation['spearman']:.3f} -> {out / ENCODER}, {out / METRICS}",
    flush=True,
  )
  return metrics


if __name__ == "__main__":
  main(sys.argv[1:])
