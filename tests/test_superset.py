"""The padded superset model: structure, writer and set_const against MuJoCo's compiler, and
physics of superset worlds against each design's native model."""

import mujoco
import mujoco_warp as mjw
import numpy as np
import pytest
import torch
import warp as wp
from gecode_warp.kernels.contact_filter import install_contact_filter

from gecode_warp import TASK_NAMES, DesignSpace
from gecode_warp.export import export_mjcf
from gecode_warp.superset import (
  DERIVED_FIELDS,
  DESIGN_FIELDS,
  HOST_ONLY_FIELDS,
  SHARED_FIELDS,
  SupersetModel,
  compile_slot_model,
)

N_DESIGNS = 3


def designs(name, n=N_DESIGNS, seed=0):
  space = DesignSpace(name)
  return space, space.random(n, torch.Generator().manual_seed(seed))


def one(space, state, w):
  sub = state.select(torch.tensor([w]))
  return sub.slot_active, space.decode(sub)


def quat_mat(q):
  m = np.zeros(9)
  mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
  return m.reshape(3, 3)


def inertia_tensor(ipos, iquat, diag):
  r = quat_mat(iquat)
  return r @ np.diag(diag) @ r.T, np.asarray(ipos)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_unbatched_fields_identical_across_designs(name):
  space, state = designs(name, 4)
  models = [compile_slot_model(space)] + [compile_slot_model(space, *one(space, state, w)) for w in range(4)]
  differing = set()
  for attr in dir(models[0]):
    ref = getattr(models[0], attr, None)
    if isinstance(ref, np.ndarray) and ref.dtype != object:
      if any(getattr(m, attr).shape != ref.shape or not np.array_equal(getattr(m, attr), ref) for m in models[1:]):
        differing.add(attr)
  assert differing <= set(DESIGN_FIELDS + DERIVED_FIELDS + HOST_ONLY_FIELDS), differing - set(
    DESIGN_FIELDS + DERIVED_FIELDS
  )
  assert not differing & set(SHARED_FIELDS)
  mjw_fields = set(mjw.Model.__dataclass_fields__)
  assert not mjw_fields & set(HOST_ONLY_FIELDS) - {"dof_length"}


@pytest.mark.parametrize("name", TASK_NAMES)
def test_writer_and_set_const_match_the_compiler(name):
  space, state = designs(name, 4)
  sm = SupersetModel(space, 4)  # world 2 left alone
  before = {f: sm.view(f)[2].clone() for f in DESIGN_FIELDS + DERIVED_FIELDS}
  worlds = torch.tensor([3, 0, 1])
  sm.write(state, worlds)
  v = {f: sm.view(f).double().numpy() for f in DESIGN_FIELDS + DERIVED_FIELDS}
  for w in worlds.tolist():
    active = state.slot_active[w].numpy()
    native = mujoco.MjModel.from_xml_string(export_mjcf(space, state, w))
    slot_model = compile_slot_model(space, *one(space, state, w))
    for s in np.nonzero(active)[0]:
      name_ = space.tree.names[s]
      b, nb = int(sm.body_of_slot[s]), native.body(name_).id
      assert v["body_mass"][w, b] == pytest.approx(native.body_mass[nb], rel=1e-6)
      i_ours, c_ours = inertia_tensor(v["body_ipos"][w, b], v["body_iquat"][w, b], v["body_inertia"][w, b])
      i_mj, c_mj = inertia_tensor(native.body_ipos[nb], native.body_iquat[nb], native.body_inertia[nb])
      np.testing.assert_allclose(i_ours, i_mj, atol=1e-6 * max(1.0, np.abs(i_mj).max()))
      np.testing.assert_allclose(c_ours, c_mj, atol=1e-6)
      np.testing.assert_allclose(v["body_pos"][w, b], native.body_pos[nb], atol=1e-6)
      np.testing.assert_allclose(v["body_subtreemass"][w, b], native.body_subtreemass[nb], rtol=1e-5)
      np.testing.assert_allclose(v["body_invweight0"][w, b], native.body_invweight0[nb], rtol=1e-4, atol=1e-6)
      g, ng = int(sm.geom_of_slot[s]), native.geom(f"{name_}_geom").id
      np.testing.assert_allclose(v["geom_size"][w, g], native.geom_size[ng], atol=1e-6)
      np.testing.assert_allclose(v["geom_pos"][w, g], native.geom_pos[ng], atol=1e-6)
      assert abs(abs(v["geom_quat"][w, g] @ native.geom_quat[ng]) - 1.0) < 1e-6  # the same rotation (q ~ -q)
      np.testing.assert_allclose(v["geom_rbound"][w, g], native.geom_rbound[ng], rtol=1e-6)
      np.testing.assert_allclose(v["geom_aabb"][w, g].reshape(-1), native.geom_aabb[ng], atol=1e-6)
      if s > 0:
        a, na = int(sm.actuator_of_slot[s]), native.actuator(f"{name_}_joint").id
        assert v["actuator_gear"][w, a, 0] == pytest.approx(native.actuator_gear[na, 0], rel=1e-6)
        assert v["actuator_acc0"][w, a] == pytest.approx(native.actuator_acc0[na], rel=1e-4)
        dof, ndof = int(sm.dof_of_slot[s]), native.jnt_dofadr[native.joint(f"{name_}_joint").id]
        assert v["dof_invweight0"][w, dof] == pytest.approx(native.dof_invweight0[ndof], rel=1e-4)
    # every batched field of the world row equals the host-compiled slot model of the design
    for f in ("body_subtreemass", "body_invweight0", "dof_invweight0", "actuator_acc0", "geom_rbound", "body_mass"):
      np.testing.assert_allclose(v[f][w], getattr(slot_model, f).reshape(v[f][w].shape), rtol=1e-4, atol=1e-6)
    absent = ~active
    assert (v["body_mass"][w, sm.body_of_slot[absent].numpy()] == 0).all()
    assert (v["actuator_gear"][w, sm.actuator_of_slot[absent].numpy()] == 0).all()
    assert (sm.geom_active[w, sm.geom_of_slot].numpy() == active).all()
  # the untouched world keeps the full-tree model, derived constants included
  np.testing.assert_allclose(v["body_mass"][2], sm.mjm.body_mass, rtol=1e-6)
  for f, value in before.items():
    assert torch.equal(sm.view(f)[2], value), f


