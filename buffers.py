"""The grid-world scripts' replay memory (as CleanRL's scripts import Stable-Baselines3's replay buffer; the Ant
scripts' JointReplayMemory is ant_buffers.py's): a preallocated numpy ring buffer whose ``state_dict()`` returns
tensors, so that a checkpoint holding a memory loads with ``torch.load(weights_only=True)``.
"""

import numpy as np
import torch


class ReplayMemory:
    """The grid-world scripts' preallocated ring buffer of per-agent transitions, stored agent-major so that a
    sample is already shaped (n_agents, ...) for the batched networks; "dones" holds one shared flag per step."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int):
        self.capacity, self.pos, self.size = capacity, 0, 0
        shapes = {"obs": (n_agents, capacity, obs_dim), "actions": (n_agents, capacity), "dones": (1, capacity)}
        shapes |= {"rewards": (n_agents, capacity), "next_obs": (n_agents, capacity, obs_dim)}
        self.data = {k: np.zeros(s, np.int64 if k == "actions" else np.float32) for k, s in shapes.items()}

    def add(self, **transition) -> None:
        for k, v in transition.items():
            self.data[k][:, self.pos] = v
        self.pos, self.size = (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)

    def clear(self) -> None:
        """Forget every transition (--at-failure empty-memory): the next one is stored at index 0."""
        self.pos = self.size = 0

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...], device: torch.device) -> dict:
        """Uniform indices of the given shape; every array comes back shaped (n_agents or 1, *shape, ...)."""
        idx = rng.integers(0, self.size, size=shape)
        return {k: torch.from_numpy(v[:, idx]).to(device) for k, v in self.data.items()}

    def state_dict(self) -> dict:
        return {k: torch.from_numpy(v[:, : self.size].copy()) for k, v in self.data.items()} | {"pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.pos, self.size = state["pos"], state["dones"].shape[1]
        for k, v in self.data.items():
            v[:, : self.size] = state[k].numpy()
