"""Task specs: the registry and the numbers derived from the spec's tables."""

import dataclasses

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
  assert get_task("terraincrosser").min_height == 1.0
  assert dataclasses.replace(get_task("terraincrosser"), min_height=0.7).min_height == 0.7
  assert get_task("cheetah").max_pitch_deg == 20.0 and get_task("walker-hard").max_pitch_deg == 60.0
  assert get_task("crawler").max_tilt_deg == 60.0 and get_task("swimmer").check_finite is False
  assert paper_variant(get_task("cheetah")).design_root_offset is False
  assert paper_variant(get_task("pusher")).cube_point == "box_centre"
