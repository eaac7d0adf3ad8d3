"""Typed errors of the core.

Every bad input raises :class:`RequestError`, whose ``issues`` name each bad field by its location
in the plan-v1 document (``("agents", 3, "states", 2)``) so that the service can answer 422 with
the location of every bad field, and a command-line user reads which field is wrong.

An error answer is bounded whatever the request: at most :data:`MAX_ISSUES` located issues are
kept (``omitted`` counts the others that were found; validation of a long list stops once it
has found that many), and every message and location part is cut to a fixed length
(:data:`MAX_MSG_CHARS`, :data:`MAX_LOC_CHARS`), so that a document with two million bad fields
or a 7 MB unknown key still gets an answer of a few kilobytes.

A body that is not well-formed JSON / msgpack at all raises :class:`MalformedBodyError`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

MAX_ISSUES = 20  # located issues in one error answer; the rest are counted
MAX_MSG_CHARS = 300  # characters of one issue's message
MAX_LOC_CHARS = 64  # characters of one string in an issue's location
MAX_LOC_PARTS = 12  # parts of one location (the contract nests 6 deep)


def _cut(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


class MalformedBodyError(ValueError):
    """The body is not one well-formed JSON / msgpack document (answered 400)."""


@dataclass(frozen=True)
class FieldIssue:
    """One bad field: where it is in the request document, and what is wrong with it.

    Long messages and location strings are cut (``MAX_MSG_CHARS``, ``MAX_LOC_CHARS``).
    """

    loc: tuple[str | int, ...]
    msg: str
    type: str = "value_error"

    def __post_init__(self) -> None:
        loc = tuple(
            _cut(p, MAX_LOC_CHARS) if isinstance(p, str) else p for p in self.loc[:MAX_LOC_PARTS]
        )
        object.__setattr__(self, "loc", loc)
        object.__setattr__(self, "msg", _cut(str(self.msg), MAX_MSG_CHARS))
        object.__setattr__(self, "type", _cut(str(self.type), MAX_LOC_CHARS))

    def as_dict(self) -> dict[str, object]:
        return {"loc": list(self.loc), "msg": self.msg, "type": self.type}

    def __str__(self) -> str:
        where = ".".join(str(p) for p in self.loc) or "<body>"
        return f"{where}: {self.msg}"


@dataclass
class RequestError(ValueError):
    """A plan-v1 request that cannot be planned; ``issues`` lists the bad fields (at most
    ``MAX_ISSUES``), ``omitted`` counts the further ones found but not listed, and ``stopped``
    says that validation stopped early (more bad fields may follow)."""

    issues: list[FieldIssue] = field(default_factory=list)
    omitted: int = 0
    stopped: bool = False

    def __post_init__(self) -> None:
        if len(self.issues) > MAX_ISSUES:
            self.omitted += len(self.issues) - MAX_ISSUES
            self.issues = self.issues[:MAX_ISSUES]
        super().__init__(str(self))

    @property
    def count(self) -> int:
        """Issues found (listed and omitted)."""
        return len(self.issues) + self.omitted

    def __str__(self) -> str:
        if not self.issues:
            return "invalid request"
        n = self.count
        more = "+" if self.stopped else ""
        head = f"invalid request ({n}{more} issue{'s' if n > 1 or more else ''}"
        if self.omitted or self.stopped:
            head += f", the first {len(self.issues)} listed"
        return head + "): " + "; ".join(str(i) for i in self.issues[:10])

    @classmethod
    def single(
        cls, loc: tuple[str | int, ...], msg: str, type: str = "value_error"
    ) -> RequestError:
        return cls([FieldIssue(loc, msg, type)])

    @classmethod
    def collect(cls, issues: Iterable[FieldIssue], stopped: bool = False) -> RequestError:
        """The error of many issues, keeping the first ``MAX_ISSUES``."""
        return cls(list(issues), stopped=stopped)


__all__ = [
    "MAX_ISSUES",
    "MAX_LOC_CHARS",
    "MAX_LOC_PARTS",
    "MAX_MSG_CHARS",
    "FieldIssue",
    "MalformedBodyError",
    "RequestError",
]
