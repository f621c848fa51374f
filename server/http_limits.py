"""Limits on how a client talks HTTP, below the routes:

    HeaderTimeoutH11        uvicorn's h11 protocol with a deadline for the request headers: a
                            connection that has not sent a whole request head within
                            header_timeout_s is closed (uvicorn alone waits for ever)
    ReadDeadlineMiddleware  the body must arrive within body_timeout_s, with no pause longer
                            than idle_timeout_s, else 408 and the connection is closed
    PrintableUrlMiddleware  422 for control characters in the path or query (a NUL reaches
                            PostgreSQL as an error, and logs as garbage)

so a slow or stalled client holds neither a connection nor a worker slot for long.
"""

from __future__ import annotations

import asyncio
import time
from urllib.parse import unquote

from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from core.metadata import control_char_at


class HeaderTimeoutH11(H11Protocol):
    """Closes a connection whose request head does not arrive within header_timeout_s (from
    the connection's start, or from the end of the previous response)."""

    header_timeout_s = 10.0

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._header_deadline = None
        self._arm_header_deadline()

    def _arm_header_deadline(self) -> None:
        self._cancel_header_deadline()
        self._header_deadline = self.loop.call_later(self.header_timeout_s, self._header_deadline_passed)

    def _cancel_header_deadline(self) -> None:
        if getattr(self, "_header_deadline", None) is not None:
            self._header_deadline.cancel()
            self._header_deadline = None

    def _header_deadline_passed(self) -> None:
        self._header_deadline = None
        if not self.transport.is_closing():
            self.logger.info("closing a connection that sent no complete request head in %.0f s", self.header_timeout_s)
            self.transport.close()

    def handle_events(self) -> None:
        cycle = self.cycle
        super().handle_events()
        if self.cycle is not cycle:  # a request head arrived: its body has its own deadline
            self._cancel_header_deadline()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_header_deadline()

    def connection_lost(self, exc) -> None:
        self._cancel_header_deadline()
        super().connection_lost(exc)


def h11_with_header_timeout(seconds: float) -> type[HeaderTimeoutH11]:
    """The protocol class to give uvicorn (`http=`), with this header deadline."""
    return type("HeaderTimeoutH11", (HeaderTimeoutH11,), {"header_timeout_s": float(seconds)})


class RequestTimeout(HTTPException):
    """Raised from inside receive(); the app's HTTPException handler answers it (408)."""


class ReadDeadlineMiddleware:
    def __init__(self, app: ASGIApp, body_timeout_s: float, idle_timeout_s: float) -> None:
        self.app = app
        self.body_timeout_s = body_timeout_s
        self.idle_timeout_s = idle_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        deadline = time.monotonic() + self.body_timeout_s
        body_done = False

        async def deadline_receive() -> Message:
            nonlocal body_done
            if body_done:  # after the body, receive() only waits for a disconnect
                return await receive()
            wait = min(self.idle_timeout_s, deadline - time.monotonic())
            try:
                message = await asyncio.wait_for(receive(), timeout=max(wait, 0.0))
            except TimeoutError:
                raise RequestTimeout(
                    408,
                    f"the request body did not arrive in time (at most {self.body_timeout_s:g} s in all, pauses of "
                    f"at most {self.idle_timeout_s:g} s): retry on a better connection",
                    headers={"Connection": "close"},
                ) from None
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        await self.app(scope, deadline_receive, send)


class PrintableUrlMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            for where, text in (
                ("path", scope.get("path", "")),
                ("query", unquote(scope.get("query_string", b"").decode("latin-1"), errors="replace")),
            ):
                at = control_char_at(text)
                if at is not None:
                    response = JSONResponse(
                        {
                            "error": {
                                "code": "invalid_input",
                                "message": f"the request {where} holds the control character U+{ord(text[at]):04X}: "
                                "ids and query values are printable text",
                            }
                        },
                        status_code=422,
                    )
                    await response(scope, receive, send)
                    return
        await self.app(scope, receive, send)
