"""Rooted unordered design trees: isomorphism classes and tree-edit distances for the RAE [13.2, 13.7].

A design's topology is its set of active slots, a rooted tree over the task's slot tree. Two designs
share a topology class iff their rooted *unordered* trees are isomorphic; the class is named by an
AHU canonical code: a node is "(" + its children's codes sorted + ")", so a lone root is "()" and a
root with two leaves "(()())". The code also fixes a canonical child order (children in sorted-code
order), and the tree-edit distance is the unit-cost insert/delete Zhang-Shasha distance between the
two trees in that order (nodes are unlabelled, so relabelling is free). That is a metric on the
topology classes and an upper bound on the (NP-hard) unordered edit distance.

Everything here runs on the host; codes are cached per slot pattern and distances per code pair.
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
  from ..design import DesignSpace
  from ..slots import SlotTree


def canonical_code(parent: np.ndarray, children: np.ndarray, active: np.ndarray) -> str:
  """AHU canonical code of the rooted unordered tree of the active slots.

  Args:
    parent: [S] int64 parent slot of each slot, -1 for the root.
    children: [S, C] int64 child slots of each slot, -1 where absent.
    active: [S] bool, the slots of the design: the root and a connected subtree below it.

  Returns:
    The code, e.g. "()" for a lone root or "((())())" for a root with a leaf and a 1-leaf branch.

  Raises:
    ValueError: on mismatched shapes, no unique root, an inactive root or an active slot that the
      active slots do not connect to the root.
  """
  active = np.asarray(active, dtype=bool)
  num = len(parent)
  if active.shape != (num,) or children.shape[0] != num:
    raise ValueError(f"parent [{num}], children {list(children.shape)} and active {list(active.shape)} disagree")
  roots = np.flatnonzero(parent < 0)
  if len(roots) != 1:
    raise ValueError(f"the slot tree needs exactly one root, got {len(roots)}")
  if not active[roots[0]]:
    raise ValueError("the root slot is inactive")
  kids = [[int(c) for c in row if c >= 0 and active[c]] for row in children]
  reached = 0

  def code(slot: int) -> str:
    nonlocal reached
    reached += 1
    return "(" + "".join(sorted(code(c) for c in kids[slot])) + ")"

  result = code(int(roots[0]))
  if reached != int(active.sum()):
    raise ValueError(f"{int(active.sum()) - reached} active slots are not connected to the root")
  return result


@lru_cache(maxsize=2**16)
def _pattern_code(tree: SlotTree, pattern: bytes) -> str:
  """Canonical code of one slot pattern (`pattern`: the [S] bool active mask as bytes) of `tree`."""
  return canonical_code(tree.parent, tree.children, np.frombuffer(pattern, dtype=bool))


def _unique_codes(space: DesignSpace, slot_active: torch.Tensor) -> tuple[list[str], np.ndarray, np.ndarray]:
  """Codes of the distinct slot patterns of `slot_active` ([N, S] bool).

  Returns:
    (codes of the K distinct patterns, [K] first world of each pattern, [N] pattern of each world).
  """
  if slot_active.dim() != 2 or slot_active.shape[1] != space.num_slots:
    raise ValueError(f"slot_active must have shape [N, {space.num_slots}], got {list(slot_active.shape)}")
  active = slot_active.detach().to("cpu", torch.bool).numpy()
  patterns, first, inverse = np.unique(active, axis=0, return_index=True, return_inverse=True)
  codes = [_pattern_code(space.tree, row.tobytes()) for row in patterns]
  return codes, first, inverse.reshape(-1)


def topology_codes(space: DesignSpace, slot_active: torch.Tensor) -> list[str]:
  """The canonical code of every design of `slot_active` ([N, S] bool, any device)."""
  codes, _, inverse = _unique_codes(space, slot_active)
  return [codes[k] for k in inverse]


def topology_classes(space: DesignSpace, slot_active: torch.Tensor) -> torch.Tensor:
  """[N] int64 topology class ids on `slot_active`'s device: equal iff the designs' trees are isomorphic.

  Ids are 0, 1, ... in the order in which each class first appears in the batch.
  """
  codes, first, inverse = _unique_codes(space, slot_active)
  class_of_code: dict[str, int] = {}
  class_of_pattern = np.empty(len(codes), dtype=np.int64)
  for k in np.argsort(first):
    class_of_pattern[k] = class_of_code.setdefault(codes[k], len(class_of_code))
  return torch.as_tensor(class_of_pattern[inverse], device=slot_active.device)


@lru_cache(maxsize=2**16)
def _parse(code: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
  """Parse a code: (preorder parent of each node, postorder leftmost-leaf index of each node).

  A node's leftmost leaf is the first node closed inside it, so it is the number of nodes closed
  before the node opens.
  """
  parent: list[int] = []
  leftmost: list[int] = []
  stack: list[tuple[int, int]] = []  # (preorder index, nodes closed before it opened)
  closed = 0
  for i, char in enumerate(code):
    if char == "(":
      if not stack and parent:
        raise ValueError(f"code {code!r} has more than one root (at {i})")
      parent.append(stack[-1][0] if stack else -1)
      stack.append((len(parent) - 1, closed))
    elif char == ")" and stack:
      leftmost.append(stack.pop()[1])
      closed += 1
    else:
      raise ValueError(f"code {code!r}: unexpected {char!r} at {i}")
  if not parent or stack:
    raise ValueError(f"code {code!r} is empty or unbalanced")
  return tuple(parent), tuple(leftmost)


def tree_from_code(code: str) -> list[int]:
  """The tree of `code` as a parent list in preorder (node 0 is the root, parent -1), children in code order."""
  return list(_parse(code)[0])


def _keyroots(leftmost: tuple[int, ...]) -> list[int]:
  """Zhang-Shasha keyroots: the root and every node that has a left sibling, in postorder."""
  seen: set[int] = set()
  roots = []
  for i in range(len(leftmost) - 1, -1, -1):
    if leftmost[i] not in seen:
      seen.add(leftmost[i])
      roots.append(i)
  return roots[::-1]


@lru_cache(maxsize=2**18)
def tree_edit_distance(code_a: str, code_b: str) -> int:
  """Unit-cost insert/delete edit distance between the trees of two codes, children in code order.

  Zhang-Shasha ordered tree edit distance with insert = delete = 1 and relabel = 0 (unlabelled
  nodes). On canonical codes it is a metric on topology classes: 0 iff the trees are isomorphic.
  """
  la, lb = _parse(code_a)[1], _parse(code_b)[1]
  tree_dist = [[0] * len(lb) for _ in la]
  keyroots_b = _keyroots(lb)
  for i in _keyroots(la):
    li = la[i]
    for j in keyroots_b:
      lj = lb[j]
      # forest distances: row a holds a-node forests la[i]..la[i]+a-1, column b likewise; 0 = empty
      rows, cols = i - li + 2, j - lj + 2
      forest = [list(range(cols))] + [[a] + [0] * (cols - 1) for a in range(1, rows)]
      for a in range(1, rows):
        x = li + a - 1
        lx, row, above = la[x], forest[a], forest[a - 1]
        for b in range(1, cols):
          y = lj + b - 1
          ly = lb[y]
          if lx == li and ly == lj:  # both forests are whole trees: match their roots for free
            d = min(above[b] + 1, row[b - 1] + 1, above[b - 1])
            tree_dist[x][y] = d
          else:
            d = min(above[b] + 1, row[b - 1] + 1, forest[lx - li][ly - lj] + tree_dist[x][y])
          row[b] = d
  return tree_dist[-1][-1]


def pairwise_tree_edit_distance(codes: list[str]) -> np.ndarray:
  """[N, N] int64 tree-edit distances between all pairs of `codes` (symmetric, 0 on the diagonal).

  Each distinct pair of distinct codes is computed once, through `tree_edit_distance`'s cache.
  """
  position: dict[str, int] = {}
  index = np.array([position.setdefault(c, len(position)) for c in codes], dtype=np.int64)
  distinct = list(position)
  table = np.zeros((len(distinct), len(distinct)), dtype=np.int64)
  for a in range(len(distinct)):
    for b in range(a + 1, len(distinct)):
      table[a, b] = table[b, a] = tree_edit_distance(distinct[a], distinct[b])
  return table[np.ix_(index, index)]
