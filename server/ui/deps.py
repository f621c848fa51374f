"""Who is signed in to /ui/, and the checks every page and form makes.

UserDep          the signed-in researcher or admin (a page without a valid session
                 redirects to the sign-in page: SignInRequired)
check_csrf()     a form post must carry its session's CSRF token (403 otherwise)
SignerDep        the app's SessionSigner
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated
from urllib.parse import quote

from fastapi import Depends, Request
from fastapi.responses import RedirectResponse

from core.errors import Forbidden
from server.auth import Principal, principal_of_token_id
from server.ui.session import COOKIE, SessionSigner, UiSession, load_key

UI_ROLES = ("researcher", "admin")


class SignInRequired(Exception):
    """No valid session: the page redirects to sign-in, and back afterwards."""

    def __init__(self, next_path: str) -> None:
        super().__init__(next_path)
        self.next_path = next_path


async def sign_in_redirect(request: Request, exc: SignInRequired) -> RedirectResponse:
    # The cookie is left alone: a cross-site request arrives without it, and must not be able
    # to sign the researcher out either.
    return RedirectResponse(f"/ui/signin?next={quote(exc.next_path, safe='/')}", status_code=303)


def get_signer(request: Request) -> SessionSigner:
    state = request.app.state
    signer = getattr(state, "ui_signer", None)
    if signer is None:
        settings = state.settings
        signer = state.ui_signer = SessionSigner(load_key(settings), settings.ui_session_hours * 3600.0)
    return signer


SignerDep = Annotated[SessionSigner, Depends(get_signer)]


@dataclass(frozen=True)
class User:
    principal: Principal
    session: UiSession
    csrf: str

    @property
    def study_id(self) -> str | None:
        return self.principal.study_id


def get_user(request: Request, signer: SignerDep) -> User:
    session = signer.read(request.cookies.get(COOKIE))
    principal = None
    if session is not None:
        with request.app.state.session_factory() as db:
            principal = principal_of_token_id(db, session.token_id)
    if principal is None or principal.role not in UI_ROLES:
        # Only a GET can be resumed after signing in; a form post starts again from the list.
        target = "/ui/"
        if request.method == "GET":
            target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        raise SignInRequired(target)
    return User(principal, session, signer.csrf(session))


UserDep = Annotated[User, Depends(get_user)]


def check_csrf(user: User, submitted: str | None) -> None:
    """Refuse a form post whose CSRF token is not this session's (a page of another site
    cannot read it, so it cannot forge one)."""
    if not submitted or not hmac.compare_digest(submitted, user.csrf):
        raise Forbidden(
            "this form was not sent from a page of this session (its CSRF token is missing or wrong): "
            "reload the page and send it again",
            code="csrf_failed",
        )
