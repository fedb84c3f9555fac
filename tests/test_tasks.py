"""Task specs: the registry, every number of the spec's tables and the numbers derived from them."""

import dataclasses
import math

import pytest

from gecode_warp.tasks import TASK_NAMES, get_task, paper_variant

# name: (body limit, D, design width, dt, control log-std, path base)
TABLE = {
  "crawler": (29, 22, 9, 0.04, -0.5, 5),
  "stepper": (29, 22, 9, 0.008, -0.5, 5),
  "stepper-hard": (29, 22, 9, 0.008, -0.5, 5),
  "pusher": (29, 26, 9, 0.04, -0.5, 5),
  "terraincrosser": (14, 15, 9, 0.008, -0.5, 4),
  "cheetah": (14, 14, 9, 0.008, 0.0, 4),
  "swimmer": (14, 13, 9, 0.04, 0.0, 4),
  "glider-regular": (5, 13, 8, 0.008, 0.0, 5),
  "glider-medium": (7, 13, 8, 0.008, 0.0, 5),
  "glider-hard": (9, 13, 8, 0.008, 0.0, 5),
  "walker-regular": (7, 14, 9, 0.008, 0.0, 5),
  "walker-medium": (15, 14, 9, 0.008, 0.0, 5),
  "walker-hard": (27, 14, 9, 0.008, 0.0, 5),
}


def test_registry_has_the_13_tasks():
  assert set(TASK_NAMES) == set(TABLE)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_derived_numbers(name):
  spec = get_task(name)
  limit, obs, design_obs, dt, log_std, base = TABLE[name]
  assert spec.body_limit == limit
  assert spec.obs_dim == obs
  assert spec.design_obs_dim == design_obs
  assert spec.dt == pytest.approx(dt)
  assert spec.control_log_std_init == log_std
  assert spec.attribute_log_std_init == -2.3
  assert spec.topo_index_base == base
  assert (spec.num_topology_steps, spec.num_attribute_steps, spec.max_control_steps, spec.frame_skip) == (5, 1, 1000, 4)
  assert spec.contact_margin == pytest.approx(spec.margin / 2)


_R2 = math.sqrt(0.5)
_3D = dict(
  density=5.0,
  root_sphere_radius=0.25,
  joint_armature=1.0,
  joint_damping=1.0,
  margin=0.01,
  condim=3,
  ground_friction=(1.0, 0.5, 0.5),
  robot_friction_rest=(0.5, 0.5),
  solref=None,
  solimp=None,
  floor_z=0.0,
  ctrl_cost_weight=1e-4,
  reset_qpos_noise=0.1,
  reset_qvel_noise=0.1,
  reset_root_z=0.4,
  design_root_z=0.4,
  lift_step=None,
  fluid_density=0.0,
  check_finite=True,
)
_PLANAR = dict(
  timestep=0.002,
  density=1000.0,
  joint_armature=1.0,
  joint_damping=1.0,
  margin=0.001,
  condim=1,
  ground_condim=3,
  ground_friction=(1.0, 0.005, 0.0001),
  robot_friction_rest=(0.005, 0.0001),
  solref=(0.02, 1.0),
  solimp=(0.8, 0.8, 0.01),
  terrain="plane",
  floor_z=0.0,
  ctrl_cost_weight=0.0,
  min_height=0.7,
  max_height=2.0,
  max_tilt_deg=None,
  reset_qpos_noise=0.005,
  reset_qvel_noise=0.005,
  reset_root_z=None,
  lift_step=None,
  fluid_density=0.0,
  check_finite=True,
)
SPEC_NUMBERS = {
  "crawler": dict(
    _3D,
    timestep=0.01,
    terrain="plane",
    floor_half_size=200.0,
    floor_group=0,
    min_height=0.0,
    max_height=2.0,
    max_tilt_deg=60.0,
    tilt_strict=False,
    has_cube=False,
  ),
  "stepper": dict(
    _3D,
    timestep=0.002,
    terrain="stairs",
    floor_half_size=30.0,
    floor_group=1,
    min_height=0.0,
    max_height=None,
    max_tilt_deg=90.0,
    tilt_strict=False,
    height_reference="absolute",
  ),
  "stepper-hard": dict(
    _3D,
    timestep=0.002,
    terrain="stairs_hard",
    floor_half_size=30.0,
    floor_group=1,
    min_height=0.0,
    max_height=None,
    max_tilt_deg=90.0,
    tilt_strict=False,
  ),
  "pusher": dict(
    _3D,
    timestep=0.01,
    terrain="plane",
    floor_half_size=200.0,
    min_height=0.0,
    max_height=2.0,
    max_tilt_deg=60.0,
    has_cube=True,
    cube_lateral_weight=0.1,
    cube_proximity_weight=1.0,
    cube_point="origin",
  ),
  "terraincrosser": dict(_PLANAR, terrain="gap", min_height=1.0, max_pitch_deg=20.0, lift_step=0.05),
  "cheetah": dict(_PLANAR, max_pitch_deg=20.0),
  "swimmer": dict(
    timestep=0.01,
    density=1000.0,
    joint_armature=0.1,
    joint_damping=0.0,
    margin=0.001,
    condim=1,
    floor_z=-0.1,
    fluid_density=4000.0,
    fluid_viscosity=0.1,
    ctrl_cost_weight=1e-4,
    min_height=None,
    max_height=None,
    max_tilt_deg=None,
    max_pitch_deg=None,
    check_finite=False,
    reset_qpos_noise=0.1,
    reset_qvel_noise=0.1,
    reset_root_z=None,
    lift_step=None,
  ),
  **{name: dict(_PLANAR, max_pitch_deg=60.0) for name in ("glider-regular", "glider-medium", "glider-hard")},
  **{name: dict(_PLANAR, max_pitch_deg=60.0) for name in ("walker-regular", "walker-medium", "walker-hard")},
}
INITIAL_LIMBS = {  # (offset, ext_start, radius, gear, axis, range, sliding friction) of each non-root initial limb
  "3d": [
    ((0.4, 0.4, 0.0), 0.0, 0.08, 150.0, (-_R2, _R2, 0.0), 30.0, 1.0),
    ((-0.4, 0.4, 0.0), 0.0, 0.08, 150.0, (-_R2, -_R2, 0.0), 30.0, 1.0),
    ((-0.4, -0.4, 0.0), 0.0, 0.08, 150.0, (_R2, -_R2, 0.0), 30.0, 1.0),
    ((0.4, -0.4, 0.0), 0.0, 0.08, 150.0, (_R2, _R2, 0.0), 30.0, 1.0),
  ],
  "swimmer": [((0.0, -1.0, 0.0), 0.0, 0.08, 150.0, (0.0, 0.0, 1.0), 100.0, 1.0)],
}
PLANAR_LEG_RANGE = {"terraincrosser": 60.0, "cheetah": 360.0}  # Glider-* and Walker-*: 180 [7.2]
BOUNDS = {  # offset, gear, radius, ext_start [5.3]
  "3d": ((-0.5, 0.5), (20.0, 400.0), (0.03, 0.10), (0.0, 0.2)),
  "planar": ((-0.5, 0.5), (20.0, 400.0), (0.03, 0.08), (0.0, 0.5)),
  "swimmer": ((-1.5, 1.5), (20.0, 300.0), (0.06, 0.20), (0.0, 0.2)),
}


