"""ACT as a pilot: action chunks flown at the dataset's 50 Hz by the autopilot's own schedule.

By default a chunk is queried and its first ``execute`` actions (all K unless told) are flown
before the next query — ACT's own scheme, and the better one in LeRobot's evaluations.
``ensemble`` (the exp(-m i) weight, e.g. 0.01) queries every 50 Hz step and averages every
prediction made for the current step instead (temporal ensembling), oldest weighted most.
Time is the observation's: in lockstep a query takes no flight time, so the next chunk is due
exactly when the flown part runs out (``ChunkSchedule`` with no lead).
"""

from __future__ import annotations

import numpy as np
from flyinghand.groundstation.autopilot.policy import ACTPolicy
from flyinghand.groundstation.autopilot.schedule import Chunk, ChunkSchedule
from flyinghand.shared.pilot import Observation, Pilot
from flyinghand.shared.pose import EEPose
from flyinghand.shared.vehicle import ArmParams, default_params


class ACTPilot(Pilot):
    name = "act"

    def __init__(
        self,
        policy: ACTPolicy,
        *,
        execute: int | None = None,
        ensemble: float | None = None,
        arm: ArmParams | None = None,
    ) -> None:
        """``arm``: the kinematics a joint-space policy's configurations are flown through
        (default: the vehicle's default parameters, which the twin's demos fly)."""
        k = policy.cfg.chunk
        if execute is not None and not 1 <= execute <= k:
            raise ValueError(f"execute must be 1..{k} (the chunk), got {execute}")
        self.policy, self.ensemble = policy, ensemble
        self.schedule = ChunkSchedule(1 if ensemble is not None else execute)
        self._history: list[Chunk] = []
        self.queries = 0
        self.arm = arm if arm is not None else default_params().arm

    def act(self, obs: Observation) -> EEPose:
        if any(n not in obs.images for n in self.policy.camera_names):
            # Before the cameras' first frames: hold where the EE is, start the plan later.
            return obs.ee.copy()
        if self.schedule.due(obs.t):
            self.schedule.fly(self._query(obs))
        raw = self.schedule.action(obs.t) if self.ensemble is None else self._ensembled(obs.t)
        return self.policy.space.target(raw, self.arm)

    def _query(self, obs: Observation) -> Chunk:
        self.queries += 1
        raw = self.policy.predict_raw(dict(obs.images), self.policy.space.raw_state(obs))
        chunk = Chunk(raw, obs.t, number=self.queries)
        if self.ensemble is not None:
            self._history.append(chunk)
        return chunk

    def _ensembled(self, now: float) -> np.ndarray:
        """Every prediction made for this step, oldest weighted most."""
        k = self.policy.cfg.chunk
        self._history = [c for c in self._history if self.schedule.index(now, c) < k]
        rows = np.stack([c.actions[self.schedule.index(now, c)] for c in self._history])
        w = np.exp(-self.ensemble * np.arange(len(rows)))  # type: ignore[operator]
        return (w[:, None] * rows).sum(0) / w.sum()
