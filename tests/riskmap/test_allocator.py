"""riskmap.allocator: glibc's malloc thresholds for the planner's arrays."""

from __future__ import annotations

import sys

import pytest

from riskmap.allocator import ENV_VAR, tune_malloc


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_on_linux() -> None:
    note = tune_malloc()
    assert note.startswith("tuned") or "no mallopt" in note or "refused" in note, note


def test_the_variable_leaves_the_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ENV_VAR, "0")
    assert tune_malloc() == f"glibc defaults ({ENV_VAR}=0)"
