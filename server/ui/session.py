"""Signed session cookies and CSRF tokens for /ui/.

The cookie names the token row (its id, not the token) and a random session id, with an
expiry, signed with HMAC-SHA256: the browser never holds the bearer token after sign-in, and
a cookie cannot be forged or extended without the key. Each request re-reads the token row,
so revoking the token ends its sessions.

    SessionSigner(key, lifetime_s)
      .issue(token_id) -> str            the cookie value
      .read(value) -> UiSession | None   None for a forged, malformed or expired cookie
      .csrf(session) -> str              the per-session token every form carries
      .signin_csrf(nonce) -> str         the sign-in form's token (double-submit with a cookie)
    load_key(settings) -> bytes          FOODVOL_UI_SECRET, else the data dir's key file
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import secrets
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from server.settings import Settings

COOKIE = "fv_ui_session"
SIGNIN_COOKIE = "fv_ui_signin"
KEY_FILE = "ui-secret.key"


@dataclass(frozen=True)
class UiSession:
    token_id: str
    session_id: str
    expires_at: float


def _b64(raw: bytes) -> str:
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


class SessionSigner:
    def __init__(self, key: bytes, lifetime_s: float) -> None:
        if len(key) < 32:
            raise ValueError("the session key must be at least 32 bytes")
        self._key = key
        self.lifetime_s = lifetime_s

    def _mac(self, purpose: str, payload: str) -> str:
        return _b64(hmac.new(self._key, f"{purpose}|{payload}".encode(), hashlib.sha256).digest())

    def issue(self, token_id: str, now: float | None = None) -> str:
        now = time.time() if now is None else now
        doc = {"t": token_id, "s": secrets.token_urlsafe(16), "e": round(now + self.lifetime_s)}
        payload = _b64(json.dumps(doc, separators=(",", ":")).encode())
        return f"{payload}.{self._mac('session', payload)}"

    def read(self, value: str | None, now: float | None = None) -> UiSession | None:
        if not value or value.count(".") != 1:
            return None
        payload, mac = value.split(".")
        if not hmac.compare_digest(mac, self._mac("session", payload)):
            return None
        try:
            doc = json.loads(_unb64(payload))
            session = UiSession(str(doc["t"]), str(doc["s"]), float(doc["e"]))
        except (ValueError, KeyError, TypeError):
            return None
        if session.expires_at <= (time.time() if now is None else now):
            return None
        return session

    def csrf(self, session: UiSession) -> str:
        return self._mac("csrf", session.session_id)

    def signin_csrf(self, nonce: str) -> str:
        return self._mac("signin", nonce)


def load_key(settings: Settings) -> bytes:
    """The signing key: FOODVOL_UI_SECRET if set, else a random key made once and kept in the
    data dir (readable by the server's user only), so sessions survive a restart."""
    if settings.ui_secret:
        return settings.ui_secret.encode()
    path = Path(settings.data_dir) / KEY_FILE
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        # Written whole under a temporary name, then linked into place: a server process
        # starting beside this one sees no file or the whole key, never an empty one.
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".ui-secret-")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_urlsafe(48))
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, path)
            except FileExistsError:  # another process made it first: theirs is the key
                pass
        finally:
            os.unlink(tmp)
    return path.read_text().strip().encode()
