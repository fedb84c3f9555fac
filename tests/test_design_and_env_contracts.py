"""Contracts of the design grammar, the superset writer, the design constants' input checks and the env's Python layer
that the other suites leave open (each test here fails on a mutant of the source that they let through).

* `DesignSpace`: `random` is the documented recipe (5 topology steps of uniform classes 0-2, then attribute deltas
  uniform in [-1, 1]); pads decode to 0 and a lone zero offset component is not nudged; padding rows point at slot 0;
  a new child copies its parent's latents; masked-off worlds keep their creation keys; padding rows and inactive slots
  ignore attribute deltas; `check_valid` rejects each invariant it names and accepts a full tree.
* `SupersetModel`: world indices at both ends of the range, the dtype and count checks of `write_attributes`, the
  planar root's bounds, values exactly at the bounds accepted, the contact filter of a fresh model and the default
  capacities.
* `DesignConstants`: the geom type, transmission and joint type checks.
* `CoDesignEnv`: actions of another stage are ignored, design-stage worlds touch nothing, Stepper-hard's height,
  actions on another device and an exact `state_dict` round trip (at the top of the counter ranges).
"""

import dataclasses

import mujoco
import pytest
import torch
import warp as wp
from test_env import to_control, zeros

from gecode_warp import DesignSpace, get_task
from gecode_warp.design_constants import DesignConstants
from gecode_warp.env import CoDesignEnv, EnvActions
from gecode_warp.superset import SupersetModel

FIELDS = ("slot_active", "latent", "birth", "next_birth")


def _slot(space, name):
  return space.tree.names.index(name)


def _add(space, n, rows):
  a = torch.zeros(n, space.num_slots, dtype=torch.int64)
  a[:, rows] = 1
  return a


# ------------------------------------------------------------------------------------------------ design grammar
def test_random_is_the_documented_recipe():
  """[13.7] `random`: the initial design, `num_topology_steps` steps of classes uniform in {0, 1, 2} on every row, then
  `num_attribute_steps` steps of deltas uniform in [-1, 1], all drawn from the one generator in that order."""
  space = DesignSpace("walker-hard")
  n, s = 256, space.num_slots
  got = space.random(n, torch.Generator().manual_seed(5))
  g = torch.Generator().manual_seed(5)
  want = space.initial(n)
  for _ in range(space.spec.num_topology_steps):
    want = space.apply_topology(want, torch.randint(0, 3, (n, s), generator=g))
  for _ in range(space.spec.num_attribute_steps):
    want = space.apply_attributes(want, 2.0 * torch.rand(n, s, 5, generator=g, dtype=torch.float64) - 1.0)
  for f in FIELDS:
    assert torch.equal(getattr(got, f), getattr(want, f)), f
  moved = (got.latent - space.initial(n).latent)[got.slot_active]
  assert (moved < -0.1).any() and (moved > 0.1).any()  # deltas of both signs


def test_decode_pads_are_zero_and_a_lone_zero_offset_stays_zero():
  """[5.2] pads decode to 0 (the root's gear; the 3D root's ext_start), and only an offset that is 0 in both plane axes
  gets the 1e-8 nudge: Cheetah's torso offset is (0, 0, -0.2), exactly."""
  cheetah = DesignSpace("cheetah")
  attrs = cheetah.decode(cheetah.initial(2))
  assert attrs.gear[:, 0].tolist() == [0.0, 0.0]
  assert attrs.offset[0, 0, 0].item() == 0.0 and attrs.offset[0, 0, 2].item() == pytest.approx(-0.2, abs=1e-12)
  crawler = DesignSpace("crawler")
  attrs = crawler.decode(crawler.initial(2))
  assert attrs.gear[:, 0].tolist() == [0.0, 0.0] and attrs.ext_start[:, 0].tolist() == [0.0, 0.0]
  assert attrs.radius[:, 0].tolist() == [crawler.spec.root_sphere_radius] * 2


def test_padding_rows_point_at_slot_0():
  space = DesignSpace("crawler")
  state = space.random(16, torch.Generator().manual_seed(2))
  slot_of_row, valid = space.limb_rows(state)
  assert (~valid).any(1).all()
  assert (slot_of_row[~valid] == 0).all()


