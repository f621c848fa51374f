"""Schemas of /v1/tokens (admin): create, list and revoke bearer tokens."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from core.metadata import Text


class TokenCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    role: Literal["device", "researcher", "admin"]
    study_id: Text | None = Field(
        default=None, min_length=1, max_length=128, description="required for device and researcher tokens"
    )
    device_id: Text | None = Field(default=None, min_length=1, max_length=128, description="required for device tokens")
    expires_in_s: int | None = Field(
        default=None,
        gt=0,
        le=10 * 366 * 86400,
        description="seconds until the token stops working; none: until revoked",
    )


class TokenOut(BaseModel):
    id: str
    role: str
    study_id: str | None
    device_id: str | None
    created_at: dt.datetime
    expires_at: dt.datetime | None
    revoked_at: dt.datetime | None
    state: Literal["active", "revoked", "expired"]


class TokenCreated(TokenOut):
    token: str = Field(description="the bearer token; shown this once, only its hash is stored")
