"""Bounded decoding of plan-v1 bodies: JSON or msgpack bytes straight into a validated request.

:func:`decode_request` is what the service runs on every body. Its cost and its memory are
bounded by the contract (``riskmap.contract``) rather than by what a client sends:

1. **Strict pass** (every valid request, the hot path): msgspec decodes the bytes into typed
   structs generated from the contract's pydantic models (:func:`strict_type`), with every
   constraint the models carry: row widths, number bounds (NaN and infinities fail them), enum
   values, string and list lengths, unknown fields forbidden. It validates while it parses and
   stops at the first error, so ``{"agents": [{}, {}, ...]}`` fails at ``agents[0]`` without
   building the rest; a msgpack list over its bound fails at its header. The cross-field rules
   (``t`` increasing, the last ego row at ``t == 0``, agents' ``t <= 0``, unique agent ids) are
   checked on the result. The structs have the models' attribute names, so that
   ``DrivingContext.from_request`` reads them as it reads a :class:`PlanRequest`.
2. **Error pass** (only when the strict pass failed): a well-formedness check that builds
   nothing (msgspec skips the document as ``Raw``; a body nested too deeply is a 400), then a
   *shape* pass with the same structure and list bounds but any scalar at the leaves
   (:func:`shape_type`), and pydantic validating the result one list item at a time, stopping
   once ``MAX_ISSUES`` issues are found. Pydantic has the last word: a document it accepts (it
   also converts, e.g. ``400.0`` for an int) is planned, so the strict pass never refuses what
   :func:`riskmap.contract.parse_request` accepts.

Memory: the strict pass builds only values that passed their checks, and a JSON list longer
than its bound only when all its items are valid (msgspec counts a JSON list once it is read);
the error pass builds lists within their bounds only. Errors: 400 (:class:`MalformedBodyError`)
for what is not one well-formed document (including msgpack extension types and non-string map
keys, numbers that overflow a double, nesting past the interpreter's recursion limit), 422
(:class:`RequestError`, at most ``MAX_ISSUES`` located issues) for the rest.
"""

from __future__ import annotations

import itertools
import re
import types
import typing
from enum import Enum
from typing import Annotated, Any, Literal, Union

import annotated_types as at
import msgspec
from pydantic import BaseModel, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

from riskmap.contract import (
    AGENT_T_TOLERANCE,
    EGO_T0_TOLERANCE,
    PlanRequest,
    field_issues,
)
from riskmap.errors import MAX_ISSUES, FieldIssue, MalformedBodyError, RequestError

FLOAT_MAX = 1.7976931348623157e308
SHAPE_ROW_MAX = 16  # items of a row or point accepted by the shape pass (the contract has 6 / 2)
Scalar = Union[str, int, float, bool, None]  # noqa: UP007  (msgspec reads typing.Union)

_MISSING = object()


# ---------------------------------------------------------------------------------------------
# Contract models -> msgspec types
# ---------------------------------------------------------------------------------------------
_META_NAMES: dict[type, str] = {
    at.Ge: "ge",
    at.Le: "le",
    at.Gt: "gt",
    at.Lt: "lt",
    at.MinLen: "min_length",
    at.MaxLen: "max_length",
}


def _constraints(meta: list[Any]) -> dict[str, Any]:
    """msgspec ``Meta`` keywords of pydantic / annotated-types constraints."""
    out: dict[str, Any] = {}
    for m in meta:
        if isinstance(m, FieldInfo):
            out.update(_constraints(list(m.metadata)))
        elif type(m) in _META_NAMES:
            name = _META_NAMES[type(m)]
            out[name] = getattr(m, name)
    return out


def _with_meta(tp: Any, kw: dict[str, Any]) -> Any:
    return Annotated[tp, msgspec.Meta(**kw)] if kw else tp


