"""Protobuf encoding of Foxglove scene messages, vectorised over points (for ``clients.recording``).

A planning cycle draws thousands of points (400-900 sampled trajectories of 31 points, every
agent's modes and their uncertainty ellipses). Building one ``foxglove.messages.Point3`` per
point costs ~0.7 us each in Python; here the repeated ``Point3`` and ``Color`` sub-messages of a
batch of ``LinePrimitive`` s are written with numpy in one pass instead. Small, irregular parts
(entity ids, metadata, cubes, texts, transforms, grids) are encoded by the Foxglove SDK's own
message classes, and the two are joined by protobuf's rule that fields may come in any order and
that repeated fields concatenate: an entity's bytes are the SDK's encoding of it followed by its
``lines`` records (field 11).

The field numbers are those of the ``foxglove`` protobuf schemas the SDK ships
(``foxglove.messages.SceneUpdate.get_schema()``); ``tests/clients/test_recording.py`` decodes
what this module writes with that schema and compares it with the SDK's own encoding.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache

import numpy as np

from riskmap.types import NDArrayF64

# wire types
VARINT, I64, LEN = 0, 1, 2
# foxglove.LinePrimitive.type
LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2
# field numbers (foxglove/*.proto)
_SCENE_ENTITY_LINES = 11
_SCENE_UPDATE_ENTITIES = 2
_LINE_TYPE, _LINE_POSE, _LINE_THICKNESS, _LINE_POINTS, _LINE_COLOR, _LINE_COLORS = 1, 2, 3, 5, 6, 7
_LINE_SCALE_INVARIANT = 4


_ONE_BYTE = [bytes((i,)) for i in range(128)]


def varint(n: int) -> bytes:
    """Protobuf base-128 varint of a non-negative int."""
    if 0 <= n < 128:
        return _ONE_BYTE[n]
    if n < 0:
        raise ValueError(f"varint of a negative number {n}")
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


@cache
def key(field: int, wire: int) -> bytes:
    """The tag of ``field`` with wire type ``wire``."""
    return varint((field << 3) | wire)


def length_delimited(field: int, payload: bytes) -> bytes:
    """``field`` as a length-delimited record (a sub-message, string or bytes)."""
    return key(field, LEN) + varint(len(payload)) + payload


def _u8(data: bytes) -> np.ndarray:
    return np.frombuffer(data, dtype=np.uint8)


def _doubles(values: NDArrayF64, fields: Sequence[int]) -> np.ndarray:
    """The double fields ``fields`` of messages whose values are ``values`` (..., k) as
    (..., 9 k) uint8: per value its tag (wire type 1) and 8 little-endian bytes."""
    v = np.ascontiguousarray(values, dtype="<f8")
    raw = v.view(np.uint8).reshape(*v.shape[:-1], v.shape[-1], 8)
    tags = np.array([key(f, I64)[0] for f in fields], dtype=np.uint8)
    tags = np.broadcast_to(tags[:, None], (*v.shape[:-1], v.shape[-1], 1))
    return np.concatenate([tags, raw], axis=-1).reshape(*v.shape[:-1], 9 * v.shape[-1])


def _sub_messages(field: int, body: np.ndarray) -> np.ndarray:
    """(..., B) uint8 message bodies as ``field`` records (..., tag + len + B)."""
    head = _u8(key(field, LEN) + varint(body.shape[-1]))
    head = np.broadcast_to(head, (*body.shape[:-1], head.size))
    return np.concatenate([head, body], axis=-1)


def points3(xyz: NDArrayF64, field: int = _LINE_POINTS) -> np.ndarray:
    """Repeated ``Point3`` records of points ``xyz`` (..., P, 3) m: (..., P * 29) uint8."""
    rec = _sub_messages(field, _doubles(xyz, (1, 2, 3)))
    # the width spelled out: -1 cannot be inferred for no lines (a fallback has no valid sample)
    return rec.reshape(*rec.shape[:-2], rec.shape[-2] * rec.shape[-1])


def colors(rgba: NDArrayF64, field: int) -> np.ndarray:
    """``Color`` records of ``rgba`` (..., 4) in [0, 1]: (..., 38) uint8."""
    return _sub_messages(field, _doubles(np.clip(rgba, 0.0, 1.0), (1, 2, 3, 4)))


# LinePrimitive.pose: position (0, 0, 0), orientation w = 1
_IDENTITY_POSE = length_delimited(
    _LINE_POSE,
    length_delimited(1, b"") + length_delimited(2, key(4, I64) + np.float64(1.0).tobytes()),
)


def line_records(
    xy: NDArrayF64,
    rgba: NDArrayF64,
    *,
    thickness: float | NDArrayF64,
    line_type: int = LINE_STRIP,
    z: float = 0.0,
    point_rgba: NDArrayF64 | None = None,
    scale_invariant: bool = False,
) -> np.ndarray:
    """L ``LinePrimitive`` s of P points each, as ``SceneEntity.lines`` records.

    Args:
        xy: (L, P, 2) points of each line in the entity's frame, m.
        rgba: (L, 4) colour of each line, or (4,) for all.
        thickness: line width, m (pixels where ``scale_invariant``), or (L,) one per line.
        line_type: :data:`LINE_STRIP`, :data:`LINE_LOOP` or :data:`LINE_LIST`.
        z: height of every point, m.
        point_rgba: (L, P, 4) per-point colours (``LinePrimitive.colors``), or None.

    Returns:
        (L, R) uint8: row ``i`` is line ``i``'s record (join rows with ``tobytes()``).
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"xy must be (L, P, 2), got {xy.shape}")
    L, P = xy.shape[:2]
    xyz = np.concatenate([xy, np.full((L, P, 1), float(z))], axis=-1)
    head = _IDENTITY_POSE
    if line_type != LINE_STRIP:
        head = key(_LINE_TYPE, VARINT) + varint(line_type) + head
    if scale_invariant:
        head += key(_LINE_SCALE_INVARIANT, VARINT) + b"\x01"
    width = np.broadcast_to(np.asarray(thickness, dtype=np.float64), (L,))
    parts = [
        np.broadcast_to(_u8(head), (L, len(head))),
        _doubles(width[:, None], (_LINE_THICKNESS,)),
        points3(xyz),
        colors(np.broadcast_to(np.asarray(rgba, dtype=np.float64), (L, 4)), _LINE_COLOR),
    ]
    if point_rgba is not None:
        pc = colors(np.asarray(point_rgba, dtype=np.float64), _LINE_COLORS)
        parts.append(pc.reshape(L, pc.size // L if L else 0))
    body = np.concatenate(parts, axis=-1)
    return _sub_messages(_SCENE_ENTITY_LINES, body)


def entity_header(
    sec: int, nsec: int, frame_id: str, eid: str, metadata: Sequence[tuple[str, str]] = ()
) -> bytes:
    """The ``SceneEntity`` fields timestamp (1), frame_id (2), id (3) and metadata (6), written
    directly: for the hundreds of one-line entities of a cycle's samples, where building SDK
    objects would cost more than the lines themselves."""
    ts = key(1, VARINT) + varint(sec) + key(2, VARINT) + varint(nsec)
    out = [
        length_delimited(1, ts),
        length_delimited(2, frame_id.encode()),
        length_delimited(3, eid.encode()),
    ]
    out += [
        length_delimited(6, length_delimited(1, k.encode()) + length_delimited(2, v.encode()))
        for k, v in metadata
    ]
    return b"".join(out)


def scene_update(deletions: bytes, entities: Sequence[bytes]) -> bytes:
    """A ``SceneUpdate``: ``deletions`` (the SDK's encoding of a SceneUpdate holding only
    deletions, or b"") followed by each entity's bytes as an ``entities`` record."""
    return deletions + b"".join(length_delimited(_SCENE_UPDATE_ENTITIES, e) for e in entities)


__all__ = [
    "LINE_LIST",
    "LINE_LOOP",
    "LINE_STRIP",
    "colors",
    "entity_header",
    "key",
    "length_delimited",
    "line_records",
    "points3",
    "scene_update",
    "varint",
]
