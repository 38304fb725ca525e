"""ACT as a pilot: action chunks executed at the dataset's 50 Hz.

By default a chunk is queried and its first ``execute`` actions (all K unless told) are flown
before the next query — ACT's own scheme, and the better one in LeRobot's evaluations.
``ensemble`` (the exp(-m i) weight, e.g. 0.01) queries every 50 Hz step and averages every
prediction made for the current step instead (temporal ensembling), oldest weighted most.
"""

from __future__ import annotations

import numpy as np
from flyinghand.groundstation.autopilot.features import from_policy
from flyinghand.groundstation.autopilot.policy import ACTPolicy
from flyinghand.groundstation.pilots.base import Command, Observation, Pilot, command

TICKS_PER_ACTION = 2
"""The pilot is asked at the loop's 100 Hz; one action covers two ticks (50 Hz data)."""


class ACTPilot(Pilot):
    name = "act"

    def __init__(
        self, policy: ACTPolicy, *, execute: int | None = None, ensemble: float | None = None
    ) -> None:
        k = policy.cfg.chunk
        if execute is not None and not 1 <= execute <= k:
            raise ValueError(f"execute must be 1..{k} (the chunk), got {execute}")
        self.policy, self.execute, self.ensemble = policy, execute or k, ensemble
        self.calls = 0
        self.step = -1
        self.chunk: np.ndarray | None = None
        self.used = 0
        self._history: list[tuple[int, np.ndarray]] = []
        self.queries = 0
        self._cmd: Command | None = None

    def act(self, obs: Observation) -> Command:
        if any(n not in obs.images for n in self.policy.camera_names):
            # Before the cameras' first frames: hold where the EE is, start the plan later.
            return command(obs.ee_pos, obs.ee_quat, obs.gripper)
        if self.calls % TICKS_PER_ACTION == 0 or self._cmd is None:
            self.step += 1
            self._cmd = self._next(obs)
        self.calls += 1
        return self._cmd

    def _query(self, obs: Observation) -> np.ndarray:
        state = np.concatenate([obs.ee_pos, obs.ee_quat, [obs.gripper]])
        self.queries += 1
        return self.policy.predict_raw(dict(obs.images), state)

    def _next(self, obs: Observation) -> Command:
        if self.ensemble is not None:
            self._history.append((self.step, self._query(obs)))
            k = self.policy.cfg.chunk
            self._history = [(s, c) for s, c in self._history if self.step - s < k]
            rows = np.stack([c[self.step - s] for s, c in self._history])  # oldest first
            w = np.exp(-self.ensemble * np.arange(len(rows)))
            raw = (w[:, None] * rows).sum(0) / w.sum()
        else:
            if self.chunk is None or self.used >= self.execute:
                self.chunk, self.used = self._query(obs), 0
            raw = self.chunk[self.used]
            self.used += 1
        a = from_policy(raw)
        return command(a[:3], a[3:7], a[7])
