"""The fixed slot tree of a task: every body position the design space allows [16.1].

Slot 0 is the root; the other slots are all paths (c_1, ..., c_d) with c_1 <= root children,
c_k <= max_children and d <= max_depth - 1, ordered breadth-first by path. Each world's design is
a subset of active slots. Everything here is static per task, on the host (numpy), and is copied
to the device once by the design state.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from .tasks import TaskSpec, get_task


@dataclass(frozen=True, eq=False)
class SlotTree:
  """Static per-slot tables of one task. S = number of slots = the task's body limit.

  Attributes:
    paths: S tuples of 1-based sibling ranks from the root (root: ()).
    names: S body names of the spec's naming rule [4.4] ("0", "1", "21", ...).
    parent: [S] int64, parent slot (-1 for the root).
    depth: [S] int64.
    rank: [S] int64, 1-based rank among siblings (0 for the root).
    path_index: [S] int64, TopoPE index sum_k c_k B^(k-1) [4.5].
    children: [S, C] int64, child slot of rank r+1 in column r, -1 where absent (C = max fan-out).
    ancestor1: [S] int64, the depth-1 ancestor slot (itself at depth 1, 0 for the root).
    initial_slots: [n0] int64, the slot of each initial body, in the initial creation order.
  """

  spec: TaskSpec
  paths: tuple[tuple[int, ...], ...]
  names: tuple[str, ...]
  parent: np.ndarray
  depth: np.ndarray
  rank: np.ndarray
  path_index: np.ndarray
  children: np.ndarray
  ancestor1: np.ndarray
  initial_slots: np.ndarray

  @property
  def num_slots(self) -> int:
    return len(self.paths)

  @property
  def max_fanout(self) -> int:
    return self.children.shape[1]


def body_name(path: tuple[int, ...]) -> str:
  """The spec's name of the body at `path`: ranks written deepest first, root "0" [4.4]."""
  return "".join(str(c) for c in reversed(path)) if path else "0"


@cache
def slot_tree(task: str | TaskSpec) -> SlotTree:
  """Build (once per task) the slot tree of `task` (a name or a spec)."""
  spec = get_task(task) if isinstance(task, str) else task
  paths: list[tuple[int, ...]] = [()]
  level = [()]
  for d in range(1, spec.max_depth):
    fan = spec.root_children if d == 1 else spec.max_children
    level = [p + (c,) for p in level for c in range(1, fan + 1)]
    paths.extend(level)
  if len(paths) != spec.body_limit:
    raise ValueError(f"{spec.name}: full tree has {len(paths)} slots, spec body_limit is {spec.body_limit}")
  slot_of = {p: i for i, p in enumerate(paths)}
  num = len(paths)
  fanout = max(spec.root_children, spec.max_children)
  parent = np.array([slot_of[p[:-1]] if p else -1 for p in paths], dtype=np.int64)
  depth = np.array([len(p) for p in paths], dtype=np.int64)
  rank = np.array([p[-1] if p else 0 for p in paths], dtype=np.int64)
  base = spec.topo_index_base
  path_index = np.array([sum(c * base**k for k, c in enumerate(p)) for p in paths], dtype=np.int64)
  children = np.full((num, fanout), -1, dtype=np.int64)
  for i, p in enumerate(paths):
    if p:
      children[parent[i], p[-1] - 1] = i
  ancestor1 = np.array([slot_of[p[:1]] for p in paths], dtype=np.int64)
  # initial bodies: depth-first creation order, each a child of an earlier one
  initial_slots = np.zeros(len(spec.initial), dtype=np.int64)
  used = np.zeros(num, dtype=np.int64)
  for b, limb in enumerate(spec.initial[1:], start=1):
    p_slot = initial_slots[limb.parent]
    initial_slots[b] = children[p_slot, used[p_slot]]
    used[p_slot] += 1
  return SlotTree(
    spec=spec,
    paths=tuple(paths),
    names=tuple(body_name(p) for p in paths),
    parent=parent,
    depth=depth,
    rank=rank,
    path_index=path_index,
    children=children,
    ancestor1=ancestor1,
    initial_slots=initial_slots,
  )