@pytest.mark.parametrize("name", sorted(SPEC_NUMBERS))
def test_every_task_number_is_the_spec_table(name):
  """[5.3], [7.1]-[7.3], [8.1]-[8.9], [9.2], [10]: physics options, contact parameters, rewards, terminations, reset
  noise, initial limbs and attribute bounds of each task."""
  spec = get_task(name)
  for field, want in SPEC_NUMBERS[name].items():
    got = getattr(spec, field)
    assert got == (pytest.approx(want) if isinstance(want, float | tuple) else want), f"{name}.{field}: {got} != {want}"
  b = spec.bounds
  assert (b.offset, b.gear, b.radius, b.ext_start) == BOUNDS[spec.family]
  if spec.family == "planar":
    leg_range = PLANAR_LEG_RANGE.get(name, 180.0)
    torso = ((0.0, 0.0, -0.2), 0.2, 0.05, 0.9)
    assert (
      spec.initial[0].offset,
      spec.initial[0].ext_start,
      spec.initial[0].radius,
      spec.initial[0].friction,
    ) == torso
    limbs = [((0.0, 0.0, -0.45), 0.0, 0.05, 200.0, (0.0, -1.0, 0.0), leg_range, 2.0)] * (len(spec.initial) - 1)
  else:
    limbs = INITIAL_LIMBS[spec.family]
    root = spec.initial[0]
    assert (root.offset, root.radius) == (((0.0, 0.0, 0.0), 0.25) if spec.family == "3d" else ((0.0, -1.0, 0.0), 0.08))
  got = [(x.offset, x.ext_start, x.radius, x.gear, x.axis, x.joint_range_deg, x.friction) for x in spec.initial[1:]]
  assert len(got) == len(limbs), name
  for g, want in zip(got, limbs, strict=True):
    assert g[0] == pytest.approx(want[0]) and g[4] == pytest.approx(want[4], abs=1e-6), name
    assert g[1:4] + g[5:] == pytest.approx(want[1:4] + want[5:]), name


def test_unknown_task_lists_valid_names():
  with pytest.raises(ValueError, match="unknown task 'ant'.*crawler.*walker-hard"):
    get_task("ant")


@pytest.mark.parametrize(("topology", "attribute"), [(0, 1), (5, 2), (5, 0)])
def test_specs_refuse_stage_counts_the_env_does_not_run(topology, attribute):
  """The env runs >= 1 topology steps then exactly 1 attribute step; design-state storage is sized by these counts."""
  with pytest.raises(ValueError, match=f"got num_topology_steps {topology} and num_attribute_steps {attribute}"):
    dataclasses.replace(get_task("cheetah"), num_topology_steps=topology, num_attribute_steps=attribute)


def test_specs_are_frozen():
  with pytest.raises(dataclasses.FrozenInstanceError):
    get_task("crawler").timestep = 1.0


def test_terminations_follow_the_code_by_default_and_paper_on_request():
  stepper = get_task("stepper")
  assert (stepper.min_height, stepper.max_height, stepper.max_tilt_deg, stepper.height_reference) == (
    0.0,
    None,
    90.0,
    "absolute",
  )
  paper = paper_variant(stepper)
  assert paper.dt == pytest.approx(0.04)
  assert (paper.max_height, paper.height_reference, paper.tilt_strict) == (2.0, "ground", True)
  assert (paper.min_height, paper.max_tilt_deg) == (0.0, 90.0)
  assert dataclasses.replace(get_task("terraincrosser"), min_height=0.7).min_height == 0.7
  # [11] #4: the paper optimises only non-root limb offsets, so its variant freezes the torso offset of the planar
  # tasks and of Swimmer (the 3D root offset is ignored physically either way)
  for name in ("cheetah", "terraincrosser", "walker-hard", "glider-regular", "swimmer"):
    assert get_task(name).design_root_offset and not paper_variant(get_task(name)).design_root_offset, name
  assert paper_variant(get_task("pusher")).cube_point == "box_centre"
