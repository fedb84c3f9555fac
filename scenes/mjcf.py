"""MJCF text of a task's scene from one design's per-slot values [7, 9].

One generator, three uses:
* `native`: only the active limbs, inertia from the geoms: the standalone robot a user exports
  and the tests' oracle.
* `slot` (superset): every slot of the task's slot tree; absent slots are a tiny capsule at the
  joint anchor with an explicit negligible inertial (the compiler rejects zero mass; the writer
  sets 0), so every design compiles to the same structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import terrain

ABSENT_GEOM_SIZE = 1e-4
"""Radius and half-length of the tiny capsule an absent slot carries at its joint anchor."""
ABSENT_MASS = 1e-6
ABSENT_INERTIA = 1e-9


@dataclass(frozen=True)
class SceneDesign:
  """One world's design as per-slot numpy values (float64), slot order of the task's tree.

  Attributes:
    active: [S] bool; body_pos: [S, 3] in the parent frame; fromto: [S, 6] capsule in the body
    frame (3D root: unused, a sphere); radius: [S]; gear: [S] (root unused).
  """

  active: np.ndarray
  body_pos: np.ndarray
  fromto: np.ndarray
  radius: np.ndarray
  gear: np.ndarray


def _f(*values: float) -> str:
  return " ".join(repr(float(v)) for v in values)


def _contact_attrs(spec, *, robot: bool) -> str:
  """Contact attributes of robot or ground geoms of `spec` (a TaskSpec) [7]."""
  attrs = [f'margin="{_f(spec.contact_margin)}"']
  if spec.solref is not None:
    attrs.append(f'solref="{_f(*spec.solref)}" solimp="{_f(*spec.solimp)}"')
  if robot:
    attrs.append(f'contype="1" conaffinity="0" condim="{spec.condim}" density="{_f(spec.density)}"')
  else:
    conaffinity = 0 if spec.family == "swimmer" else 1
    attrs.append(
      f'contype="1" conaffinity="{conaffinity}" condim="{spec.ground_condim}" friction="{_f(*spec.ground_friction)}"'
    )
  return " ".join(attrs)


def _root_joints(spec) -> list[str]:
  if spec.family == "3d":
    return ['<freejoint name="root"/>']
  joint = f'armature="{_f(spec.joint_armature if spec.family == "swimmer" else 0.0)}" damping="0" stiffness="0" limited="false"'
  if spec.family == "planar":
    return [
      f'<joint name="rootx" type="slide" axis="1 0 0" {joint}/>',
      f'<joint name="rootz" type="slide" axis="0 0 1" ref="1.25" {joint}/>',
      f'<joint name="rooty" type="hinge" axis="0 1 0" {joint}/>',
    ]
  return [
    f'<joint name="slider1" type="slide" axis="1 0 0" {joint}/>',
    f'<joint name="slider2" type="slide" axis="0 1 0" {joint}/>',
    f'<joint name="rot" type="hinge" axis="0 0 1" {joint}/>',
  ]


def scene_mjcf(spec, tree, design: SceneDesign, *, mode: str = "native", model_name: str | None = None) -> str:
  """MJCF text of `design` for task `spec` with slot tree `tree` (see module doc for `mode`)."""
  if mode not in ("native", "slot"):
    raise ValueError(f"mode must be 'native' or 'slot', got {mode!r}")
  robot_contact = _contact_attrs(spec, robot=True)
  rest = _f(*spec.robot_friction_rest)
  motors: list[str] = []

  def body_xml(slot: int, indent: str) -> list[str]:
    active = bool(design.active[slot])
    name = tree.names[slot]
    lines = [f'{indent}<body name="{name}" pos="{_f(*design.body_pos[slot])}">']
    inner = indent + "  "
    if slot == 0:
      lines += [inner + j for j in _root_joints(spec)]
    else:
      limb = spec.initial[list(tree.initial_slots).index(int(tree.ancestor1[slot]))]
      axis, rng = limb.axis, limb.joint_range_deg
      lines.append(
        f'{inner}<joint name="{name}_joint" type="hinge" pos="0 0 0" axis="{_f(*axis)}" '
        f'range="{_f(-rng, rng)}" limited="true" armature="{_f(spec.joint_armature)}" '
        f'damping="{_f(spec.joint_damping)}"/>'
      )
      motors.append(
        f'<motor name="{name}_joint" joint="{name}_joint" gear="{_f(design.gear[slot] if active else 0.0)}" '
        f'ctrllimited="true" ctrlrange="-1 1"/>'
      )
    friction = spec.initial[0].friction if slot == 0 else spec.initial[int(tree.initial_slots[1])].friction
    geom = f'name="{name}_geom" friction="{_f(friction)} {rest}" {robot_contact}'
    if not active:
      lines.append(f'{inner}<geom {geom} type="capsule" size="{_f(ABSENT_GEOM_SIZE, ABSENT_GEOM_SIZE)}"/>')
      lines.append(f'{inner}<inertial pos="0 0 0" mass="{_f(ABSENT_MASS)}" diaginertia="{_f(*[ABSENT_INERTIA] * 3)}"/>')
    elif slot == 0 and spec.family == "3d":
      lines.append(f'{inner}<geom {geom} type="sphere" pos="0 0 0" size="{_f(design.radius[0])}"/>')
    else:
      lines.append(
        f'{inner}<geom {geom} type="capsule" fromto="{_f(*design.fromto[slot])}" size="{_f(design.radius[slot])}"/>'
      )
    for child in tree.children[slot]:
      if child >= 0 and (mode == "slot" or design.active[child]):
        lines += body_xml(int(child), inner)
    lines.append(f"{indent}</body>")
    return lines

  robot = body_xml(0, "    ")
  ground = terrain.terrain_xml(
    spec.terrain,
    ground_attrs=_contact_attrs(spec, robot=False),
    floor_half_size=spec.floor_half_size,
    floor_group=spec.floor_group,
    floor_z=spec.floor_z,
  )
  fluid = (
    f' density="{_f(spec.fluid_density)}" viscosity="{_f(spec.fluid_viscosity)}"'
    if spec.fluid_density or spec.fluid_viscosity
    else ""
  )
  cube = []
  if spec.has_cube:
    joint = 'limited="true" damping="5" armature="1"'
    cube = [
      '    <body name="cube" pos="0 0 0">',
      f'      <joint name="cube_x" type="slide" axis="1 0 0" range="0 200" {joint}/>',
      f'      <joint name="cube_y" type="slide" axis="0 1 0" range="-100 100" {joint}/>',
      f'      <geom name="cube_geom" type="box" size="1 1 1" pos="1.2 0 1.02" density="1" friction="0 0 0" '
      f'contype="1" conaffinity="1" condim="3" margin="{_f(spec.contact_margin)}"/>',
      "    </body>",
    ]
  parts = [
    f'<mujoco model="{model_name or spec.name}">',
    '  <compiler angle="degree" inertiafromgeom="auto"/>',
    f'  <option timestep="{_f(spec.timestep)}" integrator="{spec.integrator}"{fluid}/>',
    f"  <asset>{ground.assets}</asset>" if ground.assets else "",
    "  <worldbody>",
    ground.geoms,
    *robot,
    *cube,
    "  </worldbody>",
    "  <actuator>",
    *["    " + m for m in motors],
    "  </actuator>",
    "</mujoco>",
  ]
  return "\n".join(p for p in parts if p) + "\n"
