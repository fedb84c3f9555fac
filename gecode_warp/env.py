"""`CoDesignEnv`: N co-design episodes at once, each world with its own designed robot.

Every episode is the spec's sequence [2]: 5 topology steps, 1 attribute step, then up to 1000
control steps of `frame_skip` physics substeps. Worlds are independent: each has its own stage and
counters, terminates on its own and auto-resets into a new design episode. Physics runs for every
world each step; worlds in a design stage are held at rest and their physics result is discarded.
When a world finishes its attribute step its design is committed into the superset model
(`SupersetModel.commit`), the world is reset to the new body with the task's reset noise, and the
observation it gets back is already the control-stage one.

No `.item()`, `.cpu()` or Python loop over worlds or limbs runs in `reset`/`step`, and design
commits are masked fixed-size launches (`DesignConstants`). On CUDA the physics substeps replay
from a CUDA graph. With `step_graph=True` the whole step (physics substeps, our kernels, the
design commit, resets) is one CUDA graph instead, captured at the third step after two eager
warm-up steps and replayed on static action buffers. It matches the eager step on an H100
(`tests/test_cuda_graphs.py`); the trainer turns it on with CUDA, the env only when asked.
TerrainCrosser's raise-until-clear lift is a bisection over the raise count with a fixed number of collision passes
(see `_lift_until_clear`), so it needs no loop condition on the host either.

    env = CoDesignEnv("crawler", num_worlds=4096, device="cuda")
    obs = env.reset()
    for _ in range(1000):
      actions = EnvActions(
        topology=torch.randint(0, 3, (env.num_worlds, env.num_limbs), device=env.device),
        attributes=0.1 * torch.randn(env.num_worlds, env.num_limbs, 5, device=env.device),
        control=torch.randn(env.num_worlds, env.num_limbs, device=env.device),
      )
      obs, reward, terminated, truncated, info = env.step(actions)
      finished = info["episode_done"]                   # [N] bool
      returns = info["episode_return"][finished]        # returns of the episodes that ended
"""

from __future__ import annotations

import operator
from contextlib import contextmanager
from dataclasses import dataclass

import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from .design import DesignSpace, DesignState
from .devices import simulation_device
from .kernels.env_terms import (
  RootLayout,
  height_from_rays,
  height_ray_origins,
  lift_bisect,
  lift_candidate,
  make_ground_contact_kernel,
  make_observation_kernel,
  make_reward_kernel,
)
from .superset import DERIVED_FIELDS, DESIGN_FIELDS, SupersetModel
from .tasks import TaskSpec, get_task

STAGE_TOPOLOGY, STAGE_ATTRIBUTE, STAGE_CONTROL = 0, 1, 2
_REST_LIFT = 100.0
"""Design-stage worlds wait this far above their home pose, clear of every contact."""
_MAX_LIFTS = 100
"""TerrainCrosser raise-until-clear raises at most this many times by 0.05 m (5 m).

No finite state reaches the cap: a TerrainCrosser body ends at most 2.7 m below its root (3 limbs of |o| <= 0.71 m,
then ext_start <= 0.5 m and radius <= 0.08 m), so it bounds the search only for a non-finite design, which its first
control step terminates.
"""
_LIFT_PASSES = _MAX_LIFTS.bit_length()
"""Collision passes of the lift's bisection: they halve [0, _MAX_LIFTS] down to one raise count (2^7 > 101)."""
_EAGER_STEPS = 2
"""Steps run eagerly on CUDA before the step graph is captured (loading every kernel on the way)."""


def _integer(name: str, value) -> int:
  """`value` as a Python int (ints, numpy integers, 0-dim integer tensors); TypeError names anything else (bools
  too)."""
  try:
    if isinstance(value, bool | np.bool_):
      raise TypeError
    return operator.index(value)
  except TypeError:
    raise TypeError(f"{name} must be an integer, got {value!r}") from None


