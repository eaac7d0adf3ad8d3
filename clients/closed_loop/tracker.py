"""A rolling record of every SUMO vehicle and person (front bumpers, as SUMO gives them)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from clients.closed_loop.config import BUFFER
from riskmap.sim.conversion import JUMP_M, compass_to_yaw, rear_from_path
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt


# ---------------------------------------------------------------------------------------------
# Rolling record of every vehicle and person
# ---------------------------------------------------------------------------------------------
class Tracker:
    """The last ``frames`` steps of every SUMO vehicle and person (front bumper, as SUMO gives).

    Arrays (one row per slot, time along axis 1, the newest frame last): ``front`` (S, F, 2) m,
    ``angle`` (S, F) compass degrees, ``speed`` (S, F) m/s, ``valid`` (S, F) bool; per slot
    ``size`` (S, 2) [length, width] m, ``kind`` (S,) AGENT_TYPES code, ``vtype``. A row's valid
    frames are always one run ending at the newest frame (an object missing for a step, or
    jumping more than ``JUMP_M`` in one, starts afresh), as :func:`rear_from_path` expects.
    """

    def __init__(self, frames: int = BUFFER, capacity: int = 256) -> None:
        self.frames = frames
        self.slot: dict[str, int] = {}
        self.ids: list[str | None] = [None] * capacity
        self.front = np.zeros((capacity, frames, 2))
        self.angle = np.zeros((capacity, frames))
        self.speed = np.zeros((capacity, frames))
        self.valid = np.zeros((capacity, frames), dtype=bool)
        self.size = np.ones((capacity, 2))
        self.kind = np.zeros(capacity, dtype=np.int64)
        self.vtype: list[str] = [""] * capacity
        self._free: list[int] = list(range(capacity - 1, -1, -1))

    def _grow(self) -> None:
        cap = len(self.ids)
        self.ids += [None] * cap
        self.vtype += [""] * cap
        self.front = np.concatenate([self.front, np.zeros_like(self.front)])
        self.angle = np.concatenate([self.angle, np.zeros_like(self.angle)])
        self.speed = np.concatenate([self.speed, np.zeros_like(self.speed)])
        self.valid = np.concatenate([self.valid, np.zeros_like(self.valid)])
        self.size = np.concatenate([self.size, np.ones_like(self.size)])
        self.kind = np.concatenate([self.kind, np.zeros_like(self.kind)])
        self._free = list(range(2 * cap - 1, cap - 1, -1)) + self._free

    def push(
        self,
        records: dict[str, tuple[float, float, float, float]],
        describe: Callable[[str], tuple[float, float, int, str]],
    ) -> None:
        """Append one frame: ``records`` id -> (x, y, compass angle, speed) of the front bumper;
        ``describe(id)`` -> (length, width, type code, vType) for objects seen first."""
        for arr in (self.front, self.angle, self.speed, self.valid):
            arr[:, :-1] = arr[:, 1:]
        self.valid[:, -1] = False
        for oid, (x, y, ang, spd) in records.items():
            s = self.slot.get(oid)
            if s is None:
                if not self._free:
                    self._grow()
                s = self._free.pop()
                self.slot[oid] = s
                self.ids[s] = oid
                length, width, kind, vtype = describe(oid)
                self.size[s] = (length, width)
                self.kind[s] = kind
                self.vtype[s] = vtype
                self.valid[s] = False
            self.front[s, -1] = (x, y)
            self.angle[s, -1] = ang
            self.speed[s, -1] = spd
            self.valid[s, -1] = True
        # runs must end at the newest frame and not jump
        prev = self.valid[:, -2] & self.valid[:, -1]
        jump = prev & (np.linalg.norm(self.front[:, -1] - self.front[:, -2], axis=1) > JUMP_M)
        restart = self.valid[:, -1] & (~self.valid[:, -2] | jump)
        self.valid[restart, :-1] = False
        gone = [s for s in np.flatnonzero(~self.valid.any(axis=1)) if self.ids[s] is not None]
        for s in gone:
            del self.slot[self.ids[s]]  # type: ignore[arg-type]
            self.ids[s] = None
            self._free.append(int(s))

    def present(self) -> NDArrayInt:
        """Slots valid at the newest frame (M,)."""
        return np.flatnonzero(self.valid[:, -1])

    def boxes(self, slots: NDArrayInt, last: int) -> tuple[NDArrayF64, NDArrayBool]:
        """Box states of ``slots`` (M,) over the newest ``last`` frames.

        Returns (M, last, 5) ``[x, y, yaw, vx, vy]`` (box centre m, rad CCW from +x, m/s) and
        (M, last) valid: the rear is ``length`` m back along the front's own path (straight back
        along SUMO's heading before the path is that long), the centre the midpoint, the heading
        rear -> front, the velocity SUMO's speed along it.
        """
        if slots.size == 0:
            return np.zeros((0, last, 5)), np.zeros((0, last), dtype=bool)
        front = self.front[slots]
        valid = self.valid[slots]
        yaw_sumo = compass_to_yaw(self.angle[slots])
        heading = np.stack([np.cos(yaw_sumo), np.sin(yaw_sumo)], axis=-1)
        rear = rear_from_path(front, heading, valid, self.size[slots, 0])
        chord = front - rear
        norm = np.linalg.norm(chord, axis=-1, keepdims=True)
        head = np.where(norm > 1e-6, chord / np.maximum(norm, 1e-12), heading)
        centre = 0.5 * (front + rear)
        yaw = np.arctan2(head[..., 1], head[..., 0])
        vel = self.speed[slots][..., None] * head
        states = np.concatenate([centre, yaw[..., None], vel], axis=-1)[:, -last:]
        ok = valid[:, -last:]
        return np.where(ok[..., None], states, 0.0), ok
