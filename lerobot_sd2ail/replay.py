"""The agent's replay buffer of online transitions (raw observations, actions in [-1, 1], env rewards)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


class AgentReplay:
    """Preallocated ring buffer; `add` writes one transition, `sample` draws a uniform batch."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int):
        self.capacity = capacity
        self.storage = {  # uninitialised: only the first `count` rows are ever read, so memory grows as it fills
            "obs": torch.empty(capacity, obs_dim),
            "action": torch.empty(capacity, action_dim),
            "env_reward": torch.empty(capacity),
            "next_obs": torch.empty(capacity, obs_dim),
            "terminated": torch.empty(capacity),
        }
        self._numpy = {k: v.numpy() for k, v in self.storage.items()}  # shared memory, cheap single writes
        self.count = 0
        self.pos = 0

    def __len__(self) -> int:
        return self.count

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool) -> None:
        i = self.pos
        self._numpy["obs"][i] = obs
        self._numpy["action"][i] = action
        self._numpy["env_reward"][i] = reward
        self._numpy["next_obs"][i] = next_obs
        self._numpy["terminated"][i] = float(terminated)
        self.pos = (self.pos + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def sample(self, batch_size: int) -> dict[str, Tensor]:
        idx = torch.randint(0, self.count, (batch_size,))
        return {k: v[idx] for k, v in self.storage.items()}

    def state_dict(self) -> tuple[dict[str, Tensor], dict[str, int]]:
        """The filled part (in slot order) and the ring pointers."""
        tensors = {f"agent.{k}": v[: self.count].clone() for k, v in self.storage.items()}
        return tensors, {"agent.count": self.count, "agent.pos": self.pos}

    def load_state_dict(self, tensors: dict[str, Tensor], scalars: dict) -> None:
        count = int(scalars["agent.count"])
        if count > self.capacity:
            raise ValueError(f"saved replay holds {count} transitions but the capacity is {self.capacity}")
        for k, v in self.storage.items():
            saved = tensors[f"agent.{k}"]
            if saved.shape[1:] != v.shape[1:]:
                got, want = tuple(saved.shape[1:]), tuple(v.shape[1:])
                raise ValueError(f"saved replay field '{k}' has shape {got}, expected {want}")
            v[:count] = saved
        self.count, self.pos = count, int(scalars["agent.pos"])
