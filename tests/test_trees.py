"""Topology classes and tree-edit distances of designs [13.2, 13.7]: known values, invariances, zss agreement."""

import numpy as np
import pytest
import torch

from gecode_warp import DesignSpace
from gecode_warp.morphogene import trees
from gecode_warp.morphogene.trees import (
  PAIR_CHUNK,
  canonical_code,
  pairwise_tree_edit_distance,
  topology_classes,
  topology_codes,
  tree_edit_distance,
  tree_from_code,
)

LONE_ROOT = "()"
ROOT_AND_LEAF = "(())"
PATH_3 = "((()))"  # root - child - grandchild
STAR_3 = "(()())"  # root with two leaves


def random_codes(task, n, seed):
  space = DesignSpace(task)
  return topology_codes(space, space.random(n, torch.Generator().manual_seed(seed)).slot_active)


def random_tree_code(rng, num_nodes):
  """Canonical code of a random recursive tree of `num_nodes` nodes: node i hangs below a uniform node < i."""
  parent = np.array([-1] + [int(rng.integers(0, node)) for node in range(1, num_nodes)])
  children = np.full((num_nodes, num_nodes), -1, dtype=np.int64)
  for node in range(1, num_nodes):
    row = children[parent[node]]
    row[np.argmax(row < 0)] = node
  return canonical_code(parent, children, np.ones(num_nodes, dtype=bool))


def random_tree_codes():
  """300 codes of random trees of 1-29 nodes: 100 drawn trees, then 200 repeats of them in random order."""
  rng = np.random.default_rng(9)
  pool = [random_tree_code(rng, int(n)) for n in rng.integers(1, 30, 100)]
  return pool + [pool[i] for i in rng.integers(0, len(pool), 200)]


def reference_table(codes):
  """[N, N] int64 distances of `codes` from the Python `tree_edit_distance`, each distinct pair computed once."""
  distinct = sorted(set(codes))
  dist = {(a, b): tree_edit_distance(a, b) for i, a in enumerate(distinct) for b in distinct[i + 1 :]}
  return np.array([[dist.get((min(a, b), max(a, b)), 0) for b in codes] for a in codes], dtype=np.int64)


def grow(space, rows_per_step):
  """One design from the initial one, adding a child to creation-order row r at each step."""
  state = space.initial(1)
  for row in rows_per_step:
    actions = torch.zeros(1, space.num_slots, dtype=torch.int64)
    actions[0, row] = 1
    state = space.apply_topology(state, actions)
  space.check_valid(state)
  return state.slot_active


def permute_siblings(tree, active, rng):
  """The slot mask of `active` with the subtrees under every node put in a random sibling order."""
  out = np.zeros_like(active)
  out[0] = True
  stack = [(0, 0)]  # (source slot, destination slot)
  while stack:
    src, dst = stack.pop()
    kids = [c for c in tree.children[src] if c >= 0 and active[c]]
    for kid, rank in zip(kids, rng.permutation(len(kids)), strict=True):
      out[tree.children[dst, rank]] = True
      stack.append((kid, tree.children[dst, rank]))
  return out


def test_known_codes_and_distances():
  assert tree_edit_distance(STAR_3, STAR_3) == 0
  assert tree_edit_distance(ROOT_AND_LEAF, LONE_ROOT) == tree_edit_distance(LONE_ROOT, ROOT_AND_LEAF) == 1
  # Path vs star, 3 nodes each. With free relabelling, d = |A| + |B| - 2 |M| for the largest mapping M that keeps
  # ancestry and sibling order. Root->root and middle->a leaf fit; the grandchild must go below that leaf (none
  # there) and the other leaf must go outside the middle node's subtree, so |M| = 2 and d = 6 - 4 = 2: delete the
  # grandchild, insert a leaf. d = 1 is impossible, as one insert/delete changes the node count.
  assert tree_edit_distance(PATH_3, STAR_3) == tree_edit_distance(STAR_3, PATH_3) == 2
  assert tree_edit_distance(PATH_3, LONE_ROOT) == 2
  # a root with 3 leaves vs a path of 4: |M| = 2 (root and one leaf), d = 8 - 4 = 4
  assert tree_edit_distance("(()()())", "(((())))") == 4


def test_tree_from_code_round_trip():
  assert tree_from_code(LONE_ROOT) == [-1]
  assert tree_from_code("((())())") == [-1, 0, 1, 0]
  for code in random_codes("crawler", 100, 3):
    parent = np.array(tree_from_code(code))
    children = np.full((len(parent), len(parent)), -1, dtype=np.int64)
    for node in range(1, len(parent)):
      row = children[parent[node]]
      row[np.argmax(row < 0)] = node
    assert canonical_code(parent, children, np.ones(len(parent), dtype=bool)) == code


@pytest.mark.parametrize("code", ["", "(", "())", "()()", "(x)", ")("])
def test_bad_codes_raise(code):
  with pytest.raises(ValueError):
    tree_from_code(code)