def test_a_new_child_copies_its_parents_latents():
  """[4.3] an added body starts with its parent's attribute latents (not its slot's initial ones)."""
  space = DesignSpace("crawler")
  state = space.initial(1)
  leg = _slot(space, "1")
  state.latent[0, leg] = torch.tensor([0.1, -0.2, 0.3, -0.4, 0.5], dtype=torch.float64)
  after = space.apply_topology(state, _add(space, 1, [1]))  # row 1 is leg "1"
  child = _slot(space, "11")
  assert after.slot_active[0, child]
  assert after.latent[0, child].tolist() == pytest.approx([0.1, -0.2, 0.3, -0.4, 0.5], abs=1e-12)


def test_masked_off_worlds_keep_their_creation_keys():
  space = DesignSpace("crawler")
  state = space.random(8, torch.Generator().manual_seed(3))
  worlds = torch.arange(8) % 2 == 0
  after = space.apply_topology(state, torch.ones(8, space.num_slots, dtype=torch.int64), worlds=worlds)
  for f in FIELDS:
    assert torch.equal(getattr(after, f)[~worlds], getattr(state, f)[~worlds]), f
  assert torch.equal(after.next_birth[worlds], state.next_birth[worlds] + space.num_slots)


def test_attribute_deltas_of_padding_rows_move_nothing():
  """[5.2] padding rows and inactive slots ignore their deltas: only the active slots' latents move."""
  space = DesignSpace("crawler")
  state = space.initial(2)
  after = space.apply_attributes(state, torch.full((2, space.num_slots, 5), 0.3, dtype=torch.float64))
  inactive = ~state.slot_active
  assert torch.equal(after.latent[inactive], state.latent[inactive])
  assert (after.latent[:, 1:5] != state.latent[:, 1:5]).all()


def _grown(space, steps=5):
  state = space.initial(1)
  for _ in range(steps):
    state = space.apply_topology(state, torch.ones(1, space.num_slots, dtype=torch.int64))
  return state


def test_check_valid_accepts_a_full_tree_and_rejects_each_invariant():
  space = DesignSpace("crawler")
  full = _grown(space)
  assert int(full.slot_active.sum()) == space.spec.body_limit == space.num_slots
  space.check_valid(full)  # exactly body_limit bodies are allowed
  cases = {}
  orphan = space.initial(1)
  orphan.slot_active[0, _slot(space, "111")] = True  # its parent "11" is absent
  orphan.birth[0, _slot(space, "111")] = 9
  cases["active slot with an inactive parent"] = orphan
  big = space.initial(1)
  big.latent[0, 1, 3] = 1.5
  cases[r"latent not finite or outside \[-1, 1\]"] = big
  pad = space.initial(1)
  pad.latent[0, 0, 3] = 0.2  # the 3D root's radius latent is a pad
  cases["pad latent not 0"] = pad
  twin = space.apply_topology(space.initial(1), _add(space, 1, [1]))
  twin.birth[0, _slot(space, "11")] = twin.birth[0, _slot(space, "1")]
  cases["child created before its parent"] = twin
  for what, state in cases.items():
    with pytest.raises(ValueError, match=rf"invalid design in worlds \[0\]: {what}"):
      space.check_valid(state)


# ------------------------------------------------------------------------------------------------ superset writer
@pytest.fixture(scope="module")
def crawler_model():
  space = DesignSpace("crawler")
  return space, SupersetModel(space, 2)


def test_writer_rejects_world_indices_just_outside_the_range(crawler_model):
  space, sm = crawler_model
  state = space.initial(2)
  for bad in ([0, 2], [-1, 1]):
    with pytest.raises(ValueError, match=r"world indices must be in \[0, 2\)"):
      sm.write(state, torch.tensor(bad))
    with pytest.raises(ValueError, match=r"world indices must be in \[0, 2\)"):
      sm.write_attributes(state.slot_active, space.decode(state), torch.tensor(bad))


