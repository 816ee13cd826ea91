"""Stream ownership: who may send frames to, re-announce or end a stream.

A ``hello`` may carry ``"session"``: a string the client chooses once per
stream (a random one: ``new_session()``). The stream is then *owned*: every
later ``frame``, ``hello`` and ``end`` for that stream id must carry the same
session, else it is rejected with ``not_owner`` and the stream is not touched
(no state change, nothing counted against it). A hello without a session
opens an unowned stream, which any peer can feed or end (wire schema v1's
original behaviour, kept for old clients). The VMC receiver owns its streams
with a per-sender session, so a peer on another transport cannot inject into
them. An identical re-sent hello with the same session stays a no-op.
"""

from __future__ import annotations

import secrets

from ..index.errors import ProtocolError
from .limits import MAX_SESSION_LEN


def new_session() -> str:
    """A fresh random session token (22 URL-safe characters, 128 bits)."""
    return secrets.token_urlsafe(16)


def session_of(obj: dict, sid: str | None) -> str | None:
    """The message's ``session`` field (None when absent); bad_schema when it is
    not a string of 1..MAX_SESSION_LEN characters."""
    s = obj.get("session")
    if s is None:
        return None
    if not isinstance(s, str) or not 0 < len(s) <= MAX_SESSION_LEN:
        raise ProtocolError("bad_schema", f"'session' must be a string of 1..{MAX_SESSION_LEN} characters", sid)
    return s


def check_owner(owner: str | None, obj: dict, sid: str, what: str) -> None:
    """Raise ``not_owner`` unless ``obj`` may act on a stream owned by ``owner``
    (None: an unowned stream, anyone may)."""
    if owner is None:
        return
    s = session_of(obj, sid)
    if s != owner:
        why = "carries no session" if s is None else "carries another session"
        raise ProtocolError("not_owner", f"{what} for an owned stream {why}; rejected, the stream is unchanged", sid)


def with_session(msg: dict, session: str | None) -> dict:
    """``msg`` with ``"session"`` set (unchanged when ``session`` is None)."""
    if session is not None:
        msg["session"] = session
    return msg
