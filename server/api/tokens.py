"""/v1/tokens (admin only): create, list and revoke bearer tokens, as `foodvol token` does."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Depends, Query
from sqlalchemy import select

from server.api.deps import AdminDep, SessionDep, strict_query
from server.api.responses import errors
from server.auth import create_token, hash_token, list_tokens, revoke_token, token_state
from server.db.models import ApiToken, utc
from server.schemas_tokens import TokenCreate, TokenCreated, TokenOut

router = APIRouter(prefix="/v1/tokens", tags=["tokens"], dependencies=[Depends(strict_query)])


def token_out(row: ApiToken) -> dict:
    return {
        "id": row.id,
        "role": row.role,
        "study_id": row.study_id,
        "device_id": row.device_id,
        "created_at": utc(row.created_at),
        "expires_at": utc(row.expires_at),
        "revoked_at": utc(row.revoked_at),
        "state": token_state(row),
    }


@router.post("", status_code=201, response_model=TokenCreated, responses=errors(401, 403, 422, 429))
def create(body: TokenCreate, session: SessionDep, principal: AdminDep):
    """A new token; the response carries it this once."""
    expires_at = None if body.expires_in_s is None else datetime.now(UTC) + timedelta(seconds=body.expires_in_s)
    token = create_token(session, body.role, study_id=body.study_id, device_id=body.device_id, expires_at=expires_at)
    row = session.scalar(select(ApiToken).where(ApiToken.token_sha256 == hash_token(token)))
    return {**token_out(row), "token": token}


@router.get("", response_model=list[TokenOut], responses=errors(401, 403, 422, 429))
def list_(
    session: SessionDep,
    principal: AdminDep,
    include_ended: Annotated[bool, Query(description="also revoked and expired tokens")] = False,
):
    """Every token (never the tokens themselves), newest first."""
    return [token_out(r) for r in list_tokens(session, include_ended=include_ended)]


@router.post("/{id}/revoke", response_model=TokenOut, responses=errors(401, 403, 404, 429))
def revoke(id: str, session: SessionDep, principal: AdminDep):
    """Revoke a token: refused from the next request on."""
    return token_out(revoke_token(session, id))
