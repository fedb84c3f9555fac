"""BodyGen's two kinds of credit assignment [12.4], batched over worlds on the device.

* Control states (stage 2): GAE that bootstraps through truncation but not through termination:
  delta_t = r_t + gamma V'_t (1 - term_t) - V_t,  A_t = delta_t + gamma lambda (1 - done_t) A_{t+1},
  target V_t + A_t. `V'_t` is the value of the next state of the same world (the final observation
  for a row that ended its episode, the state after the horizon for the last row).
* Design states (stages 0, 1): target G_t, the undiscounted Monte-Carlo return of the rest of the
  episode (its control return, plus GeCode's proximity bonus), advantage G_t - V_t. A GPU rollout
  ends at its horizon while episodes run on, so `DesignReturns` keeps each world's design
  transitions on the device until their episode ends, and hands them out in the epoch their
  return becomes known.
"""

from __future__ import annotations

import torch


def control_gae(
  reward: torch.Tensor,
  value: torch.Tensor,
  next_value: torch.Tensor,
  terminated: torch.Tensor,
  done: torch.Tensor,
  gamma: float,
  lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
  """GAE advantages and value targets of a rollout (all tensors [T, N], rows in time order).

  Args:
    reward, value: r_t and V(s_t), float.
    next_value: V'_t, float: V(s_{t+1}) of the same world, or V(final observation) where the
      episode ended at t (scaled to return units by the caller).
    terminated, done: bool; done = terminated | truncated.
    gamma, lam: discount and GAE lambda.

  Returns:
    (advantage [T, N], target [T, N]). Rows of design states carry values too; callers use the
    control rows only (a done row cuts the recursion, so design rows never leak into them).
  """
  # where, not a product: a terminated row's V' is the value of its final observation, NaN after a non-finite state,
  # and the caller may value the row after a done one (a design row) as that final observation
  delta = reward + gamma * torch.where(terminated, 0.0, next_value) - value
  advantage = torch.zeros_like(value)
  running = torch.zeros_like(value[0])
  for t in range(reward.shape[0] - 1, -1, -1):
    running = delta[t] + torch.where(done[t], 0.0, gamma * lam * running)
    advantage[t] = running
  return advantage, value + advantage


class DesignReturns:
  """Design transitions of every world's episodes, held until each episode ends.

  Each world has `episodes` slots of `num_design_steps` transitions (topology steps then the
  attribute step) of tensors named in `fields` ({name: (trailing shape, dtype)}); its running
  episode writes the current slot. When the episode ends, its transitions become *ready* with
  target G = the episode's return and the world moves to its next slot, so several short episodes
  of one world within one rollout are all kept. `take_ready()` hands out the ready transitions (a
  fixed-size batch with a validity mask, so nothing syncs with the host). Size `episodes` to the
  most episodes a world can finish in one rollout plus the one running on.

  Args:
    num_worlds: N.
    num_design_steps: transitions per design stage (5 topology + 1 attribute).
    fields: per-transition tensors to keep.
    device: where everything lives.
    episodes: E, episode slots per world.
  """

  def __init__(
    self,
    num_worlds: int,
    num_design_steps: int,
    fields: dict[str, tuple[tuple[int, ...], torch.dtype]],
    device: torch.device | str,
    episodes: int = 2,
  ):
    self.num_worlds, self.num_steps, self.episodes = num_worlds, num_design_steps, episodes
    self.device = torch.device(device)
    shape = (num_worlds, episodes, num_design_steps)
    self.data = {
      k: torch.zeros(shape + trailing, dtype=dtype, device=self.device) for k, (trailing, dtype) in fields.items()
    }
    self.filled = torch.zeros(shape, dtype=torch.bool, device=self.device)
    self.ready = torch.zeros(shape, dtype=torch.bool, device=self.device)
    self.target = torch.zeros(shape, dtype=torch.float32, device=self.device)
    self.slot = torch.zeros(num_worlds, dtype=torch.int64, device=self.device)

  def _current(self, worlds: torch.Tensor) -> torch.Tensor:
    """[N, E, 1] bool: the running episode's slot of `worlds` ([N] bool)."""
    onehot = torch.nn.functional.one_hot(self.slot, self.episodes).bool() & worlds[:, None]
    return onehot[..., None]

  def record(self, step: torch.Tensor, worlds: torch.Tensor, values: dict[str, torch.Tensor]) -> None:
    """Store transition number `step` ([N] int64, 0..num_design_steps-1) of `worlds` ([N] bool)."""
    col = torch.nn.functional.one_hot(step.clamp(0, self.num_steps - 1), self.num_steps).bool()  # [N, S6]
    where = self._current(worlds) & col[:, None, :]  # [N, E, S6]
    for k, v in values.items():
      buf = self.data[k]
      mask = where.reshape(where.shape + (1,) * (buf.dim() - 3))
      buf.copy_(torch.where(mask, v[:, None, None].to(buf.dtype), buf))
    self.filled |= where
    self.ready &= ~where

  def finish(self, worlds: torch.Tensor, episode_return: torch.Tensor) -> None:
    """Episodes of `worlds` ([N] bool) ended with `episode_return` [N]: their design transitions
    become ready with that target, and those worlds move on to their next slot."""
    newly = self.filled & self._current(worlds)
    self.target.copy_(torch.where(newly, episode_return[:, None, None].to(self.target.dtype), self.target))
    self.ready |= newly
    self.filled &= ~newly
    self.slot.copy_(torch.where(worlds, (self.slot + 1) % self.episodes, self.slot))

  def take_ready(self) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """All N * E * num_design_steps slots flattened: (data [M, ...], target [M], valid [M] bool).

    `valid` marks the ready transitions, which are then released; others must be ignored
    (weight 0) by the update.
    """
    valid = self.ready.flatten().clone()
    out = {k: v.flatten(0, 2).clone() for k, v in self.data.items()}
    target = self.target.flatten().clone()
    self.ready.zero_()
    return out, target, valid
