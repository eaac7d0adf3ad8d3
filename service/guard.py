"""Connection guards under uvicorn: header and slow-reader timeouts, and the buffered-bytes budget.

uvicorn times out idle keep-alive connections (``timeout_keep_alive``) and limits connections
(``limit_concurrency``), but nothing in it times the headers of a request or a client that
stops reading its answer. :class:`GuardedHttpToolsProtocol` (uvicorn's httptools protocol, used
with ``http=`` in ``service.main.serve``) adds both:

- **headers**: from the moment a connection is made, or a request on it begins, its headers must
  arrive within ``RISKMAP_HEADER_TIMEOUT_S``; otherwise the connection is answered 408 and
  closed (a socket that connects and sends nothing, or trickles its headers, holds nothing long);
- **slow readers**: when the transport's write buffer is over its high-water mark (the client
  does not read), the client has ``RISKMAP_SEND_TIMEOUT_S`` to drain it below the low-water mark;
  otherwise the connection is aborted and its buffer dropped, so that a client that never reads
  pins its answer for that long at most.

The body of a request is timed by the plan route itself (408 after ``RISKMAP_BODY_TIMEOUT_S``,
``service.pipeline.read_body``), which also keeps every worker's bytes of bodies being read
within ``RISKMAP_MAX_BUFFERED_BYTES`` (:class:`BufferBudget`).
"""

from __future__ import annotations

import asyncio
import functools
import logging
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

logger = logging.getLogger("service")

_BODY_408 = b'{"detail":"the request headers did not arrive in time","errors":[]}'
RESPONSE_408 = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
    b"content-length: %d\r\n\r\n%s" % (len(_BODY_408), _BODY_408)
)


@functools.cache
def _timeouts() -> tuple[float, float]:
    from service.settings import Settings  # each worker reads its own environment once

    s = Settings()
    return s.header_timeout_s, s.send_timeout_s


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a header timeout and a slow-reader timeout."""

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._header_timer: asyncio.TimerHandle | None = None
        self._write_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        for timer in (self._header_timer, self._write_timer):
            if timer is not None:
                timer.cancel()
        self._header_timer = self._write_timer = None
        super().connection_lost(exc)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._header_timer is None:  # the next request on a kept-alive connection
            self._arm_header_timer()

    def on_headers_complete(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        super().on_headers_complete()

    def pause_writing(self) -> None:
        super().pause_writing()
        if self._write_timer is None:
            self._write_timer = self.loop.call_later(_timeouts()[1], self._slow_reader)

    def resume_writing(self) -> None:
        super().resume_writing()
        if self._write_timer is not None:
            self._write_timer.cancel()
            self._write_timer = None

    def _arm_header_timer(self) -> None:
        self._header_timer = self.loop.call_later(_timeouts()[0], self._headers_late)

    def _headers_late(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            self.transport.write(RESPONSE_408)
            self.transport.close()

    def _slow_reader(self) -> None:
        self._write_timer = None
        if not self.transport.is_closing():
            logger.warning("a client did not read its answer in time: connection aborted")
            self.transport.abort()  # drops the unsent buffer


class BufferBudget:
    """Bytes of request bodies a worker holds while reading them, within ``limit``.

    Used from the event loop only (one per worker), so a plain counter suffices.
    """

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.held = 0

    def take(self, n: int) -> bool:
        """Hold ``n`` more bytes; False (holding nothing more) where that passes the limit."""
        if self.held + n > self.limit:
            return False
        self.held += n
        return True

    def give(self, n: int) -> None:
        self.held -= n


def http_protocol() -> Any:
    """The ``http=`` of uvicorn's Config: the guarded httptools protocol (uvicorn[standard])."""
    return GuardedHttpToolsProtocol


__all__ = ["RESPONSE_408", "BufferBudget", "GuardedHttpToolsProtocol", "http_protocol"]
