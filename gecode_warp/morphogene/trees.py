"""Rooted unordered design trees: isomorphism classes and tree-edit distances for the RAE [13.2, 13.7].

A design's topology is its set of active slots, a rooted tree over the task's slot tree. Two designs
share a topology class iff their rooted *unordered* trees are isomorphic; the class is named by an
AHU canonical code: a node is "(" + its children's codes sorted + ")", so a lone root is "()" and a
root with two leaves "(()())". The code also fixes a canonical child order (children in sorted-code
order), and the tree-edit distance is the unit-cost insert/delete Zhang-Shasha distance between the
two trees in that order (nodes are unlabelled, so relabelling is free). That is a metric on the
topology classes and an upper bound on the (NP-hard) unordered edit distance.

Codes are computed on the host and cached per slot pattern. `tree_edit_distance` is the pure-Python reference;
`pairwise_tree_edit_distance` computes whole tables with the same recursion in a Warp kernel, one thread per pair,
on the host CPU by default.
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ..kernels import tree_edit

if TYPE_CHECKING:
  from ..design import DesignSpace
  from ..slots import SlotTree

PAIR_CHUNK = 16384
"""Most pairs per launch of `pairwise_tree_edit_distance`'s kernel."""
SCRATCH_BYTES = 2**27
"""Most bytes of per-pair DP scratch per launch: chunks shrink below `PAIR_CHUNK` for trees of over 31 nodes."""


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


def pairwise_tree_edit_distance(codes: list[str], device: wp.DeviceLike = "cpu", chunk: int = PAIR_CHUNK) -> np.ndarray:
  """[N, N] int64 tree-edit distances between all pairs of `codes` (symmetric, 0 on the diagonal).

  Each distinct unordered pair of distinct codes is computed once by the `zhang_shasha` Warp kernel on `device`, at
  most `chunk` pairs per launch (fewer where the scratch would exceed `SCRATCH_BYTES`); the values equal
  `tree_edit_distance`'s. `device` is a Warp device; the table is returned on the host either way.
  """
  if chunk < 1:
    raise ValueError(f"chunk must be >= 1 pairs, got {chunk}")
  position: dict[str, int] = {}
  index = np.array([position.setdefault(c, len(position)) for c in codes], dtype=np.int64)
  distinct = list(position)
  table = np.zeros((len(distinct), len(distinct)), dtype=np.int64)
  pair_a, pair_b = np.triu_indices(len(distinct), 1)
  if len(pair_a):
    table[pair_a, pair_b] = table[pair_b, pair_a] = _pair_distances(distinct, pair_a, pair_b, device, chunk)
  return table[np.ix_(index, index)]


def _pair_distances(
  codes: list[str], pair_a: np.ndarray, pair_b: np.ndarray, device: wp.DeviceLike, chunk: int
) -> np.ndarray:
  """[P] int32 distances between codes[pair_a[p]] and codes[pair_b[p]] (`pair_a`, `pair_b`: [P] int64, P >= 1)."""
  leftmosts = [_parse(c)[1] for c in codes]
  width = max(map(len, leftmosts))
  leftmost = np.zeros((len(codes), width), dtype=np.int32)
  keyroots = np.zeros((len(codes), width), dtype=np.int32)
  num_keyroots = np.zeros(len(codes), dtype=np.int32)
  for t, lm in enumerate(leftmosts):
    roots = _keyroots(lm)
    leftmost[t, : len(lm)] = lm
    keyroots[t, : len(roots)] = roots
    num_keyroots[t] = len(roots)
  num_pairs = len(pair_a)
  size = max(1, min(chunk, num_pairs, SCRATCH_BYTES // (4 * (width**2 + (width + 1) ** 2))))
  ints = lambda a: wp.array(np.asarray(a, dtype=np.int32), dtype=int, device=device)  # noqa: E731
  pairs = [ints(pair_a), ints(pair_b)]
  trees = [ints(leftmost), ints([len(lm) for lm in leftmosts]), ints(keyroots), ints(num_keyroots)]
  scratch = [
    wp.empty(shape, dtype=int, device=device) for shape in [(size, width, width), (size, width + 1, width + 1)]
  ]
  out = wp.empty(num_pairs, dtype=int, device=device)
  for start in range(0, num_pairs, size):
    dim = min(size, num_pairs - start)
    wp.launch(tree_edit.zhang_shasha, dim=dim, inputs=[*pairs, start, *trees, *scratch], outputs=[out], device=device)
  return out.numpy()
