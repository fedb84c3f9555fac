"""Stage I's start-up: building the RAE's data set of random designs, and the class tree-edit distance table in it.

For each task, draws `--designs` random designs on `--device` (`MorphologyDataset`, as `python -m gecode_warp.rae`
does before its first epoch: morphology vectors, topology classes and the table of tree-edit distances between all
pairs of classes), then times the table once more on its own (`TreeDistanceTable` over the data set's class codes).

    python bench/rae_dataset.py --tasks crawler walker-hard
"""

from __future__ import annotations

import argparse
import time

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from arg_checks import require_at_least  # noqa: E402

from gecode_warp.design import DesignSpace  # noqa: E402
from gecode_warp.morphogene.data import MorphologyDataset, TreeDistanceTable  # noqa: E402
from gecode_warp.tasks import TASK_NAMES, get_task  # noqa: E402


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=["crawler", "walker-hard"])
  parser.add_argument("--designs", type=int, default=100_000, help="random designs (the paper's 1e5)")
  parser.add_argument("--device", default="cpu", help="torch device of the data set")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  require_at_least(parser, args, designs=1)
  print("| task | designs | device | classes | data set s | distance table s |\n|---|---|---|---|---|---|")
  for task in args.tasks:
    space = DesignSpace(get_task(task), torch.device(args.device))
    start = time.perf_counter()
    data = MorphologyDataset(space, args.designs, torch.Generator(space.device).manual_seed(args.seed))
    built = time.perf_counter()
    TreeDistanceTable(data.class_codes, space.device)
    table = time.perf_counter() - built
    print(
      f"| {task} | {args.designs:,} | {args.device} | {data.num_classes} | {built - start:.1f} | {table:.2f} |",
      flush=True,
    )


if __name__ == "__main__":
  main()