@dataclass
class EnvObs:
  """Observation of N worlds (L = S rows in creation order; tensors on `env.device`).

  The env writes these tensors in place each step: clone what you keep.

  Attributes:
    limb_obs: [N, L, D] float32, rows [depth one-hot | simulator block | latents] [6.1].
    limb_valid: [N, L] bool, the row holds a limb.
    limb_index: [N, L] int64, TopoPE path index (0 on padding).
    limb_depth: [N, L] int64, tree depth (0 on padding).
    stage: [N] int64, 0 topology, 1 attribute, 2 control.
    slot_of_row: [N, L] int64, superset slot of each row (0 on padding).
    slot_active: [N, S] bool, the design's active slots.
  """

  limb_obs: torch.Tensor
  limb_valid: torch.Tensor
  limb_index: torch.Tensor
  limb_depth: torch.Tensor
  stage: torch.Tensor
  slot_of_row: torch.Tensor
  slot_active: torch.Tensor

  def clone(self) -> EnvObs:
    return EnvObs(**{k: v.clone() for k, v in self.__dict__.items()})

  def copy_(self, other: EnvObs) -> None:
    """Copy every tensor of `other` into this one, in place."""
    for k, v in self.__dict__.items():
      v.copy_(getattr(other, k))


@dataclass
class EnvActions:
  """Per-limb actions of N worlds, rows in creation order; each world uses its stage's part.

  Attributes:
    topology: [N, L] integer class (1 add a child, 2 remove; 0, and any other value, is a no-op).
    attributes: [N, L, 5] real floating attribute deltas.
    control: [N, L] real floating motor commands (clipped to [-1, 1]; the root's row is ignored).

  Values are not checked on the host (that would synchronise every step): a non-finite motor command ends its
  world's episode like a non-finite state (terminated, reward 0), and non-finite attribute deltas give a non-finite
  body, whose first control step does the same. Autograd history is dropped (the env only reads the values).
  """

  topology: torch.Tensor
  attributes: torch.Tensor
  control: torch.Tensor


