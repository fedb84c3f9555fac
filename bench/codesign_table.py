"""Compare co-design runs (BodyGen vs GeCode, seeds, ablations) from their run directories: one table row each.

Reads what `python -m gecode_warp.train` writes: `config.json`, the TensorBoard scalars (`episode/return`: mean task
return of the episodes that ended in a logged epoch, proximity bonus excluded; `design/limbs`; `perf/steps_per_s`;
`eval/return` when deterministic evaluation ran) and, for GeCode, `genes.jsonl` (live anchors). Wall s runs from the
event file's creation (the start of training, after the env and networks are built) to the last logged epoch; train
steps/s is the env steps over the wall time between the first logged epoch (which loads kernels and captures graphs)
and the last. Both read the events' wall clock, so a resumed run's also count the time between its stop and its
resume. A run with no logged epoch gets a row of dashes. Returns (nan where no episode had
ended) are read at the first logged epoch at or after each fraction of the run in `--at`, and averaged over the last
`--last` logged epochs that had any. The device column is what config.json names (`cuda:0`); name the card next to
any figure you report.

    python bench/codesign_table.py runs/bodygen runs/gecode --at 0.5 0.75
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def scalars(run: Path) -> tuple[dict[str, list[tuple[int, float, float]]], float]:
  """({tag: [(step = interactions, value, wall time)]}, wall time of the first event) of a run's TensorBoard events."""
  acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
  acc.Reload()
  series = {tag: [(e.step, e.value, e.wall_time) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
  return series, acc.FirstEventTimestamp() if series else math.nan


def mean(series: list[tuple[int, float, float]]) -> float:
  """Mean of a scalar series' finite values (nan if none)."""
  values = [v for _, v, _ in series if math.isfinite(v)]
  return sum(values) / len(values) if values else math.nan


def row(run: Path, at: list[float], last: int, width: int) -> str:
  cfg = json.loads((run / "config.json").read_text())
  per_epoch = math.ceil(cfg["ppo"]["batch"] / cfg["num_worlds"]) * cfg["num_worlds"]
  tags, start = scalars(run)
  cells = [run.name, cfg["algo"], cfg["task"], str(cfg["num_worlds"]), str(cfg["device"]), str(cfg["seed"])]
  rate = tags.get("perf/steps_per_s", [])  # logged every log step; returns only where episodes ended
  if not rate:
    print(f"{run}: no logged epoch in its TensorBoard events", file=sys.stderr)
    return "| " + " | ".join(cells + ["-"] * (width - len(cells))) + " |"
  ret = tags.get("episode/return", [])
  (first, _, t_first), (steps, _, t_last) = rate[0], rate[-1]
  train_rate = (steps - first) / (t_last - t_first) if len(rate) > 1 else rate[0][1]
  cells += [f"{steps // per_epoch}", f"{steps:,}", f"{t_last - start:.0f}", f"{train_rate:,.0f}"]
  for frac in at:
    hit = next((v for s, v, _ in ret if s >= frac * steps), math.nan)
    cells.append(f"{hit:.1f}")
  cells += [f"{mean(ret[-last:]):.1f}", f"{mean(tags.get('design/limbs', [])[-last:]):.1f}"]
  cells.append(f"{tags['eval/return'][-1][1]:.1f}" if "eval/return" in tags else "-")
  genes = run / "genes.jsonl"
  cells.append(str(sum(json.loads(genes.read_text().splitlines()[-1])["alive"])) if genes.exists() else "-")
  return "| " + " | ".join(cells) + " |"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("runs", nargs="+", type=Path, help="run directories")
  parser.add_argument("--at", nargs="+", type=float, default=[0.5, 0.75], help="fractions of the run to read at")
  parser.add_argument("--last", type=int, default=5, help="logged epochs averaged at the end")
  args = parser.parse_args()
  if not all(0 < f <= 1 for f in args.at):
    parser.error(f"--at fractions must be in (0, 1], got {args.at}")
  if args.last < 1:
    parser.error(f"--last must be >= 1, got {args.last}")
  for run in args.runs:
    if not (run / "config.json").is_file():
      parser.error(f"{run} is not a run directory (no config.json)")
  head = ["run", "algo", "task", "worlds", "device", "seed", "epochs", "env steps", "wall s", "train steps/s"]
  head += [f"return at {f:.0%}" for f in args.at]
  head += [f"return, last {args.last}", f"limbs, last {args.last}", "eval return", "live anchors"]
  print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
  for run in args.runs:
    print(row(run, args.at, args.last, len(head)), flush=True)


if __name__ == "__main__":
  main()