class _Builder:
    """Turns the contract's annotations into msgspec types, ``strict`` or ``shape``."""

    def __init__(self, strict: bool) -> None:
        self.strict = strict
        self.structs: dict[type[BaseModel], type[msgspec.Struct]] = {}

    def type_of(self, tp: Any, meta: list[Any] | tuple[Any, ...] = ()) -> Any:
        meta = list(meta)
        origin = typing.get_origin(tp)
        if origin is Annotated:
            base, *extra = typing.get_args(tp)
            return self.type_of(base, [*extra, *meta])
        kw = _constraints(meta)
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            return self.struct(tp)
        if origin is list:
            (item,) = typing.get_args(tp)
            if not self.strict:
                kw.pop("min_length", None)  # the shape pass bounds lists from above only
            return _with_meta(list[self.type_of(item)], kw)  # type: ignore[misc]
        if origin is tuple:
            args = typing.get_args(tp)
            if self.strict:
                return tuple[tuple(self.type_of(a) for a in args)]  # type: ignore[misc]
            return Annotated[list[Scalar], msgspec.Meta(max_length=SHAPE_ROW_MAX)]
        if origin in (Union, types.UnionType):
            args = typing.get_args(tp)
            if not self.strict:
                return Scalar
            # a field's constraints belong to its non-None arms (``float | None`` with gt/le)
            arms = tuple(self.type_of(a, () if a is type(None) else meta) for a in args)
            return Union[arms]  # noqa: UP007
        if not self.strict:
            return Scalar
        if tp is float:
            if "gt" not in kw:  # finite: NaN and infinities fail the bounds
                kw.setdefault("ge", -FLOAT_MAX)
            if "lt" not in kw:
                kw.setdefault("le", FLOAT_MAX)
            return Annotated[float, msgspec.Meta(**kw)]
        if tp in (int, str):
            return _with_meta(tp, kw)
        if tp in (bool, type(None)) or origin is Literal:
            return tp
        if isinstance(tp, type) and issubclass(tp, Enum):
            return tp
        raise TypeError(f"no msgspec type for {tp!r}")

    def struct(self, model: type[BaseModel]) -> type[msgspec.Struct]:
        if model in self.structs:
            return self.structs[model]
        fields: list[tuple[str, Any, Any]] = []
        rename: dict[str, str] = {}
        for name, info in model.model_fields.items():
            tp = self.type_of(info.annotation, info.metadata)
            if info.alias and info.alias != name:
                rename[name] = info.alias
            if info.is_required():
                fields.append((name, tp, msgspec.NODEFAULT))
            elif not self.strict:
                fields.append((name, tp | msgspec.UnsetType, msgspec.UNSET))
            elif info.default_factory is not None:
                factory = info.default_factory
                if isinstance(factory, type) and issubclass(factory, BaseModel):
                    factory = self.struct(factory)
                fields.append((name, tp, msgspec.field(default_factory=factory)))  # type: ignore[arg-type]
            else:
                fields.append((name, tp, info.default))
        required = [f for f in fields if f[2] is msgspec.NODEFAULT]
        optional = [f for f in fields if f[2] is not msgspec.NODEFAULT]
        cls = msgspec.defstruct(
            ("Wire" if self.strict else "Shape") + model.__name__,
            [(n, t) for n, t, _ in required] + optional,
            namespace={"__plan_v1__": self.strict, "__doc__": f"{model.__name__}, decoded."},
            forbid_unknown_fields=True,
            rename=rename or None,
            kw_only=True,
            gc=False,  # decoded documents have no reference cycles
        )
        self.structs[model] = cls
        return cls


def strict_type(model: type[BaseModel] = PlanRequest) -> Any:
    """The msgspec struct of ``model`` with every field constraint of the contract."""
    return _Builder(strict=True).struct(model)


def shape_type(model: type[BaseModel] = PlanRequest) -> Any:
    """The msgspec struct of ``model``'s shape: objects with their required keys and no unknown
    ones, lists bounded from above, rows of at most ``SHAPE_ROW_MAX`` items, scalars anywhere
    a scalar goes (pydantic checks those)."""
    return _Builder(strict=False).struct(model)


StrictRequest = strict_type()
ShapeRequest = shape_type()
_DECODERS: dict[str, tuple[Any, Any, Any]] = {
    "json": (
        msgspec.json.Decoder(StrictRequest),
        msgspec.json.Decoder(ShapeRequest),
        msgspec.json.Decoder(msgspec.Raw),
    ),
    "msgpack": (
        msgspec.msgpack.Decoder(StrictRequest),
        msgspec.msgpack.Decoder(ShapeRequest),
        msgspec.msgpack.Decoder(msgspec.Raw),
    ),
}


# ---------------------------------------------------------------------------------------------
# Cross-field rules of the strict pass (the models' validators say the same in their words)
# ---------------------------------------------------------------------------------------------
def _increasing(rows: list[Any]) -> bool:
    return all(a[0] < b[0] for a, b in itertools.pairwise(rows))


