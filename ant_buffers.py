"""The Ant scripts' replay memory (buffers.py holds the grid-world's).

A preallocated numpy ring buffer; ``state_dict()`` returns tensors, so that a checkpoint holding a memory loads
with ``torch.load(weights_only=True)``.
"""

import numpy as np
import torch


class JointReplayMemory:
    """The Ant scripts' preallocated joint transitions with the one team reward, agent-major, so one shared
    index set gives (n_agents, B, ...); with state_dim > 0 (MADDPG's critics on the global state) it also
    keeps the state and next state."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int, act_dim: int, state_dim: int = 0):
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.obs = np.zeros((n_agents, capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((n_agents, capacity, obs_dim), np.float32)
        self.actions = np.zeros((n_agents, capacity, act_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.state = np.zeros((capacity, state_dim), np.float32)  # zero width when unused
        self.next_state = np.zeros_like(self.state)

    def add(self, obs, actions, reward, next_obs, terminated, state=None, next_state=None) -> None:
        i = self.pos
        self.obs[:, i], self.actions[:, i], self.next_obs[:, i] = obs, actions, next_obs
        self.rewards[i], self.terminated[i] = reward, terminated
        if state is not None:
            self.state[i], self.next_state[i] = state, next_state
        self.pos, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def clear(self) -> None:
        """Forget every transition (--at-failure empty-memory): the next one is stored at index 0."""
        self.pos = self.size = 0

    def batch(self, idx: np.ndarray, device) -> dict[str, torch.Tensor]:
        """The transitions at idx, the same time steps for every agent."""
        parts = {"obs": self.obs[:, idx], "actions": self.actions[:, idx], "rewards": self.rewards[idx]}
        parts |= {"next_obs": self.next_obs[:, idx], "terminated": self.terminated[idx]}
        if self.state.shape[1]:
            parts |= {"state": self.state[idx], "next_state": self.next_state[idx]}
        return {k: torch.from_numpy(v).to(device) for k, v in parts.items()}

    def state_dict(self) -> dict:
        """Tensors (copies), so a checkpoint loads with torch.load(weights_only=True)."""
        keys = ("obs", "next_obs", "actions", "state", "next_state")
        arrays = {k: getattr(self, k)[..., : self.size, :] for k in keys}
        arrays |= {"rewards": self.rewards[: self.size], "terminated": self.terminated[: self.size]}
        return {k: torch.tensor(v) for k, v in arrays.items()} | {"pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.size, self.pos = len(state["rewards"]), state["pos"]
        for k in ("obs", "next_obs", "actions", "state", "next_state"):
            getattr(self, k)[..., : self.size, :] = state[k].numpy()
        self.rewards[: self.size], self.terminated[: self.size] = state["rewards"].numpy(), state["terminated"].numpy()