def test_writer_rejects_bad_input():
  space, state = designs("crawler", 2)
  sm = SupersetModel(space, 2)
  with pytest.raises(ValueError, match=r"world indices must be in \[0, 2\)"):
    sm.write(state, torch.tensor([0, 5]))
  with pytest.raises(ValueError, match="1-D int64"):
    sm.write(state, torch.tensor([0.0, 1.0]))
  with pytest.raises(ValueError, match="must not repeat"):
    sm.write(state, torch.tensor([1, 1]))
  attrs = space.decode(state)
  attrs.gear[0, 1] = 500.0
  with pytest.raises(ValueError, match=r"gear 500 of design 0, slot 1 \(1\) is outside \[20.0, 400.0\]"):
    sm.write_attributes(state.slot_active, attrs, torch.tensor([0, 1]))
  attrs = space.decode(state)
  attrs.radius[1, 1] = float("nan")
  with pytest.raises(ValueError, match="radius nan of design 1"):
    sm.write_attributes(state.slot_active, attrs, torch.tensor([0, 1]))
  for axis in (0, 1):  # Crawler offsets are designed in xy, each within [-0.5, 0.5]
    attrs = space.decode(state)
    attrs.offset[0, 1, axis] = 0.9
    with pytest.raises(ValueError, match=r"offset 0.9 of design 0, slot 1"):
      sm.write_attributes(state.slot_active, attrs, torch.tensor([0, 1]))
  with pytest.raises(ValueError, match=r"\[K, 29\] bool"):
    sm.write_attributes(state.slot_active[:, :5], attrs, torch.tensor([0, 1]))
  with pytest.raises(ValueError, match="num_worlds must be >= 1, got 0"):
    SupersetModel(space, 0)
  with pytest.raises(ValueError, match=r"nconmax must be None \(the default\) or >= 1, got 0"):
    SupersetModel(space, 2, nconmax=0)
  with pytest.raises(ValueError, match=r"njmax must be None \(the default\) or >= 1, got -1"):
    SupersetModel(space, 2, njmax=-1)


def run_superset(space, state, steps, controls, *, inflate_absent=None, filter_on=True):
  """Trajectories [T, N, nq] of the designs in one superset model (mujoco_warp, Warp CPU)."""
  n = state.num_worlds
  sm = SupersetModel(space, n)
  sm.write(state, torch.arange(n))
  if inflate_absent is not None:
    size = sm.view("geom_size")
    absent_geoms = torch.where(state.slot_active, -1, sm.geom_of_slot)
    for w in range(n):
      ids = absent_geoms[w][absent_geoms[w] >= 0]
      size[w, ids, 0] = inflate_absent
    sm._constants.update(torch.ones(n, dtype=torch.bool))  # bounds of the inflated geoms
  if not filter_on:
    sm.model.callback.contactfilter = None
  qpos, ctrl = wp.to_torch(sm.data.qpos), wp.to_torch(sm.data.ctrl)
  if space.spec.family == "3d":
    qpos[:, 2] = 0.4
  out = []
  for k in range(steps):
    ctrl[:] = controls[k]
    mjw.step(sm.model, sm.data)
    out.append(qpos.double().clone())
  return sm, torch.stack(out)