def _cross_checks_pass(req: Any) -> bool:
    """Whether a strictly decoded request also keeps the rules between fields."""
    ego = req.ego.states
    if not _increasing(ego) or abs(ego[-1][0]) > EGO_T0_TOLERANCE:
        return False
    ids = set()
    for a in req.agents:
        if not _increasing(a.states) or a.states[-1][0] > AGENT_T_TOLERANCE:
            return False
        ids.add(a.id)
    return len(ids) == len(req.agents)


# ---------------------------------------------------------------------------------------------
# msgspec errors -> located issues
# ---------------------------------------------------------------------------------------------
_PATH_PART = re.compile(r"\.([^.\[]+)|\[(\d+)\]")


def _parse_path(path: str) -> tuple[str | int, ...]:
    """``$.agents[3].states`` -> ("agents", 3, "states")."""
    return tuple(
        int(idx) if idx else name for name, idx in _PATH_PART.findall(path.removeprefix("$"))
    )


def _issue_from_msgspec(message: str) -> tuple[FieldIssue, bool]:
    """The issue of a msgspec ValidationError message, and whether it is a malformed body
    (an extension type, a non-string key, a number out of range) rather than a bad field."""
    text, _, path = message.partition(" - at `")
    path = path.rstrip("`")
    key_error = path.startswith("key` in `")
    loc = _parse_path(path.removeprefix("key` in `"))
    if "got `ext`" in text or "got `datetime`" in text:
        return FieldIssue(loc, "msgpack extension types are not allowed", "malformed"), True
    if key_error:
        return FieldIssue(loc, "map keys must be strings", "malformed"), True
    if text.startswith("Number out of range"):
        return FieldIssue(loc, "a number overflows a double", "malformed"), True
    if m := re.match(r"Object missing required field `(.*)`$", text):
        return FieldIssue((*loc, m.group(1)), "Field required", "missing"), False
    if m := re.match(r"Object contains unknown field `(.*)`$", text, re.S):
        extra = FieldIssue((*loc, m.group(1)), "Extra inputs are not permitted", "extra_forbidden")
        return extra, False
    if m := re.match(r"Expected `array` of length <= (\d+)", text):
        if int(m.group(1)) == SHAPE_ROW_MAX:  # a row or a point (6 or 2 numbers)
            return FieldIssue(loc, "too many items for a row or point", "too_long"), False
        return FieldIssue(loc, f"List should have at most {m.group(1)} items", "too_long"), False
    if not loc and text.startswith("Expected `object`"):
        got = text.rpartition("got ")[2].strip("`")
        return FieldIssue((), f"the body must be an object, got {got}", "value_error"), False
    return FieldIssue(loc, text, "type_error"), False


# ---------------------------------------------------------------------------------------------
# The error pass: pydantic one list item at a time, stopping at MAX_ISSUES
# ---------------------------------------------------------------------------------------------
def _model_list_item(info: FieldInfo) -> type[BaseModel] | None:
    """The item model of a ``list[Model]`` field, else None."""
    tp = info.annotation
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        if isinstance(item, type) and issubclass(item, BaseModel):
            return item
    return None


def _has_model_lists(model: type[BaseModel]) -> bool:
    def nested(tp: Any) -> bool:
        return isinstance(tp, type) and issubclass(tp, BaseModel) and _has_model_lists(tp)

    return any(
        _model_list_item(i) is not None or nested(i.annotation) for i in model.model_fields.values()
    )


_ADAPTERS: dict[int, TypeAdapter[Any]] = {}


def _adapter(info: FieldInfo, *, items: bool = False) -> TypeAdapter[Any]:
    """A TypeAdapter of a field's annotation and constraints (``items``: of a list field's
    constraints alone, its items accepted as they are)."""
    key = id(info) * 2 + items
    if key not in _ADAPTERS:
        tp = list[Any] if items else info.annotation
        # built at run time from the field's metadata, so not a static type form
        form: Any = Annotated[tp, *info.metadata]
        _ADAPTERS[key] = TypeAdapter(form)
    return _ADAPTERS[key]


class _Sink:
    def __init__(self) -> None:
        self.issues: list[FieldIssue] = []

    @property
    def full(self) -> bool:
        return len(self.issues) >= MAX_ISSUES

    def add_validation(self, exc: ValidationError, prefix: tuple[str | int, ...]) -> None:
        self.issues.extend(field_issues(exc, prefix))


