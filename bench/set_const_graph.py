"""How much of `mujoco_warp.set_const` is launch overhead: eager vs CUDA-graph replay, main model
(N worlds) vs a staging model (K worlds), next to the 4 physics substeps of one env step.

    python bench/set_const_graph.py --task crawler --num-worlds 4096 --staging 64
"""

from __future__ import annotations

import argparse
import time

import mujoco_warp as mjw
import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING

from gecode_warp import DesignSpace  # noqa: E402
from gecode_warp.superset import SupersetModel  # noqa: E402


def timed(fn, repeats: int) -> float:
  fn()
  wp.synchronize()
  t0 = time.perf_counter()
  for _ in range(repeats):
    fn()
  wp.synchronize()
  return (time.perf_counter() - t0) / repeats * 1e3


def graph_of(fn):
  fn()
  with wp.ScopedCapture() as cap:
    fn()
  return lambda: wp.capture_launch(cap.graph)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__)
  p.add_argument("--task", default="crawler")
  p.add_argument("--num-worlds", type=int, default=4096)
  p.add_argument("--staging", type=int, default=64)
  p.add_argument("--repeats", type=int, default=20)
  a = p.parse_args()
  space = DesignSpace(a.task, "cuda")
  sm = SupersetModel(space, a.num_worlds, staging_size=a.staging)
  sm.write(
    space.random(a.num_worlds, torch.Generator("cuda").manual_seed(0)),
    torch.arange(a.num_worlds, device="cuda"),
    check=False,
  )
  with wp.ScopedDevice("cuda:0"):
    rows = {
      "set_const main eager": lambda: mjw.set_const(sm.model, sm.data),
      "set_const staging eager": lambda: mjw.set_const(sm._stage_model, sm._stage_data),
      "4 physics substeps eager": lambda: [mjw.step(sm.model, sm.data) for _ in range(4)],
    }
    out = {k: timed(f, a.repeats) for k, f in rows.items()}
    for k, f in list(rows.items()):
      try:
        out[k.replace("eager", "graph")] = timed(graph_of(f), a.repeats)
      except Exception as exc:  # noqa: BLE001 - report what cannot be captured
        out[k.replace("eager", "graph")] = f"not capturable: {str(exc).splitlines()[0][:80]}"
  print(f"| {a.task}, N={a.num_worlds}, K={a.staging}, {torch.cuda.get_device_name()} | ms |\n|---|---|")
  for k, v in out.items():
    print(f"| {k} | {v if isinstance(v, str) else f'{v:.3f}'} |")


if __name__ == "__main__":
  main()
