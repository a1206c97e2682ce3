"""Who may move the robot: the control token and the single-holder control lease.

- The **token** guards every motion and recording command (REST: ``Authorization: Bearer``;
  viser: the Token field). Read-only endpoints and the emergency stop need none: anybody who
  can see the console must be able to stop the robot.
- The **lease** makes one client the controller at a time. A client acquires it with the token
  and sends its id (REST: ``X-Lease``) with each motion command; every such request and every
  heartbeat renews it. The lease is the client instance's, not its name's: only the id renews
  it. It lapses after ``timeout_s`` of silence, and an operator may take it
  over deliberately (``force``), e.g. from a crashed script.
- The **teleop watchdog** asks :meth:`ControlLeases.silent_for`: how long the holder has been
  silent, counting a request still being served (a blocking ``wait`` call) as not silent.
"""
from __future__ import annotations

import hmac
import secrets
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

from .errors import Conflict, Forbidden, LeaseRequired, Unauthorized


def check_token(expected: str, given: str | None) -> None:
    """Raise Unauthorized/Forbidden unless ``given`` equals ``expected`` (constant time)."""
    if not given:
        raise Unauthorized("this command needs the console token: send 'Authorization: Bearer <token>' "
                           "(the token is printed when the console starts, or set ULTRAHIT_TOKEN)")
    if not hmac.compare_digest(expected.encode(), given.strip().encode()):
        raise Forbidden("wrong console token")


@dataclass
class Lease:
    """The current control lease."""

    lease_id: str
    holder: str
    acquired_at: float
    last_seen: float
    in_flight: int = 0

    def public(self, now: float, timeout_s: float) -> dict:
        """What read-only clients may see (never the lease id)."""
        return {"holder": self.holder, "held_for_s": round(now - self.acquired_at, 1),
                "silent_for_s": round(0.0 if self.in_flight else now - self.last_seen, 2),
                "expires_in_s": round(max(0.0, timeout_s - (now - self.last_seen)), 1)}


class ControlLeases:
    """One control lease at a time; thread-safe."""

    def __init__(self, timeout_s: float = 10.0, clock: Callable[[], float] = time.monotonic):
        self.timeout_s = float(timeout_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._lease: Lease | None = None

    def _valid(self, now: float) -> Lease | None:
        lease = self._lease
        if lease is not None and not lease.in_flight and now - lease.last_seen > self.timeout_s:
            self._lease = None  # lapsed
            return None
        return lease

    def acquire(self, holder: str, force: bool = False, lease_id: str | None = None) -> Lease:
        """Become the controller. Conflict if a live lease exists and is not forced.

        The lease belongs to a client *instance*, not to a name: re-acquiring renews the
        lease (same id) only for the client that shows its id (``lease_id``); a second tab
        with the same operator name is another client and needs ``force``."""
        holder = (holder or "").strip()[:64]
        if not holder:
            raise Conflict("say who you are: a non-empty client name is needed to take control")
        with self._lock:
            now = self._clock()
            cur = self._valid(now)
            if cur is not None and isinstance(lease_id, str) and lease_id and hmac.compare_digest(
                    cur.lease_id.encode(), lease_id.strip().encode()):
                cur.last_seen = now
                cur.holder = holder
                return cur
            if cur is not None and not force:
                raise Conflict(f"'{cur.holder}' has control (silent for {now - cur.last_seen:.1f} s, lapses after "
                               f"{self.timeout_s:.0f} s); wait, or take over deliberately with force=true")
            self._lease = Lease(secrets.token_urlsafe(12), holder, now, now)
            return self._lease

    def check(self, lease_id: str | None) -> Lease:
        """The live lease if ``lease_id`` is it (renewing it); else LeaseRequired/Conflict."""
        if not isinstance(lease_id, str) or not lease_id.strip():
            raise LeaseRequired("motion commands need the control lease: POST /api/control/acquire, then send "
                                "its id as the 'X-Lease' header")
        with self._lock:
            now = self._clock()
            cur = self._valid(now)
            if cur is None:
                raise Conflict("your control lease has lapsed (no heartbeat); acquire control again")
            if not hmac.compare_digest(cur.lease_id.encode(), lease_id.strip().encode()):
                raise Conflict(f"'{cur.holder}' has control now; your lease is no longer valid")
            cur.last_seen = now
            return cur

    def renew(self, lease_id: str | None) -> Lease:
        """Heartbeat."""
        return self.check(lease_id)

    def release(self, lease_id: str | None) -> None:
        with self._lock:
            if self._lease is not None and isinstance(lease_id, str) and lease_id and hmac.compare_digest(
                    self._lease.lease_id.encode(), lease_id.strip().encode()):
                self._lease = None

    def revoke(self) -> None:
        """Drop whatever lease there is (console shutdown)."""
        with self._lock:
            self._lease = None

    @contextmanager
    def serving(self, lease: Lease) -> Iterator[None]:
        """Mark a request of the holder as in flight: a client blocked on us is not silent."""
        with self._lock:
            lease.in_flight += 1
        try:
            yield
        finally:
            with self._lock:
                lease.in_flight -= 1
                lease.last_seen = self._clock()

    def current(self) -> Lease | None:
        with self._lock:
            return self._valid(self._clock())

    def holder(self) -> str | None:
        cur = self.current()
        return cur.holder if cur else None

    def silent_for(self) -> float | None:
        """Seconds since the holder was last heard (0 while it has a request in flight);
        None when nobody holds control."""
        with self._lock:
            now = self._clock()
            cur = self._valid(now)
            if cur is None:
                return None
            return 0.0 if cur.in_flight else now - cur.last_seen

    def public(self) -> dict | None:
        with self._lock:
            now = self._clock()
            cur = self._valid(now)
            return cur.public(now, self.timeout_s) if cur else None
