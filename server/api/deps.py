"""Dependency aliases for the routers: a handler's signature reads as a sentence, and tests
swap any of them with `app.dependency_overrides`.

    SessionDep      a SQLAlchemy Session for this request
    SessionFactoryDep  the session factory, for work that opens its own sessions
    PrincipalDep    the authenticated caller (role, study_id, device_id); 401 without a token
    require_role()  a dependency that also checks the role (403 otherwise)
    SettingsDep, BlobsDep, ProcessorDep, FoodRepositoryDep, QueueDep: the shared resources of the lifespan
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session, sessionmaker

from core.errors import Forbidden, InvalidInput, Unauthorized
from server.auth import Principal, authenticate
from server.blobs import BlobStore
from server.processing import Processor
from server.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="a token from 'foodvol token create'")


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.session_factory() as session:
        yield session


def get_session_factory(request: Request) -> sessionmaker[Session]:
    return request.app.state.session_factory


def get_blobs(request: Request) -> BlobStore:
    return request.app.state.blobs


def get_processor(request: Request) -> Processor:
    return request.app.state.processor


def get_queue(request: Request) -> Any:
    """The job queue (server.queue.CaptureQueue), or None: processing in process."""
    return request.app.state.queue


def get_food_repository(request: Request) -> Any:
    return request.app.state.food_repository


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
SessionDep = Annotated[Session, Depends(get_session)]
SessionFactoryDep = Annotated[sessionmaker[Session], Depends(get_session_factory)]
BlobsDep = Annotated[BlobStore, Depends(get_blobs)]
ProcessorDep = Annotated[Processor, Depends(get_processor)]
FoodRepositoryDep = Annotated[Any, Depends(get_food_repository)]
QueueDep = Annotated[Any, Depends(get_queue)]


def get_principal(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Principal:
    authorization = request.headers.get("authorization")
    throttle = request.app.state.auth_throttle
    client = request.client.host if request.client else "unknown"
    try:
        with request.app.state.session_factory() as session:
            return authenticate(session, authorization)
    except Unauthorized:
        # Only refusals are slowed: a valid token always gets through, so clients sharing an
        # address (a proxy, NAT) cannot lock each other out by sending wrong ones.
        throttle.check(client)
        if authorization:  # a token was presented and refused: a guess, or a revoked/expired one
            throttle.failed(client)
        raise


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def require_role(*roles: str):
    """A dependency that returns the Principal if its role is one of `roles` (403 otherwise).

    Use as `principal: Annotated[Principal, Depends(require_role("researcher", "admin"))]`.
    """

    def dependency(principal: PrincipalDep) -> Principal:
        if principal.role not in roles:
            raise Forbidden(f"this route needs a {' or '.join(roles)} token; yours is a {principal.role} token")
        return principal

    return dependency


def strict_query(request: Request) -> None:
    """Refuse unknown query parameters and parameters given more than once.

    FastAPI would ignore a misspelt filter (`studyid=`) and keep the last of repeated ones, so a
    researcher's export could silently include more than they asked for.
    """
    route = request.scope.get("route")
    allowed: set[str] = set()
    pending = [route.dependant] if route is not None else []
    while pending:  # the route's own query parameters and those of its dependencies
        dependant = pending.pop()
        allowed |= {p.alias for p in dependant.query_params}
        pending.extend(dependant.dependencies)
    seen: dict[str, int] = {}
    for key, _ in request.query_params.multi_items():
        seen[key] = seen.get(key, 0) + 1
    unknown = sorted(k for k in seen if k not in allowed)
    if unknown:
        raise InvalidInput(
            f"unknown query parameter(s) {', '.join(unknown)}: this route takes {', '.join(sorted(allowed)) or 'none'}",
            code="invalid_input",
        )
    repeated = sorted(k for k, n in seen.items() if n > 1)
    if repeated:
        raise InvalidInput(
            f"query parameter(s) {', '.join(repeated)} given more than once: give each once", code="invalid_input"
        )


ResearcherDep = Annotated[Principal, Depends(require_role("researcher", "admin"))]
AdminDep = Annotated[Principal, Depends(require_role("admin"))]
