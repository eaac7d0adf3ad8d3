"""riskmap.wire against pydantic (the contract's source of truth), on mutated requests.

For each derandomised mutation of ``examples/request.json`` (the fuzz test's mutations) in JSON
and msgpack: the bounded decoder accepts exactly what ``parse_request`` accepts, builds the same
context from it, and where both refuse, it names at most ``MAX_ISSUES`` locations, the first of
which pydantic names too (or the body is not an object / not one document at all).
"""

from __future__ import annotations

import json
import random
from typing import Any

import msgpack
import numpy as np
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_service_fuzz import BASE, mutate

from riskmap.context import DrivingContext
from riskmap.contract import parse_request
from riskmap.errors import MAX_ISSUES, MalformedBodyError, RequestError
from riskmap.wire import StrictRequest, decode_request


def _encode(doc: Any, enc: str) -> bytes | None:
    try:
        return json.dumps(doc).encode() if enc == "json" else msgpack.packb(doc)
    except (OverflowError, ValueError):
        return None


def _pydantic(raw: bytes, enc: str) -> tuple[Any, RequestError | None]:
    doc = orjson.loads(raw) if enc == "json" else msgpack.unpackb(raw, raw=False)
    try:
        return parse_request(doc), None
    except RequestError as exc:
        return None, exc


def _same_context(a: Any, b: Any) -> None:
    ca, cb = DrivingContext.from_request(a), DrivingContext.from_request(b)
    np.testing.assert_array_equal(ca.ego_states, cb.ego_states)
    np.testing.assert_array_equal(ca.agent_states, cb.agent_states)
    assert ca.agent_ids == cb.agent_ids and ca.route_ids == cb.route_ids
    for x, y in zip(ca.route_points + ca.lanes, cb.route_points + cb.lanes, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(ca.stop_lines, cb.stop_lines)
    assert ca.warnings == cb.warnings


@settings(max_examples=400, derandomize=True, deadline=None, database=None)
@given(seed=st.integers(min_value=0, max_value=2**32 - 1), enc=st.sampled_from(["json", "msgpack"]))
def test_accepts_what_pydantic_accepts(seed: int, enc: str) -> None:
    doc = mutate(BASE, random.Random(seed))
    raw = _encode(doc, enc)
    if raw is None:
        return
    try:
        ours, our_err = decode_request(raw, enc), None
    except MalformedBodyError:
        # orjson / msgpack would parse it: only big ints (beyond a double's range as JSON)
        return
    except RequestError as exc:
        ours, our_err = None, exc
    theirs, their_err = _pydantic(raw, enc)
    assert (ours is None) == (theirs is None), (our_err, their_err, doc)
    if ours is not None:
        try:
            _same_context(ours, theirs)
        except RequestError as exc:  # the context refuses both alike
            with pytest.raises(RequestError) as other:
                DrivingContext.from_request(theirs)
            assert [i.loc for i in other.value.issues] == [i.loc for i in exc.issues]
        return
    assert our_err is not None and their_err is not None
    assert 1 <= len(our_err.issues) <= MAX_ISSUES
    first = our_err.issues[0].loc
    if first:
        # the same place, or inside a list pydantic refuses as a whole: a JSON array's length
        # is known only at its end, so a bad item among the first ones is found before the
        # list's bound (60 routes, the second one malformed: ours at the point, pydantic at
        # the list)
        theirs_at = {i.loc for i in their_err.issues}
        inside = any(first[: len(loc)] == loc for loc in theirs_at if loc)
        assert first in theirs_at or inside, (our_err, their_err)


def test_the_strict_pass_takes_valid_requests() -> None:
    for enc in ("json", "msgpack"):
        raw = orjson.dumps(BASE) if enc == "json" else msgpack.packb(BASE)
        req = decode_request(raw, enc)
        assert isinstance(req, StrictRequest)  # not the pydantic fall-back
        _same_context(req, parse_request(BASE))


@pytest.mark.parametrize(
    ("edit", "loc"),
    [
        (lambda d: d["ego"]["states"].reverse(), ("ego", "states")),  # t decreasing
        (lambda d: d["agents"].append(dict(d["agents"][0])), ()),  # a repeated id
        (lambda d: d["agents"][0]["states"][-1].__setitem__(0, 0.5), ("agents", 0, "states")),
    ],
)
def test_cross_field_rules_are_refused_as_pydantic_does(edit: Any, loc: tuple[Any, ...]) -> None:
    doc = json.loads(json.dumps(BASE))
    edit(doc)
    raw = orjson.dumps(doc)
    with pytest.raises(RequestError) as ours:
        decode_request(raw, "json")
    _, theirs = _pydantic(raw, "json")
    assert theirs is not None
    assert [i.loc for i in ours.value.issues] == [i.loc for i in theirs.issues]
    assert ours.value.issues[0].loc[: len(loc)] == loc


def test_lax_numbers_fall_back_to_pydantic() -> None:
    doc = json.loads(json.dumps(BASE))
    doc["options"] = {"num_samples": 400.0}  # an int as a float: pydantic converts it
    req = decode_request(orjson.dumps(doc), "json")
    assert req.options.num_samples == 400 and not isinstance(req, StrictRequest)
