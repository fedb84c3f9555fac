"""Thin adapters from `CoDesignEnv` to two RL ecosystems' vectorised-environment contracts.

* `GymVectorEnv`: a `gymnasium.vector.VectorEnv` (gymnasium 1.x API) with numpy observations and
  actions and `AutoresetMode.SAME_STEP` autoreset, the mode `CoDesignEnv` itself implements.
* `RslRlVecEnv`: the VecEnv duck type of rsl_rl 2.x (v2.0.0 - v2.3.3, the releases whose
  `get_observations()` returns `(obs, extras)` with `extras["observations"]`), all torch on the env's
  device. rsl_rl 3.0+ returns a `TensorDict` of observation groups instead; this adapter does not
  implement that API.

Flat rsl_rl action layout: `[N, L * 7]`, read as `[N, L, 7]` with, per limb row (creation order),
column 0 the motor command, columns 1-5 the attribute deltas and column 6 the topology class as a
float, rounded to the nearest class (halves to even) and clamped to {0 no-op, 1 add a child, 2 remove}
as a Gaussian policy's continuous actions are clipped to their range; NaN is a no-op. `flat_to_env_actions` and
`env_actions_to_flat` convert between this layout and `EnvActions`.

    env = CoDesignEnv("cheetah", num_worlds=4096, device="cuda")
    rsl_env = RslRlVecEnv(env)                        # rsl_rl OnPolicyRunner(rsl_env, cfg, ...)
    gym_env = GymVectorEnv(CoDesignEnv("cheetah", 8))  # gymnasium vector API, numpy on the host
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from .env import CoDesignEnv, EnvActions, EnvObs

ACTION_COLUMNS = 7
"""Columns per limb row of the flat action layout: control, 5 attribute deltas, topology class."""
NUM_TOPOLOGY_CLASSES = 3
"""Topology classes: 0 no-op, 1 add a child, 2 remove."""
MAX_LIMB_INDEX = 255
"""Upper bound of the `limb_index` observation space (TopoPE path index)."""
ATTRIBUTE_DELTA_BOUND = 2.0
"""Bound of the attribute action Box: latents live in [-1, 1] and are re-projected with a period of
4, so deltas in [-2, 2] reach every latent value (the env itself accepts any real delta)."""
OBS_KEYS = ("limb_obs", "limb_valid", "limb_index", "limb_depth", "stage", "slot_of_row", "slot_active")
"""The `EnvObs` fields, in declaration order."""


# ---------------------------------------------------------------------------------- actions
def flat_to_env_actions(actions: torch.Tensor, num_limbs: int, num_worlds: int | None = None) -> EnvActions:
  """Split a flat action tensor into `EnvActions` (no host round-trip).

  Args:
    actions: [N, L * 7] float, per limb row [control, 5 attribute deltas, topology class as float].
    num_limbs: L.
    num_worlds: N, checked when given.

  Returns:
    `EnvActions` with topology [N, L] int64 (round, clamp to [0, 2], NaN to 0), attributes [N, L, 5]
    float32 and control [N, L] float32, on `actions.device`.
  """
  if not isinstance(actions, torch.Tensor):
    raise TypeError(f"actions must be a torch.Tensor, got {type(actions).__name__}")
  columns = num_limbs * ACTION_COLUMNS
  wrong_rows = num_worlds is not None and actions.ndim == 2 and actions.shape[0] != num_worlds
  if actions.ndim != 2 or actions.shape[1] != columns or wrong_rows:
    rows = "N" if num_worlds is None else num_worlds
    raise ValueError(f"actions must have shape [{rows}, {columns}], got {list(actions.shape)}")
  a = actions.to(torch.float32).reshape(actions.shape[0], num_limbs, ACTION_COLUMNS)
  return EnvActions(
    topology=a[..., 6].nan_to_num(0.0).round().clamp(0, NUM_TOPOLOGY_CLASSES - 1).to(torch.int64),
    attributes=a[..., 1:6].contiguous(),
    control=a[..., 0].contiguous(),
  )


def env_actions_to_flat(actions: EnvActions) -> torch.Tensor:
  """The inverse of `flat_to_env_actions`: `EnvActions` -> [N, L * 7] float32."""
  parts = (actions.control[..., None], actions.attributes, actions.topology[..., None])
  return torch.cat([p.to(torch.float32) for p in parts], dim=-1).flatten(1)


# -------------------------------------------------------------------------------- gymnasium
def _to_numpy(t: torch.Tensor) -> np.ndarray:
  """A host copy that shares no memory with `t` (the env rewrites its tensors in place)."""
  return t.detach().to("cpu", copy=True).numpy()


class GymVectorEnv(gym.vector.VectorEnv):
  """`gymnasium.vector.VectorEnv` view of a `CoDesignEnv` (numpy at the interface).

  Not the hot path: every `reset`/`step` copies observations and results to the host and
  synchronises the device. Train at scale through `CoDesignEnv` or `RslRlVecEnv` directly; this
  adapter exists for gymnasium tooling, checkers and small experiments.

  Spaces (one world; L = env.num_limbs = S slots, D = env.obs_dim):
    observation: Dict with limb_obs Box (L, D) float32, limb_valid Box (L,) bool, limb_index Box (L,)
      int64 in [0, 255], limb_depth Box (L,) int64 in [0, max depth], stage Discrete(3),
      slot_of_row Box (L,) int64 in [0, S - 1], slot_active Box (S,) bool.
    action: Dict with topology MultiDiscrete([3] * L), attributes Box (L, 5) float32 in [-2, 2] and
      control Box (L,) float32 in [-1, 1] (the env clips control to that range itself).
  `observation_space` / `action_space` are the `batch_space` of these over N worlds.

  Autoreset is `AutoresetMode.SAME_STEP`, as `CoDesignEnv` resets finished worlds inside `step`:
  the returned observation of a finished world is its next episode's first (stage-0) observation,
  and `infos` then holds, following `SyncVectorEnv`:
    "final_obs": object array [N], the finished worlds' last observation (a single-world dict), None
      elsewhere; "_final_obs": [N] bool mask.
    "final_info": {"episode_return": [N] float64, "episode_length": [N] int64, with "_episode_return"
      / "_episode_length" masks}; "_final_info": [N] bool mask.
  Every step's `infos` also has "design_committed" [N] bool (worlds whose attribute step committed a
  new body this step) with an all-true "_design_committed" mask.

  Args:
    env: the wrapped `CoDesignEnv` (used as is; `reset` resets all its worlds).
  """

  def __init__(self, env: CoDesignEnv):
    self.env = env
    n, L, S, D = env.num_worlds, env.num_limbs, env.space.num_slots, env.obs_dim
    max_index = int(env.space.path_index.max())
    if max_index > MAX_LIMB_INDEX:
      raise ValueError(f"task {env.spec.name!r} has limb indices up to {max_index} > {MAX_LIMB_INDEX}")
    self.num_envs = n
    self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}
    self.render_mode = None
    self.single_observation_space = spaces.Dict(
      {
        "limb_obs": spaces.Box(-np.inf, np.inf, (L, D), np.float32),
        "limb_valid": spaces.Box(0, 1, (L,), np.bool_),
        "limb_index": spaces.Box(0, MAX_LIMB_INDEX, (L,), np.int64),
        "limb_depth": spaces.Box(0, int(env.space.depth.max()), (L,), np.int64),
        "stage": spaces.Discrete(3),
        "slot_of_row": spaces.Box(0, S - 1, (L,), np.int64),
        "slot_active": spaces.Box(0, 1, (S,), np.bool_),
      }
    )
    self.single_action_space = spaces.Dict(
      {
        "topology": spaces.MultiDiscrete([NUM_TOPOLOGY_CLASSES] * L),
        "attributes": spaces.Box(-ATTRIBUTE_DELTA_BOUND, ATTRIBUTE_DELTA_BOUND, (L, 5), np.float32),
        "control": spaces.Box(-1.0, 1.0, (L,), np.float32),
      }
    )
    self.observation_space = batch_space(self.single_observation_space, n)
    self.action_space = batch_space(self.single_action_space, n)

  def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
    """Start a new design episode in every world.

    Args:
      seed: reseeds `np_random` and the env's reset-noise generator.
      options: accepted and ignored.

    Returns:
      obs: dict of numpy arrays, each [N, ...] (see the class docstring); info: {}.
    """
    super().reset(seed=seed)
    if seed is not None:
      self.env._generator.manual_seed(int(seed))
    return self._observations(self.env.reset()), {}

  def step(self, actions: dict[str, np.ndarray]):
    """One transition of every world (each in its own stage), with same-step autoreset.

    Args:
      actions: dict with exactly "topology" [N, L] integers in {0, 1, 2}, "attributes" [N, L, 5] and "control"
        [N, L] finite reals (checked here, on the host; ValueError names what breaks these rules). Values outside
        the Boxes are passed on as they are: the env clips control to [-1, 1] and takes any attribute delta.

    Returns:
      obs: dict of numpy arrays [N, ...]; rewards [N] float64; terminations [N] bool;
      truncations [N] bool; infos (see the class docstring).
    """
    obs, reward, terminated, truncated, info = self.env.step(self._env_actions(actions))
    observations = self._observations(obs)
    rewards = _to_numpy(reward).astype(np.float64)
    terminations, truncations = _to_numpy(terminated), _to_numpy(truncated)
    infos: dict[str, Any] = {
      "design_committed": _to_numpy(info["design_committed"]),
      "_design_committed": np.ones(self.num_envs, dtype=np.bool_),
    }
    done = terminations | truncations
    if done.any():
      final = self._observations(info["final_obs"])
      final_obs = np.full(self.num_envs, None, dtype=object)
      for i in np.flatnonzero(done):
        final_obs[i] = {key: value[i].copy() for key, value in final.items()}
      infos["final_obs"], infos["_final_obs"] = final_obs, done.copy()
      infos["final_info"] = {
        "episode_return": np.where(done, _to_numpy(info["episode_return"]).astype(np.float64), 0.0),
        "_episode_return": done.copy(),
        "episode_length": np.where(done, _to_numpy(info["episode_length"]), 0),
        "_episode_length": done.copy(),
      }
      infos["_final_info"] = done.copy()
    return observations, rewards, terminations, truncations, infos

  def _env_actions(self, actions: dict[str, np.ndarray]) -> EnvActions:
    """Host-checked numpy actions -> `EnvActions` on the env's device."""
    if not isinstance(actions, dict) or set(actions) != {"topology", "attributes", "control"}:
      keys = sorted(actions) if isinstance(actions, dict) else type(actions).__name__
      raise ValueError(f"actions must be a dict of topology, attributes and control, got {keys}")
    arrays = {k: np.asarray(v) for k, v in actions.items()}
    topology = arrays["topology"]
    if topology.dtype.kind not in "iuf":
      raise ValueError(f"actions['topology'] must hold the classes 0, 1, 2, got dtype {topology.dtype}")
    bad = topology[~np.isin(topology, range(NUM_TOPOLOGY_CLASSES))]
    if bad.size:
      raise ValueError(f"actions['topology'] must hold the classes 0, 1, 2, got {np.unique(bad)[:8]}")
    for key in ("attributes", "control"):
      if arrays[key].dtype.kind not in "iuf" or not np.isfinite(arrays[key]).all():
        raise ValueError(f"actions[{key!r}] must be finite reals, got {arrays[key].dtype} with non-finite values")
    dev = self.env.device
    return EnvActions(
      topology=torch.as_tensor(topology.astype(np.int64), device=dev),
      attributes=torch.as_tensor(arrays["attributes"].astype(np.float32), device=dev),
      control=torch.as_tensor(arrays["control"].astype(np.float32), device=dev),
    )

  @staticmethod
  def _observations(obs: EnvObs) -> dict[str, np.ndarray]:
    """`EnvObs` -> dict of fresh numpy arrays (stage [N] int64, the others [N, ...])."""
    return {key: _to_numpy(getattr(obs, key)) for key in OBS_KEYS}


