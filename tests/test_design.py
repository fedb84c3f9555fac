"""Design semantics [4, 5, 15.1, 15.3]: golden values, permissions, renaming, random validity."""

import math

import pytest
import torch

from gecode_warp import TASK_NAMES, DesignSpace
from gecode_warp.geometry import body_geometry

ALWAYS_ADD = {  # bodies after topology steps 1..5 under always-add, reachable count, max path index
  "crawler": ([9, 17, 25, 29, 29], 29, 64),
  "terraincrosser": ([3, 5, 8, 11, 13], 13, 57),
  "glider-regular": ([5, 5, 5, 5, 5], 5, 7),
  "glider-medium": ([5, 7, 7, 7, 7], 7, 12),
  "glider-hard": ([5, 7, 9, 9, 9], 9, 17),
  "walker-regular": ([5, 7, 7, 7, 7], 7, 32),
  "walker-medium": ([5, 9, 13, 15, 15], 15, 62),
  "walker-hard": ([5, 9, 15, 21, 25], 25, 87),
}


def rows(space, state, world=0):
  slot_of_row, valid = space.limb_rows(state)
  slots = slot_of_row[world][valid[world]]
  return [space.tree.names[s] for s in slots.tolist()], space.path_index[slots].tolist()


def actions(space, n, **row_class):
  a = torch.zeros(n, space.num_slots, dtype=torch.int64)
  for row, cls in row_class.items():
    a[:, int(row[1:])] = cls
  return a


def test_golden_initial_latents():
  crawler = DesignSpace("crawler")
  lat = crawler.initial(1).latent[0, crawler.tree.initial_slots]
  expected = torch.tensor(
    [
      [0, 0, 0, 0, 0],
      [0.590334, 0.590334, -0.204539, 0.281966, -1],
      [-0.590334, 0.590334, -0.204539, 0.281966, -1],
      [-0.590334, -0.590334, -0.204539, 0.281966, -1],
      [0.590334, -0.590334, -0.204539, 0.281966, -1],
    ],
    dtype=torch.float64,
  )
  torch.testing.assert_close(lat, expected, atol=1e-6, rtol=0)
  for name, legs in (("cheetah", 1), ("walker-hard", 2), ("glider-regular", 2)):
    space = DesignSpace(name)
    lat = space.initial(1).latent[0, space.tree.initial_slots]
    root = torch.tensor([0, -0.261980, 0, -0.128188, -0.128188], dtype=torch.float64)
    leg = torch.tensor([0, -0.712867, -0.033522, -0.128188, -1], dtype=torch.float64)
    torch.testing.assert_close(lat, torch.stack([root] + [leg] * legs), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
  "name,indices,depths",
  [("crawler", [0, 1, 2, 3, 4], [0, 1, 1, 1, 1]), ("cheetah", [0, 1], [0, 1]), ("walker-hard", [0, 1, 2], [0, 1, 1])],
)
def test_initial_rows(name, indices, depths):
  space = DesignSpace(name)
  state = space.initial(3)
  slot_of_row, valid = space.limb_rows(state)
  assert valid.sum(1).tolist() == [len(indices)] * 3
  assert space.path_index[slot_of_row[0, : len(indices)]].tolist() == indices
  assert space.depth[slot_of_row[0, : len(indices)]].tolist() == depths


def test_walker_hard_renaming_golden():
  space = DesignSpace("walker-hard")
  state = space.initial(1)
  state = space.apply_topology(state, actions(space, 1, r1=1, r2=1))
  assert rows(space, state)[0] == ["0", "1", "2", "11", "12"]
  state = space.apply_topology(state, actions(space, 1, r1=1))
  assert rows(space, state)[0] == ["0", "1", "2", "11", "12", "21"]
  state = space.apply_topology(state, actions(space, 1, r3=2))
  assert rows(space, state) == (["0", "1", "2", "12", "11"], [0, 1, 2, 7, 6])
  state = space.apply_topology(state, actions(space, 1, r1=1, r2=1, r3=1, r4=1))
  assert rows(space, state) == (["0", "1", "2", "12", "11", "21", "22", "112", "111"], [0, 1, 2, 7, 6, 11, 12, 32, 31])
  space.check_valid(state)


