"""The 13 benchmark tasks as typed, frozen specs: one source of truth for every number.

Each field carries a number of `shared/spec/benchmark.md` (section in brackets). Where the paper
and the original code disagree, the default is the code and a field selects the paper's variant
(see `paper_variant`). Look tasks up with `get_task(name)`; `TASK_NAMES` lists them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

Family = Literal["3d", "planar", "swimmer"]
Terrain = Literal["plane", "gap", "stairs", "stairs_hard"]
HeightReference = Literal["absolute", "ground"]
CubePoint = Literal["origin", "box_centre"]

ATTRIBUTE_NAMES = ("offset_0", "offset_1", "gear", "radius", "ext_start")
"""The 5 attribute slots of every body, in latent order [5.1]."""


@dataclass(frozen=True, kw_only=True)
class AttributeBounds:
  """Bounds [lb, ub] of the designable values [5.3]; offset bounds apply to each plane component."""

  offset: tuple[float, float]
  gear: tuple[float, float]
  radius: tuple[float, float]
  ext_start: tuple[float, float]

  def as_rows(self) -> tuple[tuple[float, float], ...]:
    """Bounds in latent order: ((lb, ub) of offset_0, offset_1, gear, radius, ext_start)."""
    return (self.offset, self.offset, self.gear, self.radius, self.ext_start)


@dataclass(frozen=True, kw_only=True)
class InitialLimb:
  """One body of the initial design, in its parent's frame at the reference configuration [7].

  `offset` is the 3-vector bone offset o_b (the out-of-plane component stays 0). The root's
  `axis`, `joint_range_deg` and `gear` are unused (its joints are the family's base joints).
  """

  parent: int
  offset: tuple[float, float, float]
  ext_start: float
  radius: float
  gear: float = 0.0
  axis: tuple[float, float, float] = (0.0, 0.0, 0.0)
  joint_range_deg: float = 0.0
  friction: float = 1.0


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
  """Every number of one benchmark task. Lengths in m, angles in degrees, times in s."""

  name: str
  family: Family
  # design space [1, 4.6]
  max_children: int
  max_depth: int
  body_limit: int
  topo_index_base: int
  num_topology_steps: int = 5
  num_attribute_steps: int = 1
  max_control_steps: int = 1000
  bounds: AttributeBounds
  design_root_offset: bool
  """Planar/Swimmer torso offset is designed (code); False freezes it (paper, [11] #4)."""
  initial: tuple[InitialLimb, ...]
  """The initial bodies in creation (depth-first) order; index 0 is the root."""
  # physics [7]
  integrator: Literal["RK4"] = "RK4"
  timestep: float
  frame_skip: int = 4
  density: float
  root_sphere_radius: float = 0.0
  """3D family only: radius of the root sphere (its offset is ignored physically)."""
  joint_armature: float
  joint_damping: float
  margin: float
  """The original geom margin; MuJoCo 4 sums margins, so each geom gets `contact_margin` [7.4]."""
  condim: int
  ground_condim: int = 3
  ground_friction: tuple[float, float, float]
  robot_friction_rest: tuple[float, float] = (0.005, 0.0001)
  """Torsional and rolling friction of robot geoms (the sliding part is per limb)."""
  solref: tuple[float, float] | None = None
  solimp: tuple[float, float, float] | None = None
  terrain: Terrain = "plane"
  floor_half_size: float = 200.0
  floor_group: int = 0
  floor_z: float = 0.0
  fluid_density: float = 0.0
  fluid_viscosity: float = 0.0
  has_cube: bool = False
  # reward [8, 10]
  ctrl_cost_weight: float
  cube_lateral_weight: float = 0.0
  cube_proximity_weight: float = 0.0
  cube_point: CubePoint = "origin"
  """Pusher: reward/observation use the cube body origin (code) or the box centre (paper)."""
  # termination [8, 10]
  min_height: float | None
  max_height: float | None
  height_reference: HeightReference = "absolute"
  max_tilt_deg: float | None = None
  """3D family: terminate when arccos(R_zz) >= this (or > with `tilt_strict`)."""
  tilt_strict: bool = False
  max_pitch_deg: float | None = None
  """Planar family: terminate when |theta| >= this."""
  check_finite: bool = True
  """The termination rule checks qpos, qvel and qacc for non-finite values (Swimmer's checks nothing [8.7]). A
  non-finite state still ends the episode as a simulator failure [2], through its non-finite reward."""
  # reset [8]
  reset_qpos_noise: float
  reset_qvel_noise: float
  reset_root_z: float | None = None
  """3D family: root z is set to this after the noise."""
  lift_step: float | None = None
  """TerrainCrosser: raise z by this while any ground contact exists."""
  design_root_z: float = 0.0
  """3D family: root z in the reset (stage-0) observation; design-step observations use 0 [6.4]."""
  # policy [12.1]
  control_log_std_init: float
  attribute_log_std_init: float = -2.3

  def __post_init__(self) -> None:
    if self.initial[0].parent != -1:
      raise ValueError(f"{self.name}: initial[0] must be the root (parent -1)")
    if self.max_depth < 2 or self.max_children < 1:
      raise ValueError(f"{self.name}: max_depth {self.max_depth} / max_children {self.max_children}")
    if self.num_topology_steps < 1 or self.num_attribute_steps != 1:  # the env's stage machine runs exactly these
      raise ValueError(
        f"{self.name}: the env runs >= 1 topology steps and exactly 1 attribute step, got num_topology_steps"
        f" {self.num_topology_steps} and num_attribute_steps {self.num_attribute_steps}"
      )

  @property
  def dt(self) -> float:
    """Control interval: timestep * frame_skip."""
    return self.timestep * self.frame_skip

  @property
  def root_children(self) -> int:
    """Number of root children, fixed by the initial design (the root never adds)."""
    return sum(1 for limb in self.initial if limb.parent == 0)

  @property
  def contact_margin(self) -> float:
    """Per-geom margin so the summed pair margin equals the original `margin` [7.4]."""
    return 0.5 * self.margin

  @property
  def sim_obs_dim(self) -> int:
    """k, the width of the simulator block of one observation row [6.2]."""
    return {"3d": 17 if self.has_cube else 13, "planar": 6 if self.terrain == "gap" else 5, "swimmer": 4}[self.family]

  @property
  def obs_dim(self) -> int:
    """D = max_depth + k + 5, the control/critic row width [6.3]."""
    return self.max_depth + self.sim_obs_dim + 5

  @property
  def design_obs_dim(self) -> int:
    """Design-policy row width: depth one-hot + 5 latents [6.3]."""
    return self.max_depth + 5

  @property
  def plane_axes(self) -> tuple[int, int]:
    """World axes of the two designed offset components: xy (3D, Swimmer) or xz (planar)."""
    return (0, 2) if self.family == "planar" else (0, 1)

  @property
  def max_tilt_rad(self) -> float | None:
    return None if self.max_tilt_deg is None else math.radians(self.max_tilt_deg)

  @property
  def max_pitch_rad(self) -> float | None:
    return None if self.max_pitch_deg is None else math.radians(self.max_pitch_deg)


_BOUNDS_3D = AttributeBounds(offset=(-0.5, 0.5), gear=(20.0, 400.0), radius=(0.03, 0.10), ext_start=(0.0, 0.2))
_BOUNDS_PLANAR = AttributeBounds(offset=(-0.5, 0.5), gear=(20.0, 400.0), radius=(0.03, 0.08), ext_start=(0.0, 0.5))
_BOUNDS_SWIMMER = AttributeBounds(offset=(-1.5, 1.5), gear=(20.0, 300.0), radius=(0.06, 0.20), ext_start=(0.0, 0.2))

_R = 0.707107
_INITIAL_3D = (
  InitialLimb(parent=-1, offset=(0.0, 0.0, 0.0), ext_start=0.0, radius=0.25),
  InitialLimb(
    parent=0, offset=(0.4, 0.4, 0.0), ext_start=0.0, radius=0.08, gear=150.0, axis=(-_R, _R, 0.0), joint_range_deg=30.0
  ),
  InitialLimb(
    parent=0,
    offset=(-0.4, 0.4, 0.0),
    ext_start=0.0,
    radius=0.08,
    gear=150.0,
    axis=(-_R, -_R, 0.0),
    joint_range_deg=30.0,
  ),
  InitialLimb(
    parent=0,
    offset=(-0.4, -0.4, 0.0),
    ext_start=0.0,
    radius=0.08,
    gear=150.0,
    axis=(_R, -_R, 0.0),
    joint_range_deg=30.0,
  ),
  InitialLimb(
    parent=0, offset=(0.4, -0.4, 0.0), ext_start=0.0, radius=0.08, gear=150.0, axis=(_R, _R, 0.0), joint_range_deg=30.0
  ),
)


def _planar_initial(num_legs: int, joint_range_deg: float) -> tuple[InitialLimb, ...]:
  torso = InitialLimb(parent=-1, offset=(0.0, 0.0, -0.2), ext_start=0.2, radius=0.05, friction=0.9)
  leg = InitialLimb(
    parent=0,
    offset=(0.0, 0.0, -0.45),
    ext_start=0.0,
    radius=0.05,
    gear=200.0,
    axis=(0.0, -1.0, 0.0),
    joint_range_deg=joint_range_deg,
    friction=2.0,
  )
  return (torso,) + (leg,) * num_legs


_INITIAL_SWIMMER = (
  InitialLimb(parent=-1, offset=(0.0, -1.0, 0.0), ext_start=0.0, radius=0.08),
  InitialLimb(
    parent=0,
    offset=(0.0, -1.0, 0.0),
    ext_start=0.0,
    radius=0.08,
    gear=150.0,
    axis=(0.0, 0.0, 1.0),
    joint_range_deg=100.0,
  ),
)

_COMMON_3D = dict(
  family="3d",
  max_children=2,
  max_depth=4,
  body_limit=29,
  topo_index_base=5,
  bounds=_BOUNDS_3D,
  design_root_offset=True,
  initial=_INITIAL_3D,
  density=5.0,
  root_sphere_radius=0.25,
  joint_armature=1.0,
  joint_damping=1.0,
  margin=0.01,
  condim=3,
  ground_friction=(1.0, 0.5, 0.5),
  robot_friction_rest=(0.5, 0.5),
  ctrl_cost_weight=1e-4,
  reset_qpos_noise=0.1,
  reset_qvel_noise=0.1,
  reset_root_z=0.4,
  design_root_z=0.4,
  control_log_std_init=-0.5,
)
_COMMON_PLANAR = dict(
  family="planar",
  max_depth=4,
  topo_index_base=5,
  bounds=_BOUNDS_PLANAR,
  design_root_offset=True,
  timestep=0.002,
  frame_skip=4,
  density=1000.0,
  joint_armature=1.0,
  joint_damping=1.0,
  margin=0.001,
  condim=1,
  ground_friction=(1.0, 0.005, 0.0001),
  solref=(0.02, 1.0),
  solimp=(0.8, 0.8, 0.01),
  ctrl_cost_weight=0.0,
  min_height=0.7,
  max_height=2.0,
  reset_qpos_noise=0.005,
  reset_qvel_noise=0.005,
  control_log_std_init=0.0,
)


def _crawler_like(name: str, **kw) -> TaskSpec:
  fields = dict(_COMMON_3D, name=name, timestep=0.01, min_height=0.0, max_height=2.0, max_tilt_deg=60.0)
  fields.update(kw)
  return TaskSpec(**fields)


def _walker(name: str, max_children: int, max_depth: int, body_limit: int) -> TaskSpec:
  return TaskSpec(
    **dict(
      _COMMON_PLANAR,
      name=name,
      max_children=max_children,
      max_depth=max_depth,
      body_limit=body_limit,
      initial=_planar_initial(2, 180.0),
      max_pitch_deg=60.0,
    )
  )


def _one_leg_planar(name: str, **kw) -> TaskSpec:
  return TaskSpec(**dict(_COMMON_PLANAR, name=name, max_children=3, body_limit=14, topo_index_base=4, **kw))


_TASKS: dict[str, TaskSpec] = {
  spec.name: spec
  for spec in (
    _crawler_like("crawler"),
    _crawler_like(
      "stepper",
      timestep=0.002,
      terrain="stairs",
      floor_half_size=30.0,
      floor_group=1,
      min_height=0.0,
      max_height=None,
      max_tilt_deg=90.0,
    ),
    _crawler_like(
      "stepper-hard",
      timestep=0.002,
      terrain="stairs_hard",
      floor_half_size=30.0,
      floor_group=1,
      min_height=0.0,
      max_height=None,
      max_tilt_deg=90.0,
    ),
    _crawler_like("pusher", has_cube=True, cube_lateral_weight=0.1, cube_proximity_weight=1.0),
    _one_leg_planar(
      "terraincrosser",
      initial=_planar_initial(1, 60.0),
      terrain="gap",
      min_height=1.0,
      max_pitch_deg=20.0,
      lift_step=0.05,
      control_log_std_init=-0.5,
    ),
    _one_leg_planar("cheetah", initial=_planar_initial(1, 360.0), max_pitch_deg=20.0),
    TaskSpec(
      name="swimmer",
      family="swimmer",
      max_children=3,
      max_depth=4,
      body_limit=14,
      topo_index_base=4,
      bounds=_BOUNDS_SWIMMER,
      design_root_offset=True,
      initial=_INITIAL_SWIMMER,
      timestep=0.01,
      density=1000.0,
      joint_armature=0.1,
      joint_damping=0.0,
      margin=0.001,
      condim=1,
      ground_friction=(1.0, 0.005, 0.0001),
      floor_z=-0.1,
      floor_half_size=40.0,
      fluid_density=4000.0,
      fluid_viscosity=0.1,
      ctrl_cost_weight=1e-4,
      min_height=None,
      max_height=None,
      check_finite=False,
      reset_qpos_noise=0.1,
      reset_qvel_noise=0.1,
      control_log_std_init=0.0,
    ),
    _walker("glider-regular", 1, 3, 5),
    _walker("glider-medium", 2, 3, 7),
    _walker("glider-hard", 3, 3, 9),
    _walker("walker-regular", 1, 4, 7),
    _walker("walker-medium", 2, 4, 15),
    _walker("walker-hard", 3, 4, 27),
  )
}

TASK_NAMES: tuple[str, ...] = tuple(_TASKS)
"""All registered task names, in the spec's table order."""


def get_task(name: str) -> TaskSpec:
  """The spec of task `name`; raises ValueError listing the valid names for an unknown one."""
  try:
    return _TASKS[name]
  except KeyError:
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASK_NAMES)}") from None


def paper_variant(spec: TaskSpec) -> TaskSpec:
  """The paper's version of a task where it disagrees with the code [11].

  Stepper(-Hard): dt 0.04 (timestep 0.01) and termination on the height above the local ground
  outside (0, 2) or tilt > 90 deg. Planar/Swimmer: the torso offset is frozen. Pusher: the cube
  point is the box centre. Other tasks are returned unchanged.
  """
  changes: dict = {}
  if spec.terrain in ("stairs", "stairs_hard"):
    changes.update(timestep=0.01, height_reference="ground", max_height=2.0, tilt_strict=True)
  if spec.family != "3d":
    changes.update(design_root_offset=False)
  if spec.has_cube:
    changes.update(cube_point="box_centre")
  return dataclasses.replace(spec, **changes)
