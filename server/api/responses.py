"""OpenAPI response declarations shared by the routers."""

from __future__ import annotations

from server.schemas import ErrorBody

_DESCRIPTIONS = {
    400: "malformed request",
    401: "missing or unknown token",
    403: "the token may not do this",
    404: "no such object",
    409: "conflicting state",
    413: "body or image too large",
    415: "unsupported media type",
    422: "invalid or inconsistent input",
    429: "too many failed authentications from this client (see Retry-After)",
    501: "not available in this build",
}

PNG_RESPONSE = {
    200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}, "description": "PNG image"}
}


def errors(*codes: int) -> dict:
    """`responses=` entries for error status codes, all with the ErrorBody schema."""
    return {c: {"model": ErrorBody, "description": _DESCRIPTIONS.get(c, "error")} for c in codes}