def run_native(space, state, w, sm, steps, controls):
  """Trajectory of world w's exported native model in CPU MuJoCo (float64), in superset qpos layout."""
  native = mujoco.MjModel.from_xml_string(export_mjcf(space, state, w))
  data = mujoco.MjData(native)
  if space.spec.family == "3d":
    data.qpos[2] = 0.4
  qmap = [
    (
      native.jnt_qposadr[j],
      sm.mjm.jnt_qposadr[sm.mjm.joint(native.joint(j).name).id],
      7 if native.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else 1,
    )
    for j in range(native.njnt)
  ]
  amap = [(a, sm.mjm.actuator(native.actuator(a).name).id) for a in range(native.nu)]
  out = np.zeros((steps, sm.mjm.nq))
  for k in range(steps):
    for a, sa in amap:
      data.ctrl[a] = controls[k, w, sa]
    mujoco.mj_step(native, data)
    for na, sa, width in qmap:
      out[k, sa : sa + width] = data.qpos[na : na + width]
  return out, [sa + i for _, sa, width in qmap for i in range(width)]


C_PARITY = ["cheetah", "swimmer", "glider-regular", "glider-hard", "walker-regular", "walker-medium", "walker-hard"]


@pytest.mark.parametrize("name", C_PARITY)
def test_superset_matches_native_mujoco(name):
  """Plane and fluid tasks: every world follows its native model in C MuJoCo to float32 noise."""
  space, state = designs(name)
  steps = 200
  controls = torch.rand(steps, N_DESIGNS, space.num_slots - 1, generator=torch.Generator().manual_seed(1)) * 2 - 1
  sm, traj = run_superset(space, state, steps, controls)
  for w in range(N_DESIGNS):
    ref, cols = run_native(space, state, w, sm, steps, controls.numpy())
    np.testing.assert_allclose(traj[:, w, cols].numpy(), ref[:, cols], atol=2e-4)
    absent = sm.qpos_of_slot[~state.slot_active[w] & (sm.qpos_of_slot >= 0)]
    assert (traj[:, w, absent] == 0).all()


def run_c(model, steps, controls_by_name, lift):
  data = mujoco.MjData(model)
  if lift:
    data.qpos[2] = 0.4
  names = [model.joint(j).name for j in range(model.njnt)]
  traj = {n: [] for n in names}
  for k in range(steps):
    for a in range(model.nu):
      data.ctrl[a] = controls_by_name[model.actuator(a).name][k]
    mujoco.mj_step(model, data)
    for j, n in enumerate(names):
      adr = model.jnt_qposadr[j]
      traj[n].append(data.qpos[adr : adr + (7 if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else 1)].copy())
  return {n: np.array(v) for n, v in traj.items()}


@pytest.mark.parametrize("name", TASK_NAMES)
def test_slot_construction_is_exact_in_mujoco(name):
  """In float64 C MuJoCo, a design's slot model (absent slots massless, tiny, motorless) follows
  the design's native model exactly, contacts (floor, terrain, cube) included, and absent joints stay 0."""
  space, state = designs(name, 2, seed=5)
  steps = 150
  g = np.random.default_rng(2)
  for w in range(2):
    native = mujoco.MjModel.from_xml_string(export_mjcf(space, state, w))
    slot_model = compile_slot_model(space, *one(space, state, w))
    absent = [
      slot_model.geom(f"{n}_geom").id for n, a in zip(space.tree.names, state.slot_active[w], strict=False) if not a
    ]
    slot_model.geom_contype[absent] = 0  # the host stand-in for the per-world contact filter
    slot_model.geom_conaffinity[absent] = 0
    controls = {slot_model.actuator(a).name: g.uniform(-1, 1, steps) for a in range(slot_model.nu)}
    ref = run_c(native, steps, controls, space.spec.family == "3d")
    got = run_c(slot_model, steps, controls, space.spec.family == "3d")
    for joint, q in ref.items():
      np.testing.assert_allclose(got[joint], q, atol=1e-9)
    for joint in set(got) - set(ref):
      assert np.abs(got[joint]).max() < 1e-12


def test_contact_filter_hides_absent_geoms():
  """Absent capsules inflated to r = 0.3 change nothing with the filter, and a lot without it."""
  space, state = designs("crawler", 2, seed=7)
  steps = 60
  controls = torch.rand(steps, 2, space.num_slots - 1, generator=torch.Generator().manual_seed(3)) * 2 - 1
  _, tiny = run_superset(space, state, steps, controls)
  _, filtered = run_superset(space, state, steps, controls, inflate_absent=0.3)
  _, unfiltered = run_superset(space, state, steps, controls, inflate_absent=0.3, filter_on=False)
  assert torch.equal(filtered, tiny)
  assert (unfiltered - tiny).abs().max() > 1e-2