def test_write_attributes_checks_dtype_and_count(crawler_model):
  space, sm = crawler_model
  state = space.initial(2)
  attrs = space.decode(state)
  with pytest.raises(ValueError, match=r"active must be a \[K, 29\] bool tensor"):
    sm.write_attributes(state.slot_active.float(), attrs, torch.tensor([0, 1]))
  one = space.initial(1)
  with pytest.raises(ValueError, match="1 designs for 2 worlds"):
    sm.write_attributes(one.slot_active, space.decode(one), torch.tensor([0, 1]))


def test_attributes_exactly_at_the_bounds_are_written(crawler_model):
  """Latents of +-1 decode to exactly the bounds, and the writer takes them."""
  space, sm = crawler_model
  state = space.apply_topology(space.initial(2), _add(space, 2, [1, 2]))
  state.latent[0] = torch.where(space.latent_pad, 0.0, 1.0)
  state.latent[1] = torch.where(space.latent_pad, 0.0, -1.0)
  attrs = space.decode(state)
  b = space.spec.bounds
  assert attrs.gear[0, 1].item() == b.gear[1] and attrs.radius[0, 1].item() == b.radius[1]
  assert attrs.ext_start[0, 1].item() == b.ext_start[1] and attrs.offset[0, 1, :2].tolist() == [b.offset[1]] * 2
  assert attrs.gear[1, 1].item() == b.gear[0] and attrs.offset[1, 1, :2].tolist() == [b.offset[0]] * 2
  sm.write(state, torch.tensor([0, 1]))
  gear = sm.view("actuator_gear")[:, int(sm.actuator_of_slot[1]), 0]
  assert gear.tolist() == pytest.approx([b.gear[1], b.gear[0]])


def test_planar_root_attributes_are_checked():
  space = DesignSpace("cheetah")
  sm = SupersetModel(space, 1)
  state = space.initial(1)
  attrs = space.decode(state)
  attrs.radius[0, 0] = 0.2  # outside [0.03, 0.08]
  with pytest.raises(ValueError, match=r"root radius 0.2 of design 0, slot 0 \(0\) is outside \[0.03, 0.08\]"):
    sm.write_attributes(state.slot_active, attrs, torch.tensor([0]))


def test_fresh_model_filter_and_default_capacities(crawler_model):
  """A fresh model holds the full tree in every world, so its contact filter has every geom on; nconmax defaults to
  S + 16 contacts per world (pooled) and njmax to 8 S + nv rows."""
  space, _ = crawler_model
  sm = SupersetModel(space, 3)
  assert sm.geom_active.shape == (3, sm.mjm.ngeom) and (sm.geom_active == 1).all()
  s = space.num_slots
  assert sm.data.naconmax == 3 * (s + 16)
  assert sm.data.njmax == 8 * s + sm.mjm.nv


# ------------------------------------------------------------------------------------------- design constants
def _mjm(body, actuator=""):
  return mujoco.MjModel.from_xml_string(
    f"<mujoco><worldbody><body>{body}</body></worldbody><actuator>{actuator}</actuator></mujoco>"
  )


def test_design_constants_refuse_unsupported_models():
  cpu = torch.device("cpu")
  cylinder = _mjm('<joint name="j" type="hinge"/><geom type="cylinder" size=".1 .1"/>', '<motor joint="j"/>')
  with pytest.raises(ValueError, match=r"designed geoms must be spheres, capsules or boxes, got geom types \[5\]"):
    DesignConstants(cylinder, None, [1], [0], 1, cpu)
  site = _mjm('<joint type="hinge"/><geom size=".1"/><site name="s"/>', '<motor site="s"/>')
  with pytest.raises(ValueError, match="actuators must drive joints"):
    DesignConstants(site, None, [1], [0], 1, cpu)
  ball = _mjm('<joint name="j" type="ball"/><geom size=".1"/>', '<motor joint="j"/>')
  with pytest.raises(ValueError, match="actuators must drive hinge or slide joints"):
    DesignConstants(ball, None, [1], [0], 1, cpu)


