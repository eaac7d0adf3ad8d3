"""Wire encodings of plan-v1: JSON (orjson) and msgpack, and content negotiation.

Requests: ``Content-Type: application/json`` or ``application/msgpack`` (also
``application/x-msgpack``); parameters such as ``; charset=utf-8`` are ignored, anything else is
unsupported (415). Plan bodies are decoded by :func:`riskmap.wire.decode_request` (msgspec, typed
and bounded by the contract). :func:`decode` is the generic decoder of a plain document: msgpack
with the contract's maxima as limits (``DECODE_LIMITS``) and no extension types (the timestamp
extension included), JSON with orjson (>= 3.9.15, whose parser limits nesting to 1024 levels).

Responses: encoded as the request was, unless ``Accept`` prefers the other encoding. ``Accept``
is parsed per RFC 9110: media ranges with q-values, ``type/*`` and ``*/*``; the most specific
range that matches a type gives its q; the higher q wins and a tie keeps the request's encoding.
An ``Accept`` that matches neither encoding is ignored (the request's encoding is used; the
service never answers 406).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, cast

import msgpack
import orjson

from riskmap.contract import (
    MAX_AGENTS,
    MAX_MAP_ELEMENTS,
    MAX_POLYLINE_POINTS,
    MAX_REQUEST_ID_CHARS,
)
from riskmap.errors import MalformedBodyError

# msgpack limits from the contract's maxima: the longest list, the widest object (PlanRequest
# has 5 keys, none more than 6), the longest string in UTF-8 bytes, and no binary values
DECODE_LIMITS: dict[str, int] = {
    "max_array_len": max(MAX_AGENTS, MAX_MAP_ELEMENTS, MAX_POLYLINE_POINTS),
    "max_map_len": 16,
    "max_str_len": 4 * MAX_REQUEST_ID_CHARS,
    "max_bin_len": 0,
    "max_ext_len": 0,  # the timestamp extension bypasses ext_hook: refuse every extension
}


class Encoding(StrEnum):
    json = "json"
    msgpack = "msgpack"


JSON_TYPE = "application/json"
MSGPACK_TYPE = "application/msgpack"
MSGPACK_LEGACY_TYPE = "application/x-msgpack"
MEDIA_TYPES: dict[str, Encoding] = {
    JSON_TYPE: Encoding.json,
    MSGPACK_TYPE: Encoding.msgpack,
    MSGPACK_LEGACY_TYPE: Encoding.msgpack,
}
SUPPORTED_TYPES = ", ".join(MEDIA_TYPES)


class UnsupportedMediaTypeError(ValueError):
    """The request's Content-Type is not one of :data:`MEDIA_TYPES` (answered 415)."""


class _ExtensionTypeError(ValueError):
    pass


@dataclass(frozen=True)
class Negotiated:
    """An encoding and the media type that names it in ``Content-Type``."""

    encoding: Encoding
    media_type: str


JSON = Negotiated(Encoding.json, JSON_TYPE)
MSGPACK = Negotiated(Encoding.msgpack, MSGPACK_TYPE)


def _media_type(value: str) -> str:
    return value.split(";", 1)[0].strip().lower()


def request_encoding(content_type: str | None) -> Negotiated:
    """The encoding a request body declares.

    Raises:
        UnsupportedMediaTypeError: no Content-Type, or one the service does not speak.
    """
    if not content_type:
        raise UnsupportedMediaTypeError(f"missing Content-Type: send one of {SUPPORTED_TYPES}")
    mt = _media_type(content_type)
    enc = MEDIA_TYPES.get(mt)
    if enc is None:
        raise UnsupportedMediaTypeError(
            f"unsupported Content-Type {mt!r}: send one of {SUPPORTED_TYPES}"
        )
    return Negotiated(enc, mt)


@dataclass(frozen=True)
class MediaRange:
    """One element of an Accept header."""

    type: str
    subtype: str
    q: float

    def specificity(self, media_type: str) -> int:
        """-1 where this range does not match ``media_type``, else 0 (*/*), 1 (type/*), 2."""
        t, _, s = media_type.partition("/")
        if self.type == "*":
            return 0 if self.subtype == "*" else -1
        if self.type != t:
            return -1
        if self.subtype == "*":
            return 1
        return 2 if self.subtype == s else -1


def parse_accept(accept: str | None) -> list[MediaRange]:
    """Media ranges of an Accept header; malformed elements are skipped, q defaults to 1."""
    out: list[MediaRange] = []
    for element in (accept or "").split(","):
        parts = element.split(";")
        mt = parts[0].strip().lower()
        t, sep, s = mt.partition("/")
        if not sep or not t or not s:
            continue
        q = 1.0
        for param in parts[1:]:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = min(max(float(value.strip()), 0.0), 1.0)
                except ValueError:
                    q = 0.0
        out.append(MediaRange(t, s, q))
    return out


def _quality(ranges: list[MediaRange], media_type: str) -> tuple[float, int]:
    """q of the most specific matching range (first one at equal specificity), -1 if none."""
    best_spec, best_q = -1, -1.0
    for r in ranges:
        spec = r.specificity(media_type)
        if spec > best_spec:
            best_spec, best_q = spec, r.q
    return best_q, best_spec