# ----------------------------------------------------------------------------------- rsl_rl
class RslRlVecEnv:
  """rsl_rl 2.x `VecEnv` over a `CoDesignEnv` (duck-typed; rsl_rl is not a dependency).

  Follows `rsl_rl/env/vec_env.py` of rsl_rl v2.0.0 - v2.3.3 and its `OnPolicyRunner`:
    `get_observations()` / `reset()` -> `(obs, extras)`, `step(actions)` -> `(obs, rewards, dones,
    extras)`, attributes num_envs, num_obs, num_actions, max_episode_length, episode_length_buf,
    device, cfg.

  Tensors (N worlds, L limb rows, D = env.obs_dim), all on `env.device`, freshly allocated each
  call (rsl_rl keeps references to them across steps, the env rewrites its own buffers in place):
    obs: [N, L * D] float32, `limb_obs` flattened row-major.
    rewards: [N] float32 (0 for design steps).
    dones: [N] int64, terminated | truncated (the dtype of legged_gym's `reset_buf` and Isaac Lab's
      rsl_rl wrapper; rsl_rl tests `dones > 0`).
    extras["observations"]: {"policy": obs, "limb_obs": [N, L, D], "limb_valid": [N, L] bool,
      "limb_index": [N, L] int64, "limb_depth": [N, L] int64, "stage": [N] int64, "slot_of_row":
      [N, L] int64, "slot_active": [N, S] bool}; no "critic" key, so rsl_rl's critic reads `obs`.
    extras["time_outs"]: [N] bool, truncated (the 1000th control step), for value bootstrapping.
    No extras["log"]: rsl_rl's runner appends it every step and averages over the rollout, so it
      would need the finished episodes' values (a data-dependent count, a host sync); the runner's
      own "Mean reward" / "Mean episode length" come from rewards and dones and are exact.
  `step` runs no host round-trip (no `.item()`, no boolean indexing). Design steps count towards the
  episode length, so `max_episode_length` = 5 + 1 + 1000 steps and `episode_length_buf` is the env's
  own per-world step counter (copied in after each step; rsl_rl's `init_at_random_ep_len` may
  overwrite it, but episodes still end by the env's own control-step count).

  Args:
    env: the wrapped `CoDesignEnv`; it is reset here (rsl_rl's runner only calls `get_observations`).
  """

  def __init__(self, env: CoDesignEnv):
    self.env = env
    spec = env.spec
    self.num_envs = env.num_worlds
    self.num_limbs = env.num_limbs
    self.num_obs = env.num_limbs * env.obs_dim
    self.num_actions = env.num_limbs * ACTION_COLUMNS
    self.max_episode_length = spec.num_topology_steps + spec.num_attribute_steps + spec.max_control_steps
    self.device = env.device
    self.cfg = spec
    self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
    self.reset()

  def get_observations(self) -> tuple[torch.Tensor, dict]:
    """The latest observations: `(obs [N, L * D], {"observations": {...}})`."""
    return self._obs, {"observations": self._groups}

  def reset(self) -> tuple[torch.Tensor, dict]:
    """Start a new design episode in every world; returns `get_observations()`."""
    self._pack(self.env.reset())
    self.episode_length_buf.copy_(self.env.episode_length)
    return self.get_observations()

  def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """One transition of every world (same-step autoreset of finished worlds).

    Args:
      actions: [N, L * 7] float on the env's device, the flat layout of the module docstring.

    Returns:
      obs [N, L * D] float32, rewards [N] float32, dones [N] int64, extras (see the class docstring).
    """
    env_actions = flat_to_env_actions(actions, self.num_limbs, self.num_envs)
    obs, reward, terminated, truncated, info = self.env.step(env_actions)
    self._pack(obs)
    self.episode_length_buf.copy_(self.env.episode_length)
    extras = {"observations": self._groups, "time_outs": truncated}
    return self._obs, reward, (terminated | truncated).to(torch.int64), extras

  def _pack(self, obs: EnvObs) -> None:
    """Fresh copies of the env's observation buffers: `_obs` [N, L * D] and the groups dict."""
    groups = {key: getattr(obs, key).clone() for key in OBS_KEYS}
    self._obs = groups["limb_obs"].reshape(self.num_envs, -1)
    self._groups = {"policy": self._obs, **groups}