def _validate_fields(
    model: type[BaseModel], data: dict[str, Any], loc: tuple[str | int, ...], sink: _Sink
) -> None:
    """Validate ``data`` against ``model`` field by field, list items one at a time."""
    for name, info in model.model_fields.items():
        if sink.full:
            return
        key = info.alias or name
        value = data.get(key, _MISSING)
        where = (*loc, key)
        if value is _MISSING:
            if info.is_required():
                sink.issues.append(FieldIssue(where, "Field required", "missing"))
            continue
        item = _model_list_item(info)
        if item is not None and isinstance(value, list):
            try:
                _adapter(info, items=True).validate_python(value)
            except ValidationError as exc:
                sink.add_validation(exc, where)
                continue  # the list itself is wrong (too long, too short): not its items
            for i, element in enumerate(value):
                if sink.full:
                    return
                _validate_whole(item, element, (*where, i), sink)
            continue
        sub = info.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel) and isinstance(value, dict):
            _validate_whole(sub, value, where, sink)
            continue
        try:
            _adapter(info).validate_python(value)
        except ValidationError as exc:
            sink.add_validation(exc, where)


def _validate_whole(
    model: type[BaseModel], data: Any, loc: tuple[str | int, ...], sink: _Sink
) -> None:
    if isinstance(data, dict) and _has_model_lists(model):
        _validate_fields(model, data, loc, sink)
        return
    try:
        model.model_validate(data)
    except ValidationError as exc:
        sink.add_validation(exc, loc)


def _error_pass(raw: bytes, encoding: str) -> PlanRequest:
    """Decode a body the strict pass refused: 400, 422 with bounded issues, or the request
    pydantic accepts."""
    _, shape_decoder, raw_decoder = _DECODERS[encoding]
    name = "JSON" if encoding == "json" else "msgpack"
    try:
        raw_decoder.decode(raw)  # well-formed at all? (skips, builds nothing)
        shape = shape_decoder.decode(raw)
    except RecursionError:
        raise MalformedBodyError(f"malformed {name}: nested too deeply") from None
    except msgspec.ValidationError as exc:  # (a subclass of DecodeError)
        issue, malformed = _issue_from_msgspec(str(exc))
        if malformed:
            raise MalformedBodyError(f"malformed {name}: {issue.msg}") from None
        raise RequestError([issue]) from None
    except msgspec.DecodeError as exc:
        raise MalformedBodyError(f"malformed {name}: {_decode_message(str(exc))}") from None
    doc = msgspec.to_builtins(shape)
    sink = _Sink()
    _validate_fields(PlanRequest, doc, (), sink)
    if sink.issues:
        raise RequestError.collect(sink.issues, stopped=sink.full)
    try:  # every field is valid: what is left are the rules between fields
        return PlanRequest.model_validate(doc)
    except ValidationError as exc:
        raise RequestError(field_issues(exc)) from None


def _decode_message(text: str) -> str:
    if "truncated" in text:
        return "the body ends inside an object"
    if m := re.search(r"trailing characters \(byte (\d+)\)", text):
        return f"bytes after the document (from byte {m.group(1)})"
    return text.removeprefix("JSON is malformed: ").removeprefix("MessagePack data is malformed: ")


def decode_request(raw: bytes, encoding: str) -> Any:
    """A validated request from a body (``encoding`` ``"json"`` or ``"msgpack"``): the strict
    pass's struct (attributes as :class:`PlanRequest`'s) or, where only pydantic accepts the
    document, a :class:`PlanRequest`.

    Raises:
        MalformedBodyError: not one well-formed document (answered 400).
        RequestError: invalid, with at most ``MAX_ISSUES`` located issues (answered 422).
    """
    strict = _DECODERS[encoding][0]
    try:
        req = strict.decode(raw)
    except msgspec.ValidationError as exc:
        message = str(exc)
        if message.startswith("Expected `array` of length <= "):
            # a list over its bound (its items all valid, or it had failed at one): the same
            # answer the error pass would give, without decoding the long list a second time
            raise RequestError([_issue_from_msgspec(message)[0]]) from None
    except msgspec.DecodeError as exc:
        name = "JSON" if encoding == "json" else "msgpack"
        raise MalformedBodyError(f"malformed {name}: {_decode_message(str(exc))}") from None
    except RecursionError:
        pass  # the error pass says so
    else:
        if _cross_checks_pass(req):
            return req
    return _error_pass(raw, encoding)


__all__ = [
    "SHAPE_ROW_MAX",
    "ShapeRequest",
    "StrictRequest",
    "decode_request",
    "shape_type",
    "strict_type",
]
