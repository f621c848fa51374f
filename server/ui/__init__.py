"""The researchers' web page at /ui/: captures to review and correct, meals, intake per day
and the exports, server-rendered (Jinja2) with a little vanilla JavaScript, signed in with a
researcher or admin token (docs/UI.md).

    mount(app)   add the pages, their static files and the sign-in redirect to an app
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from server.ui.deps import SignInRequired, sign_in_redirect
from server.ui.routes import router

STATIC_DIR = Path(__file__).parent / "static"


def mount(app: FastAPI) -> None:
    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=STATIC_DIR), name="ui-static")
    app.add_exception_handler(SignInRequired, sign_in_redirect)