class CoDesignEnv:
  """Vectorised co-design environment of one task on one device.

  Args:
    task: task name or `TaskSpec`.
    num_worlds: N, episodes simulated at once.
    device: torch device ("cpu" runs on the Warp CPU device, "cuda[:i]" on that GPU).
    seed: seed of the reset noise.
    cuda_graph: replay the physics substeps from a CUDA graph (CUDA only).
    step_graph: replay the whole step from one CUDA graph instead (a ValueError without CUDA and
      `cuda_graph`); off unless asked (`TrainConfig` turns it on).
    nconmax, njmax: contact (pooled) and constraint-row capacity per world (see `SupersetModel`).
  """

  def __init__(
    self,
    task: str | TaskSpec,
    num_worlds: int,
    device: str | torch.device = "cpu",
    *,
    seed: int = 0,
    cuda_graph: bool = True,
    step_graph: bool = False,
    nconmax: int | None = None,
    njmax: int | None = None,
  ):
    if not isinstance(task, str | TaskSpec):
      raise TypeError(f"task must be a task name or a TaskSpec, got {type(task).__name__}")
    self.spec = get_task(task) if isinstance(task, str) else task
    num_worlds, seed = _integer("num_worlds", num_worlds), _integer("seed", seed)
    self.device = simulation_device(device)
    if step_graph and not (cuda_graph and self.device.type == "cuda"):
      raise ValueError(
        f"step_graph=True replays the step from a CUDA graph: it needs a CUDA device and cuda_graph=True, got device"
        f" {self.device} and cuda_graph={cuda_graph}"
      )
    self.space = DesignSpace(self.spec, self.device)
    self.sim = SupersetModel(self.space, num_worlds, nconmax=nconmax, njmax=njmax)
    self.num_worlds = num_worlds
    self.num_limbs = self.space.num_slots
    self.obs_dim = self.spec.obs_dim
    self._generator = torch.Generator(device=self.device).manual_seed(seed)
    self._build_buffers()
    self._build_kernels()
    self._stream = torch.cuda.Stream(self.device) if self.device.type == "cuda" else None
    graphs = cuda_graph and self.device.type == "cuda"
    self._step_graph_on = graphs and step_graph
    self._physics_graph_on = graphs and not self._step_graph_on
    self._physics_graph = None
    self._step_graph: torch.cuda.CUDAGraph | None = None
    self._step_out = None  # what the captured step returns (static tensors of the graph)
    self._eager_steps = 0
    n, L = num_worlds, self.num_limbs
    self._actions = EnvActions(  # the captured step's inputs
      topology=torch.zeros(n, L, dtype=torch.int64, device=self.device),
      attributes=torch.zeros(n, L, 5, device=self.device),
      control=torch.zeros(n, L, device=self.device),
    )

  # --------------------------------------------------------------------------------- set-up
  def _build_buffers(self) -> None:
    n, L, dev, sim = self.num_worlds, self.num_limbs, self.device, self.sim
    mjm = sim.mjm
    d = sim.data
    self.qpos, self.qvel = wp.to_torch(d.qpos), wp.to_torch(d.qvel)
    self.qacc, self.ctrl = wp.to_torch(d.qacc), wp.to_torch(d.ctrl)
    self.overflow = wp.to_torch(d.overflow)
    qpos0 = torch.as_tensor(mjm.qpos0, dtype=torch.float32, device=dev)
    self._qpos0 = qpos0
    rest = qpos0.clone()
    rest[2 if self.spec.family == "3d" else 1] += _REST_LIFT if self.spec.family != "swimmer" else 0.0
    self._rest_qpos = rest
    # per-coordinate slot (-1: root or cube) for the reset noise of active coordinates only
    qslot = torch.full((mjm.nq,), -1, dtype=torch.int64, device=dev)
    dslot = torch.full((mjm.nv,), -1, dtype=torch.int64, device=dev)
    hinge = sim.qpos_of_slot >= 0
    qslot[sim.qpos_of_slot[hinge]] = torch.nonzero(hinge).flatten()
    dslot[sim.dof_of_slot[hinge]] = torch.nonzero(hinge).flatten()
    self._qpos_slot, self._dof_slot = qslot, dslot
    act_slots = torch.nonzero(sim.actuator_of_slot >= 0).flatten()
    self._act_slots, self._act_ids = act_slots, sim.actuator_of_slot[act_slots]
    self.design = self.space.initial(n)
    self.stage = torch.zeros(n, dtype=torch.int64, device=dev)
    self.topology_steps = torch.zeros(n, dtype=torch.int64, device=dev)
    self.control_steps = torch.zeros(n, dtype=torch.int64, device=dev)
    self.episode_return = torch.zeros(n, dtype=torch.float32, device=dev)
    self.episode_length = torch.zeros(n, dtype=torch.int64, device=dev)
    # int32 / float32 buffers shared with the Warp kernels (zero-copy)
    self._stage32 = torch.zeros(n, dtype=torch.int32, device=dev)
    self._fresh32 = torch.ones(n, dtype=torch.int32, device=dev)
    self._control32 = torch.zeros(n, dtype=torch.int32, device=dev)
    self._slot_of_row32 = torch.zeros(n, L, dtype=torch.int32, device=dev)
    self._num_limbs32 = torch.zeros(n, dtype=torch.int32, device=dev)
    self._latent32 = torch.zeros(n, L, 5, dtype=torch.float32, device=dev)
    self._action32 = torch.zeros(n, L, dtype=torch.float32, device=dev)
    self._x_before = torch.zeros(n, dtype=torch.float32, device=dev)
    self._cube_before = torch.zeros(n, 2, dtype=torch.float32, device=dev)
    self._h_ground = torch.zeros(n, dtype=torch.float32, device=dev)
    self._reward = torch.zeros(n, dtype=torch.float32, device=dev)
    self._terminated32 = torch.zeros(n, dtype=torch.int32, device=dev)
    self._limb_obs = torch.zeros(n, L, self.obs_dim, dtype=torch.float32, device=dev)
    self._slot_depth32 = self.space.depth.to(torch.int32)
    self._slot_qpos32 = sim.qpos_of_slot.to(torch.int32)
    self._slot_dof32 = sim.dof_of_slot.to(torch.int32)
    self.obs = EnvObs(
      limb_obs=self._limb_obs,
      limb_valid=torch.zeros(n, L, dtype=torch.bool, device=dev),
      limb_index=torch.zeros(n, L, dtype=torch.int64, device=dev),
      limb_depth=torch.zeros(n, L, dtype=torch.int64, device=dev),
      stage=self.stage,
      slot_of_row=torch.zeros(n, L, dtype=torch.int64, device=dev),
      slot_active=self.design.slot_active,
    )
    self.final_obs = self.obs.clone()
    self._wp = {
      name: wp.from_torch(getattr(self, name))
      for name in (
        "_stage32",
        "_fresh32",
        "_control32",
        "_slot_of_row32",
        "_num_limbs32",
        "_latent32",
        "_action32",
        "_x_before",
        "_cube_before",
        "_h_ground",
        "_reward",
        "_terminated32",
        "_limb_obs",
        "_slot_depth32",
        "_slot_qpos32",
        "_slot_dof32",
      )
    }
    if self.spec.terrain in ("stairs", "stairs_hard"):
      self._ray_pnt = wp.zeros((n, 1), dtype=wp.vec3, device=sim.wp_device)
      self._ray_vec = wp.array(
        np.tile(np.array([[[0.0, 0.0, -1.0]]], np.float32), (n, 1, 1)), dtype=wp.vec3, device=sim.wp_device
      )
      self._ray_dist = wp.zeros((n, 1), dtype=float, device=sim.wp_device)
      self._ray_geom = wp.zeros((n, 1), dtype=int, device=sim.wp_device)
      self._ray_normal = wp.zeros((n, 1), dtype=wp.vec3, device=sim.wp_device)
      self._ray_exclude = wp.full(1, -1, dtype=int, device=sim.wp_device)
    if self.spec.lift_step is not None:
      self._touching = torch.zeros(n, dtype=torch.int32, device=dev)
      self._lift_mask = torch.zeros(n, dtype=torch.int32, device=dev)
      self._lift_low = torch.zeros(n, dtype=torch.int32, device=dev)
      self._lift_high = torch.zeros(n, dtype=torch.int32, device=dev)
      self._lift_root_z = torch.zeros(n, dtype=torch.float32, device=dev)
      for name in ("_touching", "_lift_mask", "_lift_low", "_lift_high", "_lift_root_z"):
        self._wp[name] = wp.from_torch(getattr(self, name))

  def _build_kernels(self) -> None:
    mjm = self.sim.mjm
    layout = RootLayout(cube_qpos=int(mjm.jnt_qposadr[mjm.joint("cube_x").id]) if self.spec.has_cube else -1)
    self._layout = layout
    self._obs_kernel = make_observation_kernel(self.spec, layout)
    self._reward_kernel = make_reward_kernel(self.spec, layout)
    if self.spec.lift_step is not None:
      from .scenes.terrain import terrain_xml  # ground geom names of the task's terrain

      names = terrain_xml(self.spec.terrain, ground_attrs="", floor_half_size=self.spec.floor_half_size).geom_names
      self._ground_kernel = make_ground_contact_kernel(tuple(mjm.geom(nm).id for nm in names))

  # ------------------------------------------------------------------------------------ API
  def reset(self) -> EnvObs:
    """Start a new design episode in every world; returns the stage-0 observations."""
    with self._on_stream():
      self._reset_worlds(torch.ones(self.num_worlds, dtype=torch.bool, device=self.device))
      self._observe()
    return self.obs

  @property
  def graph_mode(self) -> str | None:
    """What replays from a CUDA graph: "step" (the whole step), "physics" (its substeps) or None (all eager)."""
    return "step" if self._step_graph_on else "physics" if self._physics_graph_on else None

  def step(self, actions: EnvActions):
    """Advance every world by one transition of its own stage.

    Returns:
      obs: `EnvObs` after the step (auto-reset worlds show their new episode's first observation).
      reward: [N] float32 (0 for design steps).
      terminated: [N] bool, the episode ended by the task's termination rule, a non-finite state or a non-finite
        reward (see `EnvActions`).
      truncated: [N] bool, the 1000th control step completed.
      info: dict with "episode_done" [N] bool, "episode_return" [N] float32 and "episode_length"
        [N] int64 (valid where episode_done), "final_obs" (`EnvObs` of every world before the
        auto-reset; a buffer the env rewrites each step),
        "design_committed" [N] bool (worlds whose attribute step committed a new body), "non_finite"
        [N] bool (the episode ended on a non-finite state or reward: terminated, reward 0) and
        "physics_overflow" [N] int32, mujoco_warp's `OverflowType` bitmask of the world's episode
        (non-zero: contacts or constraint rows beyond `nconmax`/`njmax` were dropped; mujoco_warp
        also prints a warning).
    """
    self._check_actions(actions)
    actions = EnvActions(actions.topology.detach(), actions.attributes.detach(), actions.control.detach())
    with self._on_stream():
      if not self._step_graph_on:
        return self._step(actions)
      return self._graph_step(actions)

  def _graph_step(self, actions: EnvActions):
    """`_step` on the static action buffers: eagerly for the first `_EAGER_STEPS` (every kernel gets loaded), then
    captured once and replayed; the returned tensors are copies of the graph's outputs."""
    for name in ("topology", "attributes", "control"):
      getattr(self._actions, name).copy_(getattr(actions, name))
    if self._step_graph is None:
      if self._eager_steps < _EAGER_STEPS:
        self._eager_steps += 1
        return self._step(self._actions)
      graph = torch.cuda.CUDAGraph()
      graph.register_generator_state(self._generator)
      stream = wp.get_stream(self.sim.wp_device)  # the env stream, as `_on_stream` scoped it
      with torch.cuda.graph(graph, stream=self._stream, capture_error_mode="thread_local"):
        wp.capture_begin(stream=stream, external=True, force_module_load=False)
        try:
          self._step_out = self._step(self._actions)
        finally:
          wp.capture_end(stream=stream)
      self._step_graph = graph
    self._step_graph.replay()
    obs, reward, terminated, truncated, info = self._step_out
    info = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in info.items()}
    return obs, reward.clone(), terminated.clone(), truncated.clone(), info

  @contextmanager
  def _on_stream(self):
    """Run torch and Warp work of the env on one side stream (CUDA), ordered after the caller's."""
    if self._stream is None:
      yield
      return
    caller = torch.cuda.current_stream(self.device)
    self._stream.wait_stream(caller)
    with torch.cuda.stream(self._stream), wp.ScopedStream(wp.stream_from_torch(self._stream)):
      yield
    caller.wait_stream(self._stream)

  def _step(self, actions: EnvActions):
    n = self.num_worlds
    control = self.stage == STAGE_CONTROL
    topology = self.stage == STAGE_TOPOLOGY
    attribute = self.stage == STAGE_ATTRIBUTE
    # control: rows -> motors, clipped; design-stage worlds and padded rows (inactive slots' motors) get 0
    raw = actions.control.to(torch.float32)
    self._action32.copy_(torch.where(control[:, None] & self.obs.limb_valid, raw, 0.0))
    per_slot = self.space.rows_to_slots(self.design, self._action32)
    self.ctrl[:, self._act_ids] = per_slot[:, self._act_slots].clamp(-1.0, 1.0)
    self._x_before.copy_(self.qpos[:, 0])
    if self.spec.has_cube:
      self._cube_before.copy_(self.qpos[:, self._layout.cube_qpos : self._layout.cube_qpos + 2])
    self._physics()
    # design-stage worlds are held at rest
    self.qpos.copy_(torch.where(control[:, None], self.qpos, self._rest_qpos))
    self.qvel.copy_(torch.where(control[:, None], self.qvel, 0.0))
    # design steps
    state = self.space.apply_topology(self.design, actions.topology, worlds=topology)
    state = self.space.apply_attributes(state, actions.attributes, worlds=attribute)
    self._assign_design(state)
    self.topology_steps += topology.long()
    self.stage.copy_(
      torch.where(topology & (self.topology_steps >= self.spec.num_topology_steps), STAGE_ATTRIBUTE, self.stage)
    )
    self.sim.commit(self.design, attribute)
    self._reset_physics(attribute)
    self.stage.copy_(torch.where(attribute, STAGE_CONTROL, self.stage))
    self.control_steps.copy_(torch.where(attribute, 0, self.control_steps))
    # rewards and terminations of the control worlds, on their post-step state
    self._height()
    self._control32.copy_(control)
    wp.launch(
      self._reward_kernel,
      dim=n,
      device=self.sim.wp_device,
      inputs=[
        self._wp["_control32"],
        self._wp["_x_before"],
        self._wp["_cube_before"],
        self.sim.data.qpos,
        self.sim.data.qvel,
        self.sim.data.qacc,
        self._wp["_h_ground"],
        self._wp["_action32"],
        self._wp["_num_limbs32"],
      ],
      outputs=[self._wp["_reward"], self._wp["_terminated32"]],
    )
    reward = self._reward.clone()
    terminated = self._terminated32.bool() & control
    self.control_steps += control.long()
    truncated = control & ~terminated & (self.control_steps >= self.spec.max_control_steps)
    done = terminated | truncated
    self.episode_return += reward
    self.episode_length += 1
    self._fresh32.zero_()
    self._observe()
    self.final_obs.copy_(self.obs)
    info = {
      "episode_done": done,
      "episode_return": self.episode_return.clone(),
      "episode_length": self.episode_length.clone(),
      "final_obs": self.final_obs,
      "design_committed": attribute,
      "non_finite": (self._terminated32 == 2) & control,
      "physics_overflow": self.overflow.clone(),
    }
    self._reset_worlds(done)
    self._observe()
    return self.obs, reward, terminated, truncated, info

  def _state_tensors(self) -> dict[str, torch.Tensor]:
    """The live tensors that make up the env's state (physics, designs, counters)."""
    d = self.design
    return {
      "qpos": self.qpos,
      "qvel": self.qvel,
      "qacc_warmstart": wp.to_torch(self.sim.data.qacc_warmstart),
      "stage": self.stage,
      "topology_steps": self.topology_steps,
      "control_steps": self.control_steps,
      "episode_return": self.episode_return,
      "episode_length": self.episode_length,
      "fresh": self._fresh32,
      "h_ground": self._h_ground,
      "slot_active": d.slot_active,
      "latent": d.latent,
      "birth": d.birth,
      "next_birth": d.next_birth,
      "geom_active": self.sim.geom_active,
      **{f"model.{f}": self.sim.view(f) for f in DESIGN_FIELDS + DERIVED_FIELDS},
    }

  def state_dict(self) -> dict[str, torch.Tensor | str]:
    """Everything a resumed run needs to continue this env exactly (copies)."""
    out = {k: v.clone() for k, v in self._state_tensors().items()}
    out["generator"] = self._generator.get_state()
    out["task"] = repr(self.spec)
    return out

  def load_state_dict(self, state: dict[str, torch.Tensor | str]) -> None:
    """Restore `state_dict()` of an env of the same task spec and world count, the per-world model rows included;
    observations are recomputed. Keys, task, shapes, dtypes, counter ranges, design validity and the generator state
    are all checked before anything is copied."""
    targets = self._state_tensors()
    keys = set(targets) | {"generator", "task"}
    if set(state) != keys:
      raise KeyError(f"env state lacks {sorted(keys - set(state))} and has extra {sorted(set(state) - keys)}")
    if state["task"] != repr(self.spec):
      raise ValueError(f"env state is not of this env's task spec ({self.spec.name!r}): another task or variant")
    for k, t in targets.items():
      if state[k].shape != t.shape or state[k].dtype != t.dtype:
        raise ValueError(
          f"env state {k!r} is {state[k].dtype} {list(state[k].shape)}, this env needs {t.dtype} {list(t.shape)}"
        )
    self._check_state_values(state)
    generator = torch.Generator(device=self.device)
    generator.set_state(state["generator"])  # raises on a state of another generator kind
    with self._on_stream():
      for k, t in targets.items():
        t.copy_(state[k])
      self._generator.set_state(state["generator"])
      self._observe()

  def _check_state_values(self, state: dict[str, torch.Tensor | str]) -> None:
    """ValueError naming the first counter out of its range, the first world whose counters no episode reaches
    together, or an invalid design (host sync: loading only). Between steps a world is in stage 0 after fewer than T
    topology steps, in stages 1 and 2 after T; it counts control steps (fewer than the limit: the last one resets it)
    only in stage 2; its episode length is its topology steps, plus its attribute step and control steps in stage 2."""
    spec, top = self.spec, self.spec.num_topology_steps
    ranges = {
      "stage": (STAGE_TOPOLOGY, STAGE_CONTROL),
      "topology_steps": (0, top),
      "control_steps": (0, spec.max_control_steps - 1),
      "episode_length": (0, top + spec.max_control_steps),
    }
    for k, (lo, hi) in ranges.items():
      bad = (state[k] < lo) | (state[k] > hi)
      if bad.any():
        w = int(torch.nonzero(bad)[0])
        raise ValueError(f"env state {k!r} of world {w} is {int(state[k][w])}, outside [{lo}, {hi}]")
    stage, topology, control = state["stage"], state["topology_steps"], state["control_steps"]
    in_control = stage == STAGE_CONTROL
    bad = (stage == STAGE_TOPOLOGY) != (topology < top)
    bad |= ~in_control & (control != 0)
    bad |= state["episode_length"] != topology + torch.where(in_control, 1 + control, 0)
    if bad.any():
      w = int(torch.nonzero(bad)[0])
      counters = ", ".join(f"{k} {int(state[k][w])}" for k in ranges)
      raise ValueError(
        f"env state of world {w} has {counters}, which no episode reaches together (stage 0 after fewer than {top}"
        f" topology steps, stages 1 and 2 after {top}; control steps only in stage 2; episode_length = topology_steps"
        " + 1 + control_steps in stage 2, topology_steps before)"
      )
    self.space.check_valid(DesignState(state["slot_active"], state["latent"], state["birth"], state["next_birth"]))

  # -------------------------------------------------------------------------------- internals
  def _assign_design(self, state) -> None:
    d = self.design
    d.slot_active.copy_(state.slot_active)
    d.latent.copy_(state.latent)
    d.birth.copy_(state.birth)
    d.next_birth.copy_(state.next_birth)

  def _reset_worlds(self, worlds: torch.Tensor) -> None:
    """New design episodes in `worlds` ([N] bool): initial design, stage 0, physics at rest."""
    self.space.reset_worlds(self.design, worlds)
    zero = torch.zeros((), dtype=torch.int64, device=self.device)
    for counter in (self.stage, self.topology_steps, self.control_steps, self.episode_length):
      counter.copy_(torch.where(worlds, zero, counter))
    self.episode_return.copy_(torch.where(worlds, 0.0, self.episode_return))
    self._fresh32.copy_(torch.where(worlds, 1, self._fresh32))
    self.qpos.copy_(torch.where(worlds[:, None], self._rest_qpos, self.qpos))
    self.qvel.copy_(torch.where(worlds[:, None], 0.0, self.qvel))
    self.overflow.copy_(torch.where(worlds, 0, self.overflow))

  def _reset_physics(self, worlds: torch.Tensor) -> None:
    """The execution reset of `worlds` [N] bool with the task's noise [8]; absent joints stay 0."""
    spec, n = self.spec, self.num_worlds
    g = self._generator
    active = self.design.slot_active
    q_on = (self._qpos_slot < 0) | active[:, self._qpos_slot.clamp(min=0)]
    v_on = (self._dof_slot < 0) | active[:, self._dof_slot.clamp(min=0)]
    q_noise = (2.0 * torch.rand(n, self.qpos.shape[1], generator=g, device=self.device) - 1.0) * spec.reset_qpos_noise
    v_noise = (2.0 * torch.rand(n, self.qvel.shape[1], generator=g, device=self.device) - 1.0) * spec.reset_qvel_noise
    qpos = self._qpos0 + torch.where(q_on, q_noise, 0.0)
    if spec.reset_root_z is not None:
      qpos[:, 2] = spec.reset_root_z
    self.qpos.copy_(torch.where(worlds[:, None], qpos, self.qpos))
    self.qvel.copy_(torch.where(worlds[:, None], torch.where(v_on, v_noise, 0.0), self.qvel))
    if spec.lift_step is not None:
      self._lift_until_clear(worlds)

  def _lift_until_clear(self, worlds: torch.Tensor) -> None:
    """Raise z by lift_step while any ground contact exists, for `worlds` only: the first clear raise count k.

    Raising a body only moves its geoms up, and the ground is heightfields (no overhang) whose base, at -1.6 m, lies
    below every geom a design can reach (at most 2.7 m below the root's reset height 1.25 m, see `_MAX_LIFTS`), so
    whether the body touches the ground is monotone in k. Bisection over [0, _MAX_LIFTS] then finds the same first
    clear k as raising one step at a time, in a fixed `_LIFT_PASSES` collision passes and no host sync.
    """
    m, d, w = self.sim.model, self.sim.data, self._wp
    self._lift_mask.copy_(worlds)
    self._lift_root_z.copy_(self.qpos[:, 1])
    self._lift_low.zero_()
    self._lift_high.fill_(_MAX_LIFTS)
    lift = self.spec.lift_step
    candidate = (w["_lift_mask"], w["_lift_root_z"], w["_lift_low"], w["_lift_high"], lift)
    bounds = {"inputs": [w["_lift_mask"], w["_touching"]], "outputs": [w["_lift_low"], w["_lift_high"]]}
    with wp.ScopedDevice(self.sim.wp_device):
      for _ in range(_LIFT_PASSES):
        wp.launch(lift_candidate, dim=self.num_worlds, inputs=candidate, outputs=[d.qpos])
        w["_touching"].zero_()
        mjw.kinematics(m, d)
        mjw.collision(m, d)
        wp.launch(
          self._ground_kernel,
          dim=d.naconmax,
          inputs=[d.nacon, d.contact.geom, d.contact.worldid, d.contact.type, w["_lift_mask"]],
          outputs=[w["_touching"]],
        )
        wp.launch(lift_bisect, dim=self.num_worlds, **bounds)
      wp.launch(lift_candidate, dim=self.num_worlds, inputs=candidate, outputs=[d.qpos])

  def _physics(self) -> None:
    """frame_skip substeps of mujoco_warp for all worlds (inside the step graph, or a graph of their own)."""
    m, d = self.sim.model, self.sim.data
    with wp.ScopedDevice(self.sim.wp_device):
      if not self._physics_graph_on:
        for _ in range(self.spec.frame_skip):
          mjw.step(m, d)
        return
      if self._physics_graph is None:
        for _ in range(self.spec.frame_skip):  # warm up: compile and load every kernel
          mjw.step(m, d)
        with wp.ScopedCapture() as capture:
          for _ in range(self.spec.frame_skip):
            mjw.step(m, d)
        self._physics_graph = capture.graph
      wp.capture_launch(self._physics_graph)

  def _height(self) -> None:
    """Stepper: root height above the terrain by a downward ray against group-1 geoms [9.2]."""
    if self.spec.terrain not in ("stairs", "stairs_hard"):
      return
    m, d, dev = self.sim.model, self.sim.data, self.sim.wp_device
    wp.launch(height_ray_origins, dim=self.num_worlds, inputs=[d.qpos], outputs=[self._ray_pnt], device=dev)
    with wp.ScopedDevice(dev):
      mjw.rays(
        m,
        d,
        self._ray_pnt,
        self._ray_vec,
        wp.types.vector(6, wp.uint8)(0, 1, 0, 0, 0, 0),
        True,
        self._ray_exclude,
        self._ray_dist,
        self._ray_geom,
        self._ray_normal,
      )
    wp.launch(
      height_from_rays, dim=self.num_worlds, inputs=[self._ray_dist], outputs=[self._wp["_h_ground"]], device=dev
    )

  def _observe(self) -> None:
    """Fill `self.obs` from the designs and the physics state."""
    slot_of_row, valid = self.space.limb_rows(self.design)
    o = self.obs
    o.slot_of_row.copy_(slot_of_row)
    o.limb_valid.copy_(valid)
    o.limb_index.copy_(torch.where(valid, self.space.path_index[slot_of_row], 0))
    o.limb_depth.copy_(torch.where(valid, self.space.depth[slot_of_row], 0))
    self._slot_of_row32.copy_(slot_of_row)
    self._num_limbs32.copy_(valid.sum(1))
    self._latent32.copy_(self.design.latent)
    self._stage32.copy_(self.stage)
    w = self._wp
    wp.launch(
      self._obs_kernel,
      dim=(self.num_worlds, self.num_limbs),
      device=self.sim.wp_device,
      inputs=[
        w["_stage32"],
        w["_fresh32"],
        self.sim.data.qpos,
        self.sim.data.qvel,
        w["_h_ground"],
        w["_slot_of_row32"],
        w["_num_limbs32"],
        w["_latent32"],
        w["_slot_depth32"],
        w["_slot_qpos32"],
        w["_slot_dof32"],
      ],
      outputs=[w["_limb_obs"]],
    )

  def _check_actions(self, actions: EnvActions) -> None:
    if not isinstance(actions, EnvActions):
      raise TypeError(f"actions must be an EnvActions, got {type(actions).__name__}")
    n, L = self.num_worlds, self.num_limbs
    for name, shape in (("topology", (n, L)), ("attributes", (n, L, 5)), ("control", (n, L))):
      t = getattr(actions, name)
      if not isinstance(t, torch.Tensor):
        raise TypeError(f"actions.{name} must be a torch.Tensor, got {type(t).__name__}")
      if tuple(t.shape) != shape:
        raise ValueError(f"actions.{name} must have shape {list(shape)}, got {list(t.shape)}")
      if t.device != self.device:
        raise ValueError(f"actions.{name} is on {t.device}, the env is on {self.device}")
    topology = actions.topology.dtype
    if topology.is_floating_point or topology.is_complex or topology == torch.bool:
      raise ValueError(f"actions.topology must be an integer tensor, got {topology}")
    for name in ("attributes", "control"):
      if not getattr(actions, name).is_floating_point():
        raise ValueError(f"actions.{name} must be a real floating tensor, got {getattr(actions, name).dtype}")
