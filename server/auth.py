"""Bearer tokens and who may see what.

Tokens are random (256 bits), shown once by `foodvol token create`, and stored only as
their SHA-256, so a copy of the database does not leak usable tokens.

    device      creates captures for its own device id; reads the captures it created
    researcher  reads every capture, result and export of its study; registers bowls
    admin       everything
"""

from __future__ import annotations

import hashlib
import secrets
import uuid
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from core.errors import Forbidden, InvalidInput, Unauthorized
from server.db.models import ROLES, ApiToken, Capture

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


def create_token(session: Session, role: str, study_id: str | None = None, device_id: str | None = None) -> str:
    """Store a new token's hash and return the token (the only time it exists in clear)."""
    if role not in ROLES:
        raise InvalidInput(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if role == "device" and not device_id:
        raise InvalidInput("a device token needs --device ID: the device id its captures carry")
    if role == "researcher" and not study_id:
        raise InvalidInput("a researcher token needs --study ID: the study whose data it may read")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    session.add(
        ApiToken(
            id=str(uuid.uuid4()), token_sha256=hash_token(token), role=role, study_id=study_id, device_id=device_id
        )
    )
    session.commit()
    return token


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
    if row is None or row.revoked_at is not None:
        raise Unauthorized("unknown or revoked token: create one with 'foodvol token create'")
    return Principal(token_id=row.id, role=row.role, study_id=row.study_id, device_id=row.device_id)


def principal_of_token_id(session: Session, token_id: str) -> Principal | None:
    """The Principal of a stored token by its row id (a signed web session names it), or None
    when it is unknown or revoked."""
    row = session.get(ApiToken, token_id)
    if row is None or row.revoked_at is not None:
        return None
    return Principal(token_id=row.id, role=row.role, study_id=row.study_id, device_id=row.device_id)


def can_read_capture(principal: Principal, capture: Capture) -> bool:
    if principal.role == "admin":
        return True
    if principal.role == "researcher":
        return capture.study_id is not None and capture.study_id == principal.study_id
    if principal.role == "device":
        return capture.device_id == principal.device_id
    return False


def check_can_create_capture(principal: Principal, device_id: str, study_id: str | None) -> None:
    """Devices post only as themselves and, if their token names a study, only into it."""
    if principal.role == "admin":
        return
    if principal.role != "device":
        raise Forbidden(f"a {principal.role} token cannot post captures: use a device token")
    if device_id != principal.device_id:
        raise Forbidden(
            f"this token belongs to device {principal.device_id!r} and cannot post captures "
            f"for device {device_id!r}: set metadata.device_id to the token's device"
        )
    if principal.study_id is not None and study_id is not None and study_id != principal.study_id:
        raise Forbidden(f"this device token is enrolled in study {principal.study_id!r}, not {study_id!r}")