def test_crawler_cloning_bones():
  space = DesignSpace("crawler")
  state = space.apply_topology(space.initial(1), actions(space, 1, r1=1))
  names, _ = rows(space, state)
  assert names == ["0", "1", "2", "3", "4", "11"]
  state = space.apply_topology(state, actions(space, 1, r1=1, r5=1))
  names, _ = rows(space, state)
  assert names == ["0", "1", "2", "3", "4", "11", "21", "111"]
  attrs = space.decode(state)
  geom = body_geometry(space, state.slot_active, attrs)
  slot = {n: i for i, n in enumerate(space.tree.names)}
  bones = {
    "1": ((0, 0, 0), (0.4, 0.4, 0)),
    "11": ((0.4, 0.4, 0), (0.8, 0.8, 0)),
    "21": ((0.4, 0.4, 0), (0.8, 0.8, 0)),
    "111": ((0.8, 0.8, 0), (1.2, 1.2, 0)),
  }
  for name, (start, end) in bones.items():
    s = slot[name]
    bone_start = geom.bone_end[0, space.parent[s]]
    torch.testing.assert_close(bone_start, torch.tensor(start, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(geom.bone_end[0, s], torch.tensor(end, dtype=torch.float64), atol=1e-9, rtol=0)
    assert attrs.gear[0, s].item() == pytest.approx(150.0)
    assert attrs.radius[0, s].item() == pytest.approx(0.08)
    assert attrs.ext_start[0, s].item() == pytest.approx(0.0, abs=1e-12)


def test_absent_slots_add_no_offset():
  """[3.2, 16.2] o_b is 0 where slot b is absent: an absent slot's bone ends where its parent's does, and the body of
  an absent child of an absent parent sits at that parent's frame (body_pos 0). Crawler leg 1 ends at (0.4, 0.4, 0)
  [7.1]; slots "11" and "111" are absent in the initial design."""
  space = DesignSpace("crawler")
  state = space.initial(2)
  geom = body_geometry(space, state.slot_active, space.decode(state))
  slot = {n: i for i, n in enumerate(space.tree.names)}
  leg_end = torch.tensor([[0.4, 0.4, 0.0]] * 2, dtype=torch.float64)
  for name in ("11", "111"):
    assert not state.slot_active[:, slot[name]].any()
    torch.testing.assert_close(geom.bone_end[:, slot[name]], leg_end, atol=1e-12, rtol=0)
  torch.testing.assert_close(geom.body_pos[:, slot["11"]], leg_end, atol=1e-12, rtol=0)
  assert (geom.body_pos[:, slot["111"]] == 0).all()


def test_geometry_masses_use_the_tasks_density():
  """Spec [3.3]: MuJoCo's capsule mass with the task's density, Crawler's 5.0 (spec: robot geom defaults, density 5.0):
  m = 5 pi r^2 (2 h + 4 r / 3) for radius r and half-length h; the root sphere (h = 0) 5 * 4/3 pi r^3."""
  space = DesignSpace("crawler")
  state = space.random(8, torch.Generator().manual_seed(4))
  geom = body_geometry(space, state.slot_active, space.decode(state))
  r, h = geom.geom_size[..., 0], geom.geom_size[..., 1]
  expected = 5.0 * math.pi * r**2 * (2.0 * h + 4.0 * r / 3.0)
  p = state.slot_active
  torch.testing.assert_close(geom.mass[p], expected[p], rtol=1e-9, atol=0)


def test_root_frames_per_family():
  """[6.4, 7.1-7.3] the 3D root frame and the Swimmer root frame are at the origin, the planar torso frame at
  (0, 0, 1.25); the 3D root's offset latents move but the offset stays ignored (e_0 = s_0), so the legs still attach
  at the sphere centre."""
  for task, root in (("crawler", 0.0), ("swimmer", 0.0), ("cheetah", 1.25)):
    space = DesignSpace(task)
    state = space.initial(1)
    geom = body_geometry(space, state.slot_active, space.decode(state))
    torch.testing.assert_close(geom.body_pos[0, 0], torch.tensor([0.0, 0.0, root], dtype=torch.float64))
  space = DesignSpace("crawler")
  delta = torch.zeros(1, space.num_slots, 5, dtype=torch.float64)
  delta[0, 0, :2] = 0.7
  state = space.apply_attributes(space.initial(1), delta)
  assert (state.latent[0, 0, :2] != space.initial(1).latent[0, 0, :2]).all()
  geom = body_geometry(space, state.slot_active, space.decode(state))
  assert (geom.body_pos[0, 1:5] == 0).all()


def test_latent_round_trip_and_fold():
  space = DesignSpace("crawler")
  values = space.lower + torch.rand(7, space.num_slots, 5, dtype=torch.float64) * (space.upper - space.lower)
  back = space.decode_values(space.encode(values))
  torch.testing.assert_close(back[..., 1:, :], values[..., 1:, :], atol=1e-12, rtol=0)
  state = space.initial(1)
  leaf = int(space.tree.initial_slots[1])
  state.latent[0, leaf, 0] = 0.8
  delta = torch.zeros(1, space.num_slots, 5, dtype=torch.float64)
  delta[0, 1, 0] = 0.4
  assert space.apply_attributes(state, delta).latent[0, leaf, 0].item() == pytest.approx(0.8, abs=1e-12)


def test_attribute_pads_and_frozen_root():
  space = DesignSpace("crawler")
  state = space.initial(2)
  delta = torch.full((2, space.num_slots, 5), 0.3, dtype=torch.float64)
  after = space.apply_attributes(state, delta, worlds=torch.tensor([True, False]))
  assert after.latent[0, 0, 2:].tolist() == [0, 0, 0]  # 3D root pads stay 0
  assert after.latent[0, 0, 0].item() == pytest.approx(0.3)  # the dead root offset still moves
  torch.testing.assert_close(after.latent[1], state.latent[1])  # masked world unchanged
  planar = DesignSpace("cheetah")
  from gecode_warp.tasks import paper_variant

  frozen = DesignSpace(paper_variant(planar.spec))
  delta = torch.full((1, planar.num_slots, 5), 0.3, dtype=torch.float64)
  assert planar.apply_attributes(planar.initial(1), delta).latent[0, 0, 1] != planar.initial_latent[0, 1]
  assert (
    frozen.apply_attributes(frozen.initial(1), delta).latent[0, 0, :2].tolist() == frozen.initial_latent[0, :2].tolist()
  )


def test_zero_offset_gets_epsilon():
  space = DesignSpace("walker-hard")
  state = space.initial(1)
  leg = int(space.tree.initial_slots[1])
  state.latent[0, leg, :2] = 0.0
  attrs = space.decode(state)
  assert attrs.offset[0, leg].tolist() == [1e-8, 0.0, 0.0]


def test_permissions():
  space = DesignSpace("walker-hard")  # max_depth 4: depths 1-2 add, depth >= 2 leaves remove
  state = space.initial(1)
  before = state.slot_active.clone()
  state = space.apply_topology(state, actions(space, 1, r0=1, r1=2, r2=2))  # root add, depth-1 removes: ignored
  assert torch.equal(state.slot_active, before)
  for _ in range(3):  # grow to depth 3, then ask everything to add
    state = space.apply_topology(state, torch.ones(1, space.num_slots, dtype=torch.int64))
  assert space.depth[state.slot_active[0]].max().item() == 3
  assert space.num_children(state.slot_active).max().item() <= 3
  # remove everywhere: exactly the leaves at depth >= 2 go; parents and depth-1 limbs stay
  leaves = state.slot_active & (space.num_children(state.slot_active) == 0) & (space.depth >= 2)
  state2 = space.apply_topology(state, torch.full((1, space.num_slots), 2, dtype=torch.int64))
  assert int(state2.slot_active.sum()) == int(state.slot_active.sum()) - int(leaves.sum())
  assert int(leaves.sum()) > 0 and (space.depth[state.slot_active[0] & ~leaves[0]] <= 2).all()


@pytest.mark.parametrize("name", sorted(ALWAYS_ADD))
def test_body_counts_always_add_and_reachable(name):
  space = DesignSpace(name)
  counts, reachable, max_index = ALWAYS_ADD[name]
  state = space.initial(1)
  seen = []
  for _ in range(5):
    state = space.apply_topology(state, torch.ones(1, space.num_slots, dtype=torch.int64))
    seen.append(int(state.slot_active.sum()))
  assert seen == counts
  g = torch.Generator().manual_seed(1)
  state = space.initial(20000)
  for _ in range(5):  # mostly add, some remove: explores every reachable slot
    p = torch.rand(20000, space.num_slots, generator=g)
    state = space.apply_topology(state, torch.where(p < 0.8, 1, torch.where(p < 0.9, 2, 0)))
  ever = state.slot_active.any(0)
  assert int(state.slot_active.sum(1).max()) == reachable
  assert int(space.path_index[ever].max()) == max_index


@pytest.mark.parametrize("name", TASK_NAMES)
def test_ten_thousand_random_designs_are_valid(name):
  space = DesignSpace(name)
  g = torch.Generator().manual_seed(0)
  state = space.random(10000, g)
  space.check_valid(state)
  assert int(state.slot_active.sum(1).max()) <= space.spec.body_limit
  attrs = space.decode(state)
  for t in (attrs.offset, attrs.gear, attrs.radius, attrs.ext_start):
    assert torch.isfinite(t).all()
  geom = body_geometry(space, state.slot_active, attrs)
  assert torch.isfinite(geom.mass).all() and (geom.mass[state.slot_active] > 0).all()
  assert (geom.mass[~state.slot_active] == 0).all()
  # creation order lists exactly the active slots, each once, root first
  slot_of_row, valid = space.limb_rows(state)
  assert (slot_of_row[:, 0] == 0).all()
  assert torch.equal(valid.sum(1), state.slot_active.sum(1))
  hits = torch.zeros(state.slot_active.shape, dtype=torch.int64).scatter_add_(1, slot_of_row, valid.long())
  assert torch.equal(hits, state.slot_active.long())


def test_masked_worlds_and_renaming_invariance():
  space = DesignSpace("crawler")
  g = torch.Generator().manual_seed(3)
  state = space.random(64, g)
  acts = torch.randint(0, 3, (64, space.num_slots), generator=g)
  keep = torch.arange(64) % 2 == 0
  after = space.apply_topology(state, acts, worlds=~keep)
  assert torch.equal(after.slot_active[keep], state.slot_active[keep])
  assert torch.equal(after.latent[keep], state.latent[keep])
  # a removal carries the later siblings' subtrees (and their latents) down one rank
  full = space.apply_topology(space.initial(1), actions(space, 1, r1=1))  # "11"
  full = space.apply_topology(full, actions(space, 1, r1=1))  # "21"
  full = space.apply_topology(full, actions(space, 1, r6=1))  # "121" under "21"
  assert rows(space, full)[0] == ["0", "1", "2", "3", "4", "11", "21", "121"]
  full.latent[0, :, 3] = torch.linspace(-0.9, 0.9, space.num_slots, dtype=torch.float64)
  slot = {n: i for i, n in enumerate(space.tree.names)}
  after = space.apply_topology(full, actions(space, 1, r5=2))  # remove "11"
  assert rows(space, after)[0] == ["0", "1", "2", "3", "4", "11", "111"]
  assert after.latent[0, slot["11"], 3] == full.latent[0, slot["21"], 3]
  assert after.latent[0, slot["111"], 3] == full.latent[0, slot["121"], 3]
  assert not after.slot_active[0, slot["21"]] and not after.slot_active[0, slot["121"]]


def test_bad_input_raises():
  space = DesignSpace("crawler")
  state = space.initial(2)
  with pytest.raises(ValueError, match=r"shape \[2, 29\]"):
    space.apply_topology(state, torch.zeros(2, 5, dtype=torch.int64))
  with pytest.raises(ValueError, match=r"shape \[2, 29, 5\]"):
    space.apply_attributes(state, torch.zeros(2, 29))
  with pytest.raises(ValueError, match="is on meta"):
    space.apply_topology(state, torch.zeros(2, 29, dtype=torch.int64, device="meta"))
  with pytest.raises(TypeError):
    space.apply_topology(state, [[0] * 29] * 2)
  broken = state.clone()
  broken.slot_active[1, space.tree.children[1, 0]] = False
  broken.slot_active[1, space.tree.children[1, 1]] = True
  with pytest.raises(ValueError, match=r"worlds \[1\]: sibling ranks not compact"):
    space.check_valid(broken)
  assert math.isfinite(float(state.latent.sum()))


def test_reset_worlds_restores_only_the_masked_worlds():
  space = DesignSpace("walker-medium")
  state = space.random(4, torch.Generator().manual_seed(9))
  before = state.clone()
  mask = torch.tensor([True, False, True, False])
  space.reset_worlds(state, mask)
  init = space.initial(4)
  for field in ("slot_active", "latent", "birth", "next_birth"):
    assert torch.equal(getattr(state, field)[mask], getattr(init, field)[mask])
    assert torch.equal(getattr(state, field)[~mask], getattr(before, field)[~mask])
