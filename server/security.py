"""Bearer-token authentication and the single control lease.

Everyone may watch; commands need the token, and motion commands also the
current, fresh lease (``X-Lease`` header), like Spot's lease: one controlling
operator at a time, kept alive by heartbeats, taken over only explicitly.
"""

from __future__ import annotations

import secrets
import threading
import time
import uuid
from dataclasses import dataclass


class AuthError(Exception):
    """Missing or wrong token (HTTP 401, with a ``WWW-Authenticate: Bearer`` challenge).

    Attributes:
        challenge: The ``WWW-Authenticate`` value (RFC 6750: ``error="invalid_token"``
            when a token came and was wrong).
    """

    def __init__(self, message: str, *, wrong: bool = False) -> None:
        super().__init__(message)
        self.challenge = 'Bearer realm="roboship"' + (', error="invalid_token"' if wrong else "")


class LeaseError(Exception):
    """No lease, someone else's, or an expired one (HTTP 409)."""


@dataclass(frozen=True)
class Lease:
    """The control lease.

    Attributes:
        lease_id: Opaque id the holder sends as ``X-Lease``.
        holder: Who holds it (shown to the others).
        expires_at: ``time.monotonic()`` when it goes stale.
    """

    lease_id: str
    holder: str
    expires_at: float


class Gatekeeper:
    """Checks tokens and owns the lease (thread-safe: the API runs in a thread pool).

    Args:
        token: The bearer token of this console.
        lease_ttl_s: A lease goes stale this long after its last heartbeat [s].
    """

    def __init__(self, token: str, lease_ttl_s: float) -> None:
        self._token = token
        self._ttl = lease_ttl_s
        self._lock = threading.Lock()
        self._lease: Lease | None = None
        self.log: list[str] = []

    def check_token(self, authorization: str | None) -> None:
        """Raise :class:`AuthError` unless ``Authorization: Bearer <token>`` is right."""
        if not authorization or not authorization.startswith("Bearer "):
            self.check_bearer(None)
        else:
            self.check_bearer(authorization[7:].strip())

    def check_bearer(self, token: str | None) -> None:
        """Raise :class:`AuthError` unless ``token`` (the bearer credentials, ``None`` if
        the request sent none) is this console's token."""
        if not token:
            raise AuthError("this command needs the console token: 'Authorization: Bearer …'")
        if not secrets.compare_digest(token.encode("utf-8", "surrogatepass"), self._token.encode()):
            raise AuthError("wrong token", wrong=True)

    def token_ok(self, token: str | None) -> bool:
        """Whether a token (e.g. a WebSocket query parameter) is right."""
        return token is not None and secrets.compare_digest(token, self._token)

    def current(self) -> Lease | None:
        """The lease if it is fresh."""
        with self._lock:
            lease = self._lease
            if lease is not None and lease.expires_at < time.monotonic():
                return None
            return lease

    def acquire(self, holder: str) -> Lease:
        """Take the lease if nobody holds a fresh one."""
        with self._lock:
            now = time.monotonic()
            if self._lease is not None and self._lease.expires_at >= now:
                raise LeaseError(
                    f"the arm is controlled by {self._lease.holder!r}; wait for its lease "
                    "to be released or expire, or take it over explicitly (POST /api/lease/take)"
                )
            self._lease = Lease(
                lease_id=uuid.uuid4().hex, holder=holder, expires_at=now + self._ttl
            )
            self.log.append(f"{holder} acquired the lease")
            return self._lease

    def take(self, holder: str) -> Lease:
        """Take the lease over from whoever holds it (logged; the old id stops working)."""
        with self._lock:
            old = self._lease.holder if self._lease is not None else None
            self._lease = Lease(
                lease_id=uuid.uuid4().hex, holder=holder, expires_at=time.monotonic() + self._ttl
            )
            self.log.append(f"{holder} took the lease over from {old}")
            return self._lease

    def heartbeat(self, lease_id: str | None) -> Lease:
        """Renew the lease; the holder must send it well within the TTL."""
        with self._lock:
            lease = self._check(lease_id)
            self._lease = Lease(
                lease_id=lease.lease_id,
                holder=lease.holder,
                expires_at=time.monotonic() + self._ttl,
            )
            return self._lease

    def release(self, lease_id: str | None) -> None:
        """Give the lease back."""
        with self._lock:
            self._check(lease_id)
            self.log.append(f"{self._lease.holder if self._lease else '?'} released the lease")
            self._lease = None

    def require(self, lease_id: str | None) -> Lease:
        """Raise :class:`LeaseError` unless ``lease_id`` is the current, fresh lease."""
        with self._lock:
            return self._check(lease_id)

    def _check(self, lease_id: str | None) -> Lease:
        lease = self._lease
        if not lease_id:
            raise LeaseError(
                "this command needs the control lease: POST /api/lease, then send "
                "its id as the 'X-Lease' header"
            )
        if lease is None or not secrets.compare_digest(lease_id, lease.lease_id):
            raise LeaseError("this lease is not the current one (taken over or released)")
        if lease.expires_at < time.monotonic():
            raise LeaseError("the lease expired: heartbeats stopped; acquire it again")
        return lease