def test_canonical_code_checks_the_design():
  tree = DesignSpace("walker-hard").tree
  active = np.zeros(tree.num_slots, dtype=bool)
  with pytest.raises(ValueError, match="root"):
    canonical_code(tree.parent, tree.children, active)
  active[[0, 3]] = True  # slot "11" without its parent "1"
  with pytest.raises(ValueError, match="not connected"):
    canonical_code(tree.parent, tree.children, active)
  active[0] = True
  active[3] = False
  assert canonical_code(tree.parent, tree.children, active) == LONE_ROOT
  with pytest.raises(ValueError, match="exactly one root, got 2"):  # two parentless slots are no tree
    canonical_code(np.array([-1, 0, -1]), np.array([[1, -1], [-1, -1], [-1, -1]]), np.ones(3, dtype=bool))


def test_walker_hard_mirrored_legs_share_a_class():
  space = DesignSpace("walker-hard")
  names = space.tree.names
  two_on_leg1 = grow(space, [1, 1])
  two_on_leg2 = grow(space, [2, 2])
  one_on_each = grow(space, [1, 2])
  deep_on_leg1 = grow(space, [1, 3])  # row 3 is the first added body, "11"
  assert [names[s] for s in torch.nonzero(two_on_leg1[0]).flatten()] == ["0", "1", "2", "11", "21"]
  assert [names[s] for s in torch.nonzero(two_on_leg2[0]).flatten()] == ["0", "1", "2", "12", "22"]
  assert [names[s] for s in torch.nonzero(deep_on_leg1[0]).flatten()] == ["0", "1", "2", "11", "111"]
  batch = torch.cat([two_on_leg1, two_on_leg2, one_on_each, deep_on_leg1, two_on_leg2])
  assert topology_classes(space, batch).tolist() == [0, 0, 1, 2, 0]
  codes = topology_codes(space, batch)
  assert codes[0] == codes[1] == "((()())())"
  assert codes[2] == "((())(()))"
  assert codes[3] == "(((()))())"
  assert tree_edit_distance(codes[0], codes[2]) == 2


@pytest.mark.parametrize("task", ["crawler", "walker-hard"])
def test_classes_are_invariant_to_sibling_order(task):
  space = DesignSpace(task)
  active = space.random(200, torch.Generator().manual_seed(4)).slot_active
  rng = np.random.default_rng(0)
  permuted = torch.as_tensor(np.stack([permute_siblings(space.tree, a, rng) for a in active.numpy()]))
  assert not torch.equal(permuted, active)  # some designs did move
  classes = topology_classes(space, torch.cat([active, permuted]))
  assert torch.equal(classes[:200], classes[200:])
  assert topology_codes(space, permuted) == topology_codes(space, active)


def test_classes_match_codes_on_a_large_batch():
  space = DesignSpace("crawler")
  active = space.random(1000, torch.Generator().manual_seed(5)).slot_active
  classes = topology_classes(space, active)
  codes = topology_codes(space, active)
  assert classes.dtype == torch.int64 and classes.device == active.device and classes.shape == (1000,)
  assert classes[0] == 0 and int(classes.max()) + 1 == len(set(codes))
  first = {}
  for cls, code in zip(classes.tolist(), codes, strict=True):
    assert first.setdefault(code, cls) == cls
  assert len(set(first.values())) == len(first)  # different codes, different classes
  with pytest.raises(ValueError, match="shape"):
    topology_classes(space, active[:, :-1])


def test_metric_properties():
  codes = random_codes("crawler", 50, 6)
  dist = pairwise_tree_edit_distance(codes)
  assert dist.shape == (50, 50) and dist.dtype == np.int64
  assert np.array_equal(dist, dist.T) and not np.diagonal(dist).any()
  for a, code_a in enumerate(codes):
    for b, code_b in enumerate(codes):
      assert tree_edit_distance(code_a, code_b) == tree_edit_distance(code_b, code_a) == dist[a, b]
  same = np.array([[a == b for b in codes] for a in codes])
  assert np.array_equal(dist == 0, same)
  assert (dist[:, None, :] <= dist[:, :, None] + dist[None, :, :]).all()  # d(i, k) <= d(i, j) + d(j, k)
  size = np.array([len(tree_from_code(c)) for c in codes])
  assert (dist >= np.abs(size[:, None] - size[None, :])).all()
  assert (dist <= size[:, None] + size[None, :] - 2).all()  # keep the roots, rebuild the rest
  assert not ((dist - size[:, None] - size[None, :]) % 2).any()  # each edit changes the node count by 1


def test_pairwise_repeats_and_edge_cases():
  assert pairwise_tree_edit_distance([]).shape == (0, 0)
  assert pairwise_tree_edit_distance([]).dtype == np.int64
  assert pairwise_tree_edit_distance([PATH_3]).tolist() == [[0]]
  assert pairwise_tree_edit_distance([STAR_3] * 3).tolist() == [[0] * 3] * 3
  assert pairwise_tree_edit_distance([LONE_ROOT, ROOT_AND_LEAF]).tolist() == [[0, 1], [1, 0]]
  dist = pairwise_tree_edit_distance([STAR_3, LONE_ROOT, STAR_3, PATH_3])
  assert dist.tolist() == [[0, 2, 0, 2], [2, 0, 2, 2], [0, 2, 0, 2], [2, 2, 2, 0]]


