"""Retries of the plan clients: the policy (which answers and failures are retried, the
backoff with jitter, ``Retry-After``), the events a caller may observe, and the per-call
attempt state both clients share.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass

import httpx

from clients.encoding import (
    parse_retry_after,
)
from clients.results import (
    PlanConnectionError,
    PlanTimeoutError,
)

RETRY_STATUSES = frozenset({503})
# transport failures worth another try; anything else (an unsupported URL scheme, a local
# protocol error) is a bug of the caller and raised at once
RETRYABLE_ERRORS: tuple[type[Exception], ...] = (
    httpx.TimeoutException,
    httpx.NetworkError,
    httpx.RemoteProtocolError,
)


# ---------------------------------------------------------------------------------------------
# Retries
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RetryPolicy:
    """How a call retries (see the module docstring).

    Attributes:
        retries: retries after the first attempt (0: none); a call makes at most
            ``retries + 1`` attempts.
        backoff: s, the first back-off (doubling with every retry).
        backoff_max: s, the largest exponential back-off.
        retry_after_cap: s, the most a ``Retry-After`` header is honoured for.
    """

    retries: int = 3
    backoff: float = 0.05
    backoff_max: float = 2.0
    retry_after_cap: float = 5.0

    def __post_init__(self) -> None:
        if self.retries < 0 or self.backoff < 0 or self.backoff_max < 0:
            raise ValueError("retries, backoff and backoff_max must be >= 0")
        if self.retry_after_cap < 0:
            raise ValueError("retry_after_cap must be >= 0")

    def delay(self, retry: int, retry_after: float | None, rng: random.Random) -> float:
        """Seconds to wait before retry number ``retry`` (0-based)."""
        expo = min(self.backoff_max, self.backoff * 2.0**retry) * rng.uniform(0.5, 1.0)
        if retry_after is None:
            return expo
        return max(expo, min(retry_after, self.retry_after_cap) + rng.uniform(0.0, self.backoff))


@dataclass(frozen=True)
class RetryEvent:
    """Passed to ``on_retry`` before each back-off wait.

    Attributes:
        attempt: the attempt that failed (1-based).
        delay_s: the wait before the next attempt, s.
        reason: ``"503"`` or the transport error's class name (``ConnectError``, ``ReadTimeout``).
        status: the HTTP status (503) or None for a transport failure.
        retry_after: the ``Retry-After`` seconds of a 503 (None where absent).
        method, path: the call.
    """

    attempt: int
    delay_s: float
    reason: str
    status: int | None
    retry_after: float | None
    method: str
    path: str


class Attempts:
    """The retry bookkeeping of one call, shared by the sync and async loops."""

    def __init__(
        self,
        policy: RetryPolicy,
        rng: random.Random,
        on_retry: Callable[[RetryEvent], None] | None,
        method: str,
        path: str,
        request_id: str | None,
        retry_statuses: frozenset[int],
    ) -> None:
        self.policy = policy
        self.rng = rng
        self.on_retry = on_retry
        self.method = method
        self.path = path
        self.request_id = request_id
        self.retry_statuses = retry_statuses
        self.attempts = 0
        self.t_call = time.perf_counter()
        self.t_attempt = self.t_call

    def start(self) -> None:
        self.attempts += 1
        self.t_attempt = time.perf_counter()

    def _retry(self, reason: str, status: int | None, retry_after: float | None) -> float:
        delay = self.policy.delay(self.attempts - 1, retry_after, self.rng)
        if self.on_retry is not None:
            self.on_retry(
                RetryEvent(
                    self.attempts, delay, reason, status, retry_after, self.method, self.path
                )
            )
        return delay

    def failed(self, exc: Exception) -> float:
        """A transport failure: the wait before retrying, or raise the typed error."""
        retryable = isinstance(exc, RETRYABLE_ERRORS)
        if not retryable or self.attempts > self.policy.retries:
            cls = (
                PlanTimeoutError if isinstance(exc, httpx.TimeoutException) else PlanConnectionError
            )
            what = f"{self.method} {self.path}"
            tries = f" after {self.attempts} attempts" if self.attempts > 1 else ""
            raise cls(
                f"{what} failed{tries}: {type(exc).__name__}: {exc}",
                attempts=self.attempts,
                request_id=self.request_id,
            ) from exc
        return self._retry(type(exc).__name__, None, None)

    def answered(self, resp: httpx.Response) -> float | None:
        """An answer: None to return it, or the wait before retrying it (a 503)."""
        if resp.status_code in self.retry_statuses and self.attempts <= self.policy.retries:
            ra = parse_retry_after(resp.headers.get("retry-after"))
            return self._retry(str(resp.status_code), resp.status_code, ra)
        return None

    def ms(self) -> tuple[float, float]:
        """(latency of the last attempt, elapsed since the call began), ms."""
        now = time.perf_counter()
        return (now - self.t_attempt) * 1e3, (now - self.t_call) * 1e3
