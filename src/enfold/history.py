"""`StateHistory`: the proprioceptive states a control session gave its last calls (numpy only, so that the policy
server's protocol layer imports no torch)."""

from __future__ import annotations

import numpy as np


class StateHistory:
    """The normalized proprioceptive states of one control session's last calls, for an action head that reads
    `length` of them (`temporal.state_history`). A session is one episode of one robot (or of B robots at once)."""

    def __init__(self, length: int) -> None:
        if length < 1:
            raise ValueError(f"a state history holds at least the current state, got length {length}")
        self.length = length
        self._past: np.ndarray | None = None  # (B, length - 1, S), oldest first

    def reset(self) -> None:
        """A new episode: the states of the last one are forgotten."""
        self._past = None

    def extend(self, state: np.ndarray) -> np.ndarray:
        """`state` (B, S) with the states of the calls before it: (B, length x S), oldest first; remembers `state`."""
        if self.length == 1:
            return state
        if self._past is None:  # an episode's first call: its state stands in for the past, as in training
            self._past = np.repeat(state[:, None], self.length - 1, axis=1)
        elif self._past.shape[::2] != state.shape:
            raise ValueError(
                f"state of shape {state.shape} after states of shape ({self._past.shape[0]}, {self._past.shape[2]}) "
                "in this session: call reset() when an episode (or a batch of them) starts"
            )
        stacked = np.concatenate([self._past, state[:, None]], axis=1)
        self._past = stacked[:, 1:]
        return stacked.reshape(state.shape[0], -1)