def test_kernel_matches_python_on_random_trees():
  codes = random_tree_codes()
  sizes = [len(tree_from_code(c)) for c in codes]
  assert min(sizes) == 1 and max(sizes) == 29
  assert len(set(codes)) == 91  # the pool itself repeats a few small trees
  dist = pairwise_tree_edit_distance(codes)
  assert dist.shape == (300, 300) and dist.dtype == np.int64
  assert np.array_equal(dist, reference_table(codes))
  assert dist.max() == 28 and np.count_nonzero(dist == 0) == 1376  # 300 on the diagonal, the rest repeats
  assert np.array_equal(dist == 0, np.array([[a == b for b in codes] for a in codes]))


def test_kernel_chunks_agree(monkeypatch):
  codes = random_tree_codes()
  expected = pairwise_tree_edit_distance(codes)
  num_pairs = len(set(codes)) * (len(set(codes)) - 1) // 2
  assert num_pairs == 4095 and num_pairs < PAIR_CHUNK
  # 4 full launches and a partial one of 95 pairs
  assert np.array_equal(pairwise_tree_edit_distance(codes, chunk=1000), expected)
  monkeypatch.setattr(trees, "SCRATCH_BYTES", 1)  # the scratch cap wins over `chunk`: one pair per launch
  few = codes[:40]
  assert np.array_equal(pairwise_tree_edit_distance(few), expected[:40, :40])
  with pytest.raises(ValueError, match="chunk"):
    pairwise_tree_edit_distance(codes, chunk=0)


def test_kernel_scratch_is_sized_by_pairs_and_bytes(monkeypatch):
  """4 distinct trees of at most 3 nodes make 6 pairs, each with [3, 3] + [4, 4] int32 = 100 bytes of DP scratch.
  The scratch holds min(chunk, pairs, SCRATCH_BYTES // 100) pairs: 6 by default (not `chunk`'s 16384), 4 under a
  400-byte cap (launches of 4 and 2 pairs), 1 under `chunk=1` (6 launches); the table is the same each time."""
  launches, scratch = [], []
  launch, empty = trees.wp.launch, trees.wp.empty

  def record_launch(kernel, dim, **kwargs):
    launches.append(dim)
    return launch(kernel, dim=dim, **kwargs)

  def record_empty(shape, **kwargs):
    scratch.append(tuple(shape) if isinstance(shape, tuple) else (shape,))
    return empty(shape, **kwargs)

  monkeypatch.setattr(trees.wp, "launch", record_launch)
  monkeypatch.setattr(trees.wp, "empty", record_empty)
  codes = [PATH_3, STAR_3, LONE_ROOT, ROOT_AND_LEAF]
  expected = reference_table(codes)
  for cap, chunk, size, dims in [(2**27, PAIR_CHUNK, 6, [6]), (400, PAIR_CHUNK, 4, [4, 2]), (2**27, 1, 1, [1] * 6)]:
    launches.clear()
    scratch.clear()
    monkeypatch.setattr(trees, "SCRATCH_BYTES", cap)
    assert np.array_equal(pairwise_tree_edit_distance(codes, chunk=chunk), expected)
    assert scratch == [(size, 3, 3), (size, 4, 4), (6,)]
    assert launches == dims


def test_kernel_on_trees_of_40_nodes():
  path, star = "(" * 40 + ")" * 40, "(" + "()" * 39 + ")"
  codes = [path, star, LONE_ROOT, path, PATH_3]
  dist = pairwise_tree_edit_distance(codes, chunk=2)
  assert np.array_equal(dist, reference_table(codes))
  assert dist[0, 1] == 2 * 38 and dist[0, 2] == 39  # star: keep root and one leaf; lone root: delete 39 nodes


@pytest.mark.parametrize("task", ["crawler", "walker-hard"])
def test_agrees_with_zss(task):
  zss = pytest.importorskip("zss")

  def zss_tree(code):
    nodes = [zss.Node("a") for _ in tree_from_code(code)]
    for node, parent in enumerate(tree_from_code(code)):
      if parent >= 0:
        nodes[parent].addkid(nodes[node])
    return nodes[0]

  codes = random_codes(task, 400, 7)
  assert len(set(codes)) > 50
  for code_a, code_b in zip(codes[:200], codes[200:], strict=True):
    expected = zss.distance(
      zss_tree(code_a),
      zss_tree(code_b),
      zss.Node.get_children,
      insert_cost=lambda node: 1,
      remove_cost=lambda node: 1,
      update_cost=lambda a, b: 0,
    )
    assert tree_edit_distance(code_a, code_b) == expected, (code_a, code_b)
