"""Unit-cost insert/delete Zhang-Shasha tree-edit distances between pairs of ordered trees, one thread per pair.

The kernel mirrors `gecode_warp.morphogene.trees.tree_edit_distance`: insert = delete = 1, relabel = 0. Each tree
is given by the postorder leftmost-leaf index of its nodes and its keyroots (ascending postorder indices), both
padded to a common width. Warp has no dynamic local arrays, so each thread keeps its subtree-distance and forest
DP tables in global scratch; the host launches the pairs in chunks so the scratch stays bounded.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def zhang_shasha(
  pair_a: wp.array[int],
  pair_b: wp.array[int],
  offset: int,
  leftmost: wp.array2d[int],
  num_nodes: wp.array[int],
  keyroots: wp.array2d[int],
  num_keyroots: wp.array[int],
  tree_dist: wp.array3d[int],
  forest: wp.array3d[int],
  # Out:
  distance_out: wp.array[int],
):
  """Launch dim C (the chunk): thread s computes pair p = offset + s, between trees pair_a[p] and pair_b[p].

  `pair_a`, `pair_b`, `distance_out`: [P] int32 over all pairs. Tree t has `num_nodes[t]` nodes with postorder
  leftmost leaves `leftmost[t, :num_nodes[t]]` and keyroots `keyroots[t, :num_keyroots[t]]` (`leftmost`,
  `keyroots` [T, maxn] int32, padding unread). Scratch of thread s: `tree_dist[s]` [maxn, maxn] (tree_dist[s, x, y]
  = distance between the subtrees of node x of a and node y of b) and `forest[s]` [maxn + 1, maxn + 1] (forest
  distances of the current keyroot pair, row / column 0 = the empty forest), int32 of shapes [C, maxn, maxn] and
  [C, maxn + 1, maxn + 1]; every entry read was written earlier by the same thread, so they need no zeroing."""
  s = wp.tid()
  p = offset + s
  ta = pair_a[p]
  tb = pair_b[p]
  for ki in range(num_keyroots[ta]):
    i = keyroots[ta, ki]
    li = leftmost[ta, i]
    for kj in range(num_keyroots[tb]):
      j = keyroots[tb, kj]
      lj = leftmost[tb, j]
      rows = i - li + 2
      cols = j - lj + 2
      for b in range(cols):
        forest[s, 0, b] = b
      for a in range(1, rows):
        forest[s, a, 0] = a
        x = li + a - 1
        lx = leftmost[ta, x]
        for b in range(1, cols):
          y = lj + b - 1
          ly = leftmost[tb, y]
          d = wp.min(forest[s, a - 1, b], forest[s, a, b - 1]) + 1
          if lx == li and ly == lj:  # both forests are whole trees: match their roots for free
            d = wp.min(d, forest[s, a - 1, b - 1])
            tree_dist[s, x, y] = d
          else:
            d = wp.min(d, forest[s, lx - li, ly - lj] + tree_dist[s, x, y])
          forest[s, a, b] = d
  distance_out[p] = tree_dist[s, num_nodes[ta] - 1, num_nodes[tb] - 1]