def negotiate(accept: str | None, default: Negotiated) -> Negotiated:
    """The response encoding: ``default`` (the request's) unless Accept prefers the other."""
    ranges = parse_accept(accept)
    if not ranges:
        return default
    candidates = [
        (JSON_TYPE, JSON),
        (MSGPACK_TYPE, MSGPACK),
        (MSGPACK_LEGACY_TYPE, Negotiated(Encoding.msgpack, MSGPACK_LEGACY_TYPE)),
    ]
    scored: dict[Encoding, tuple[float, int, Negotiated]] = {}
    for mt, neg in candidates:
        q, spec = _quality(ranges, mt)
        # per encoding the most specific spelling decides (a named type beats a wildcard)
        prev = scored.get(neg.encoding)
        if prev is None or (spec, q) > (prev[1], prev[0]):
            scored[neg.encoding] = (q, spec, neg)
    best_q = max(q for q, _, _ in scored.values())
    if best_q <= 0.0:
        return default  # Accept names neither encoding: answer in the request's
    if scored[default.encoding][0] == best_q:
        own = scored[default.encoding]
        return own[2] if own[1] == 2 else default
    return next(neg for q, _, neg in scored.values() if q == best_q)


def negotiate_error(content_type: str | None, accept: str | None) -> Negotiated:
    """Encoding of an error body: as negotiated, JSON where the request's encoding is unknown."""
    try:
        default = request_encoding(content_type)
    except UnsupportedMediaTypeError:
        default = JSON
    return negotiate(accept, default)


# ---------------------------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------------------------
def _reject_ext(code: int, data: bytes) -> Any:
    raise _ExtensionTypeError(f"msgpack extension type {code} is not allowed")


def decode(raw: bytes, encoding: Encoding, max_bytes: int) -> Any:
    """Decode a request body (already read within ``max_bytes``).

    JSON: orjson (rejects NaN and Infinity tokens and numbers that overflow a double).
    msgpack: strings as str, map keys must be strings, no extension types, one object and no
    trailing bytes, at most ``DECODE_LIMITS`` long lists, maps and strings.

    Raises:
        MalformedBodyError: the body is not one well-formed document.
    """
    if encoding is Encoding.json:
        try:
            return orjson.loads(raw)
        except orjson.JSONDecodeError as exc:
            raise MalformedBodyError(f"malformed JSON: {exc}") from None
    unpacker = msgpack.Unpacker(
        raw=False,
        strict_map_key=True,
        ext_hook=_reject_ext,
        max_buffer_size=max(max_bytes, len(raw)),
        **DECODE_LIMITS,
    )
    try:
        unpacker.feed(raw)
        doc = unpacker.unpack()
    except _ExtensionTypeError as exc:
        raise MalformedBodyError(f"malformed msgpack: {exc}") from None
    except msgpack.OutOfData:
        raise MalformedBodyError("malformed msgpack: the body ends inside an object") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        msg = str(exc)
        if "max_ext_len" in msg:
            msg = "msgpack extension types are not allowed"
        raise MalformedBodyError(f"malformed msgpack: {msg or type(exc).__name__}") from None
    if unpacker.tell() != len(raw):
        raise MalformedBodyError(
            f"malformed msgpack: {len(raw) - unpacker.tell()} bytes after the document"
        )
    return doc


# ---------------------------------------------------------------------------------------------
# Encoding
# ---------------------------------------------------------------------------------------------
def encode(obj: Any, encoding: Encoding) -> bytes:
    """Encode a plain document (dicts, lists, str, int, float, bool, None)."""
    if encoding is Encoding.json:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)
    return cast(bytes, msgpack.packb(obj, use_bin_type=True))


@dataclass(frozen=True)
class OpenDocument:
    """An encoded map still missing its last entry (so that it can carry its own encode time)."""

    encoding: Encoding
    head: bytes
    entries: int


def encode_open(doc: dict[str, Any], encoding: Encoding) -> OpenDocument:
    """Encode every entry of ``doc``; :func:`close_document` appends one more and finishes it."""
    if encoding is Encoding.json:
        body = encode(doc, encoding)
        return OpenDocument(encoding, body[:-1], len(doc))  # without the closing brace
    parts = [msgpack.packb(k, use_bin_type=True) + encode(v, encoding) for k, v in doc.items()]
    return OpenDocument(encoding, b"".join(parts), len(doc))


def close_document(doc: OpenDocument, key: str, value: Any) -> bytes:
    """The finished document: ``doc``'s entries then ``key: value``."""
    if doc.encoding is Encoding.json:
        sep = b"," if doc.entries else b""
        return doc.head + sep + orjson.dumps(key) + b":" + encode(value, doc.encoding) + b"}"
    header = cast(bytes, msgpack.Packer().pack_map_header(doc.entries + 1))
    return header + doc.head + cast(bytes, msgpack.packb(key)) + encode(value, doc.encoding)


__all__ = [
    "DECODE_LIMITS",
    "JSON",
    "JSON_TYPE",
    "MEDIA_TYPES",
    "MSGPACK",
    "MSGPACK_LEGACY_TYPE",
    "MSGPACK_TYPE",
    "Encoding",
    "MalformedBodyError",
    "MediaRange",
    "Negotiated",
    "OpenDocument",
    "UnsupportedMediaTypeError",
    "close_document",
    "decode",
    "encode",
    "encode_open",
    "negotiate",
    "negotiate_error",
    "parse_accept",
    "request_encoding",
]
