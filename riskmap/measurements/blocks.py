"""Bounded blocks of rows, so that a measurement's temporaries stay within a budget."""

from __future__ import annotations

BLOCK_ELEMENTS = 1 << 21  # elements per block of a gate's temporaries (8 MB of float32)


def row_blocks(rows: int, per_row: int, budget: int | None = None) -> list[slice]:
    """Slices of ``range(rows)`` whose ``len * per_row`` stays within ``budget`` elements
    (``BLOCK_ELEMENTS`` if None; one row at least), so that a measurement's temporaries are
    bounded whatever the request holds."""
    step = max(1, (BLOCK_ELEMENTS if budget is None else budget) // max(per_row, 1))
    return [slice(i, min(i + step, rows)) for i in range(0, rows, step)]