@pytest.mark.parametrize("name", ["crawler", "pusher", "terraincrosser"])
def test_superset_matches_native_mujoco_warp(name):
  """Contact-rich tasks (plane, cube, gap heightfield): superset worlds follow each design's native
  model in mujoco_warp to float32 noise (against float64 C MuJoCo these diverge chaotically at
  impacts, an engine difference that the float64 slot-model test above rules out for the construction)."""
  space, state = designs(name, 2, seed=11)
  steps = 150
  controls = torch.rand(steps, 2, space.num_slots - 1, generator=torch.Generator().manual_seed(4)) * 2 - 1
  sm, traj = run_superset(space, state, steps, controls)
  w = 0
  native = mujoco.MjModel.from_xml_string(export_mjcf(space, state, w))
  m = mjw.put_model(native)
  d = mjw.make_data(native, nworld=1, nconmax=64, njmax=256)
  install_contact_filter(m, wp.array(np.ones((1, native.ngeom), np.int32), dtype=int))  # same heightfield fix
  qpos, ctrl = wp.to_torch(d.qpos), wp.to_torch(d.ctrl)
  if space.spec.family == "3d":
    qpos[0, 2] = 0.4
  amap = torch.tensor([sm.mjm.actuator(native.actuator(a).name).id for a in range(native.nu)])
  qmap = [
    (
      native.jnt_qposadr[j],
      sm.mjm.jnt_qposadr[sm.mjm.joint(native.joint(j).name).id],
      7 if native.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else 1,
    )
    for j in range(native.njnt)
  ]
  for k in range(steps):
    ctrl[0] = controls[k, w, amap]
    mjw.step(m, d)
    for na, sa, width in qmap:
      np.testing.assert_allclose(qpos[0, na : na + width].numpy(), traj[k, w, sa : sa + width].numpy(), atol=1e-4)


def test_reference_masses_and_pusher_overlap():
  expected = {"crawler": (0.3272, 0.0676), "cheetah": (3.6652, 4.0579), "swimmer": (22.2509, 22.2509)}
  for name, (root, leg) in expected.items():
    space = DesignSpace(name)
    native = mujoco.MjModel.from_xml_string(export_mjcf(space, space.initial(1)))
    assert native.body_mass[native.body("0").id] == pytest.approx(root, abs=1e-4)
    assert native.body_mass[native.body("1").id] == pytest.approx(leg, abs=1e-4)
  space = DesignSpace("pusher")
  native = mujoco.MjModel.from_xml_string(export_mjcf(space, space.initial(1)))
  assert native.body_mass[native.body("cube").id] == pytest.approx(8.0)
  data = mujoco.MjData(native)
  data.qpos[2] = 0.4
  mujoco.mj_forward(native, data)
  cube = native.geom("cube_geom").id
  assert sum(cube in (c.geom[0], c.geom[1]) for c in data.contact[: data.ncon]) == 3


def test_masked_commit_equals_indexed_write():
  space, state = designs("walker-hard", 6, seed=2)
  by_index, by_mask = SupersetModel(space, 6), SupersetModel(space, 6)
  worlds = torch.tensor([0, 2, 3, 5])
  by_index.write(state, worlds)
  mask = torch.zeros(6, dtype=torch.bool)
  mask[worlds] = True
  by_mask.commit(state, mask)
  for f in DESIGN_FIELDS + DERIVED_FIELDS:
    torch.testing.assert_close(by_mask.view(f), by_index.view(f), rtol=0, atol=0)
  assert torch.equal(by_mask.geom_active, by_index.geom_active)


def test_writer_body_frames_follow_the_spec():
  """[16.2, 7.1, 7.3] the writer's body_pos: Swimmer's root at the origin; in the initial Crawler, the absent "11"
  at leg 1's bone end (0.4, 0.4, 0) and "111", under the absent "11", at its parent's frame (0)."""
  space = DesignSpace("swimmer")
  sm = SupersetModel(space, 1)
  sm.write(space.initial(1), torch.tensor([0]))
  assert (sm.view("body_pos")[0, int(sm.body_of_slot[0])] == 0).all()
  space = DesignSpace("crawler")
  sm = SupersetModel(space, 2)
  sm.write(space.initial(2), torch.tensor([1, 0]))
  slot = {n: i for i, n in enumerate(space.tree.names)}
  body_pos = sm.view("body_pos").double()
  torch.testing.assert_close(
    body_pos[:, int(sm.body_of_slot[slot["11"]])], torch.tensor([[0.4, 0.4, 0.0]] * 2, dtype=torch.float64)
  )
  assert (body_pos[:, int(sm.body_of_slot[slot["111"]])] == 0).all()
