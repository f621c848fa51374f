"""Bearer tokens and who may see what.

Tokens are random (256 bits), shown once by `foodvol token create`, and stored only as
their SHA-256, so a copy of the database does not leak usable tokens. A token may carry an
expiry; a revoked or expired one is refused at once (every request looks the token up).

    device      bound to one study and one device id: creates captures of that device in that
                study; reads the captures of that (study, device) pair, never those another
                study's token of the same device id created
    researcher  reads every capture, result and export of its study; registers bowls
    admin       everything; posts captures only with an explicit study_id
"""

from __future__ import annotations

import hashlib
import secrets
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from core.errors import Forbidden, InvalidInput, NotFound, Unauthorized
from server.db.models import ROLES, ApiToken, Capture, utc

TOKEN_PREFIX = "fv_"


@dataclass(frozen=True)
class Principal:
    """The caller, as its token says."""

    token_id: str
    role: str
    study_id: str | None = None
    device_id: str | None = None


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def create_token(
    session: Session,
    role: str,
    study_id: str | None = None,
    device_id: str | None = None,
    expires_at: datetime | None = None,
) -> str:
    """Store a new token's hash and return the token (the only time it exists in clear).
    expires_at : when it stops working (None: when revoked)."""
    if role not in ROLES:
        raise InvalidInput(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if role == "device" and not (device_id and study_id):
        raise InvalidInput(
            "a device token needs --device ID and --study ID: the device id its captures carry and the one "
            "study they belong to (a phone enrolled in two studies gets two tokens)"
        )
    if role == "researcher" and not study_id:
        raise InvalidInput("a researcher token needs --study ID: the study whose data it may read")
    if expires_at is not None and utc(expires_at) <= datetime.now(UTC):
        raise InvalidInput(f"the expiry {utc(expires_at).isoformat()} is in the past: give a future time")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    session.add(
        ApiToken(
            id=str(uuid.uuid4()),
            token_sha256=hash_token(token),
            role=role,
            study_id=study_id,
            device_id=device_id,
            expires_at=utc(expires_at),
        )
    )
    session.commit()
    return token


def list_tokens(session: Session, *, include_ended: bool = False) -> list[ApiToken]:
    """Every token, newest first; without include_ended only those that still work."""
    rows = session.scalars(select(ApiToken).order_by(ApiToken.created_at.desc(), ApiToken.id)).all()
    return [r for r in rows if include_ended or token_state(r) == "active"]


def token_state(row: ApiToken, now: datetime | None = None) -> str:
    """active | revoked | expired."""
    if row.revoked_at is not None:
        return "revoked"
    if row.expires_at is not None and utc(row.expires_at) <= (now or datetime.now(UTC)):
        return "expired"
    return "active"


def revoke_token(session: Session, token_id: str) -> ApiToken:
    """Revoke a token by its id (as `foodvol token list` shows it); refused from the next request on."""
    row = session.get(ApiToken, token_id) if len(token_id) <= 36 else None
    if row is None:
        raise NotFound(f"no token with id {token_id!r}: see 'foodvol token list' or GET /v1/tokens")
    if row.revoked_at is None:
        row.revoked_at = datetime.now(UTC)
        session.commit()
    return row


def authenticate(session: Session, authorization: str | None) -> Principal:
    """The Principal of an `Authorization: Bearer <token>` header, or Unauthorized."""
    if not authorization:
        raise Unauthorized(
            "missing Authorization header: send 'Authorization: Bearer <token>' "
            "with a token from 'foodvol token create'"
        )
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise Unauthorized("the Authorization header must read 'Bearer <token>'")
    row = session.scalars(select(ApiToken).where(ApiToken.token_sha256 == hash_token(token))).first()
    state = "unknown" if row is None else token_state(row)
    if state != "active":
        raise Unauthorized(f"{state} token: create a new one with 'foodvol token create'")
    if row.role == "device" and not row.study_id:
        raise Unauthorized(
            "this device token is bound to no study (it predates study-bound tokens): create a new one with "
            "'foodvol token create --role device --device ID --study ID'"
        )
    return Principal(token_id=row.id, role=row.role, study_id=row.study_id, device_id=row.device_id)


def principal_of_token_id(session: Session, token_id: str) -> Principal | None:
    """The Principal of a stored token by its row id (a signed web session names it), or None
    when it is unknown, revoked or expired."""
    row = session.get(ApiToken, token_id)
    if row is None or token_state(row) != "active":
        return None
    return Principal(token_id=row.id, role=row.role, study_id=row.study_id, device_id=row.device_id)


def read_study(principal: Principal, study_id: str | None) -> str | None:
    """The study a read is limited to: a researcher's or device's own (Forbidden for another;
    a device also reads only its own device's), an admin's filter (None: every study)."""
    if principal.role in ("researcher", "device"):
        if study_id is not None and study_id != principal.study_id:
            raise Forbidden(f"this {principal.role} token reads study {principal.study_id!r} only, not {study_id!r}")
        return principal.study_id
    return study_id


def registry_study(principal: Principal, study_id: str | None, what: str) -> str | None:
    """The study a registry entry (a bowl, a stereo calibration) joins: a researcher's own
    (Forbidden for another), an admin's choice (None: shared by every study)."""
    if principal.role == "admin":
        return study_id
    if study_id is not None and study_id != principal.study_id:
        raise Forbidden(
            f"this researcher token belongs to study {principal.study_id!r} and cannot register {what} in "
            f"study {study_id!r}: leave study_id out (it joins your study) or use an admin token"
        )
    return principal.study_id


def can_read_registry(principal: Principal, study_id: str | None) -> bool:
    """A registry entry of study_id is read within its study; one of no study by everyone."""
    if principal.role == "admin" or study_id is None:
        return True
    return principal.study_id is not None and principal.study_id == study_id


def can_read_capture(principal: Principal, capture: Capture) -> bool:
    if principal.role == "admin":
        return True
    if principal.role == "researcher":
        return capture.study_id is not None and capture.study_id == principal.study_id
    if principal.role == "device":
        return (
            principal.study_id is not None
            and capture.study_id == principal.study_id
            and capture.device_id == principal.device_id
        )
    return False


def capture_study(principal: Principal, device_id: str, study_id: str | None) -> str:
    """The study a new capture belongs to, or Forbidden: a device posts only as itself and
    only into its token's study; an admin names the study."""
    if principal.role == "admin":
        if study_id is None:
            raise InvalidInput(
                "metadata.study_id is required when an admin token posts a capture: a capture without a "
                "study is visible to no researcher",
                code="missing_study",
            )
        return study_id
    if principal.role != "device":
        raise Forbidden(f"a {principal.role} token cannot post captures: use a device token")
    if device_id != principal.device_id:
        raise Forbidden(
            f"this token belongs to device {principal.device_id!r} and cannot post captures "
            f"for device {device_id!r}: set metadata.device_id to the token's device"
        )
    if principal.study_id is None:
        raise Forbidden(
            "this device token is bound to no study (it predates study-bound tokens): create a new one with "
            "'foodvol token create --role device --device ID --study ID'"
        )
    if study_id is not None and study_id != principal.study_id:
        raise Forbidden(
            f"this device token is enrolled in study {principal.study_id!r}, not {study_id!r}: set "
            "metadata.study_id to the token's study (or leave it out), or use that study's token"
        )
    return principal.study_id