# ------------------------------------------------------------------------------------------------------- env
def test_actions_of_another_stage_are_ignored(cheetah_env):
  """Attribute deltas move latents only in the attribute step, topology classes change the tree only in topology
  steps."""
  env = cheetah_env(2, control_steps=3)
  n, L = env.num_worlds, env.num_limbs
  busy = zeros(env, topology=torch.ones(n, L, dtype=torch.int64), attributes=torch.full((n, L, 5), 0.4))
  before, old = env.design.latent.clone(), env.design.slot_active.clone()
  env.step(busy)  # topology step: the tree grows, latents of the old bodies stay
  assert int(env.design.slot_active.sum()) > int(old.sum())
  assert torch.equal(env.design.latent[old], before[old])
  for _ in range(4):
    env.step(zeros(env))
  assert (env.stage == 1).all()
  active = env.design.slot_active.clone()
  env.step(busy)  # attribute step: no topology change
  assert (env.stage == 2).all() and torch.equal(env.design.slot_active, active)
  latent = env.design.latent.clone()
  env.step(busy)  # control step: no design change
  assert (env.stage == 2).all()
  assert torch.equal(env.design.latent, latent) and torch.equal(env.design.slot_active, active)


def test_design_stage_worlds_touch_nothing(cheetah_env):
  """[2] worlds in a design stage wait clear of every contact: even a grown Cheetah whose legs reach below the floor
  from the torso's home height makes no contact."""
  env = cheetah_env(2)
  grow = torch.ones(env.num_worlds, env.num_limbs, dtype=torch.int64)
  for _ in range(4):
    env.step(zeros(env, topology=grow))
    assert (env.stage == 0).all()
    assert int(wp.to_torch(env.sim.data.nacon)[0]) == 0
  assert int(env.design.slot_active.sum(1).min()) >= 4


def test_stepper_hard_height_is_above_its_terrain():
  """[9.2] Stepper-hard (stairs_hard) observes the root's height above the terrain too: on its flat start the height
  equals z."""
  env = CoDesignEnv("stepper-hard", 2, seed=8)
  env.reset()
  obs = to_control(env)
  assert (env.qpos[:, 2] > 0.3).all()
  torch.testing.assert_close(obs.limb_obs[:, 0, 4], env.qpos[:, 2], atol=1e-5, rtol=0)


def test_actions_on_another_device_raise(cheetah_env):
  env = cheetah_env(2)
  meta = EnvActions(
    topology=torch.zeros(2, env.num_limbs, dtype=torch.int64),
    attributes=torch.zeros(2, env.num_limbs, 5, device="meta"),
    control=torch.zeros(2, env.num_limbs),
  )
  with pytest.raises(ValueError, match="actions.attributes is on meta, the env is on cpu"):
    env.step(meta)


def test_state_dict_round_trip_is_exact():
  """A state saved in the control stage (counters at the top of their ranges: stage 2, 5 topology steps) loads back
  and the env then repeats the same transitions, across an auto-reset into a growing design episode."""
  env = CoDesignEnv(dataclasses.replace(get_task("cheetah"), max_control_steps=2), 2, seed=3)
  env.reset()
  n, L = env.num_worlds, env.num_limbs
  g = torch.Generator().manual_seed(0)
  acts = [
    EnvActions(
      topology=torch.ones(n, L, dtype=torch.int64),
      attributes=0.2 * torch.randn(n, L, 5, generator=g),
      control=torch.randn(n, L, generator=g),
    )
    for _ in range(5)
  ]
  for _ in range(6):
    env.step(acts[0])
  assert (env.stage == 2).all() and (env.topology_steps == env.spec.num_topology_steps).all()
  saved = env.state_dict()

  def run():
    out = []
    for a in acts:
      obs, reward, *_ = env.step(a)
      out.append((obs.limb_obs.clone(), obs.slot_of_row.clone(), reward.clone(), env.design.birth.clone()))
    return out

  first = run()
  assert (env.stage == 0).all() and int(env.design.slot_active.sum()) > 2 * len(env.spec.initial)
  env.load_state_dict(saved)
  for k, v in env.state_dict().items():
    if isinstance(v, torch.Tensor):
      assert torch.equal(v, saved[k]), k
  for a, b in zip(first, run(), strict=True):
    for x, y in zip(a, b, strict=True):
      assert torch.equal(x, y)
