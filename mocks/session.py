"""The Python core's session and security state (SPEC §5.1, §6), and the refusal it raises.

Every service of :mod:`mocks.uds` and :mod:`mocks.memory_services` is a flat list of
checks; each check that fails raises :class:`Refuse` with its NRC, and the server turns
it into ``7F <sid> <nrc>``. The state here is what those checks read: the session, the
unlock, the pending seed, the key attempts and their lockout (which survive a session
change and a reset, SPEC §6), and the host timers (S3, the boot's busy window).
"""

from __future__ import annotations

from firmware_protocol.services import (
    LOCKOUT_S,
    MAX_KEY_ATTEMPTS,
    NRC,
    S3_MS,
    Session,
)

__all__ = ["S3_S", "Refuse", "SessionState", "need_len", "need_min"]

S3_S = S3_MS / 1000.0


class Refuse(Exception):
    """Internal to the Python core: abort a service with one NRC."""

    def __init__(self, nrc: NRC) -> None:
        super().__init__(nrc.name)
        self.nrc = nrc


def need_len(req: bytes, n: int) -> None:
    if len(req) != n:
        raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)


def need_min(req: bytes, n: int) -> None:
    if len(req) < n:
        raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)


class SessionState:
    """Session, unlock, seed, key attempts and lockout; the host's last request."""

    def __init__(self) -> None:
        # security state that survives a session change and a reset (SPEC §6)
        self.attempts = 0
        self.lockout_until: float | None = None
        self.host_seen: float | None = None  # real time of the last UDS request, any boot
        self.boot(0.0)

    def boot(self, now: float) -> None:
        """After power-on or reset: default session, locked; a lockout in force stays."""
        self.session = Session.DEFAULT
        self.unlocked = False
        self.seed: bytes | None = None
        self.staged: bytes | None = None
        self.last_request = now
        self.busy_until: float | None = None
        if self.attempts >= MAX_KEY_ATTEMPTS:
            # A reset must not be a way around the lockout (SPEC §6).
            self.lockout_until = now + LOCKOUT_S
        else:
            self.attempts = 0
            self.lockout_until = None

    def enter(self, session: Session) -> None:
        """Entering a session (even the current one) re-locks and discards the staged
        record: the staging was authorised by an unlock that no longer exists."""
        self.session = session
        self.unlocked = False
        self.seed = None
        self.staged = None

    def expired(self, now: float) -> bool:
        """Apply the timers that ran out since the last request (lockout); True when S3
        ran out on an extended session (the caller then enters the default one)."""
        if self.lockout_until is not None and now >= self.lockout_until:
            self.lockout_until = None
            self.attempts = 0
        return self.session is Session.EXTENDED and now - self.last_request > S3_S

    def s3_over(self, t: float | None) -> bool:
        """An extended session past S3 is over whether or not a request came to end it."""
        return t is not None and t - self.last_request > S3_S

    def key_failed(self, now: float) -> NRC:
        """One wrong key: the NRC to answer (the last allowed one starts the lockout)."""
        self.attempts += 1
        if self.attempts >= MAX_KEY_ATTEMPTS:
            self.lockout_until = now + LOCKOUT_S
            return NRC.EXCEEDED_NUMBER_OF_ATTEMPTS
        return NRC.INVALID_KEY

    def need_extended(self) -> None:
        if self.session is not Session.EXTENDED:
            raise Refuse(NRC.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)

    def need_unlocked(self) -> None:
        if not self.unlocked:
            raise Refuse(NRC.SECURITY_ACCESS_DENIED)
