"""The pages of /ui/. Each handler checks the session, calls the same domain functions as the
API (or the API's own handler, for pictures and exports) and renders a template; errors
become an HTML page with the API's message. None of these routes is in the OpenAPI document:
they are pages, not the contract.
"""

from __future__ import annotations

import functools
import secrets
from datetime import date, datetime, time, timedelta
from pathlib import Path
from typing import Annotated
from urllib.parse import urlencode

from fastapi import APIRouter, Form, Query, Request, Response
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates
from pydantic import ValidationError

from core.errors import (
    Conflict,
    FoodvolError,
    Forbidden,
    InvalidInput,
    NotFound,
    NotImplementedYet,
    TooManyRequests,
    Unauthorized,
)
from server.api import captures as captures_api
from server.api import exports as exports_api
from server.api import results as results_api
from server.api.deps import BlobsDep, FoodRepositoryDep, ProcessorDep, SessionDep, SessionFactoryDep, SettingsDep
from server.auth import authenticate, can_read_capture
from server.corrections import history, post_correction
from server.db.models import Capture
from server.intake import IntakeQuery, intake
from server.meals import build_meal, meal_captures, zone
from server.schemas_intake import CorrectionIn
from server.settings import Settings
from server.ui import format as fmt
from server.ui.attention import flags
from server.ui.deps import UI_ROLES, SignerDep, User, UserDep, check_csrf
from server.ui.images import THUMB_WIDTH, depth_picture, jpeg
from server.ui.listing import ATTENTION, STATUSES, CaptureFilters, list_captures, participants
from server.ui.plots import intake_svg
from server.ui.session import COOKIE, SIGNIN_COOKIE
from server.views import capture_out

router = APIRouter(prefix="/ui", include_in_schema=False)
templates = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))
templates.env.filters.update(quantity=fmt.quantity, number=fmt.number, iso=fmt.iso)

CORRECTION_KINDS = {
    "food": "The food is wrong",
    "volume": "The volume is wrong",
    "mass": "I weighed it",
    "not_food": "It is not food",
    "revert": "Undo the corrections (back to the estimate)",
}
EXPORTS = ("results.csv", "results.parquet", "intake.parquet", "intake.fhir.json")


def _zone(settings: Settings):
    return zone(settings.study_timezone)


def page(request: Request, name: str, user: User | None, status_code: int = 200, **context) -> HTMLResponse:
    settings: Settings = request.app.state.settings
    tz = _zone(settings)
    context.update(
        request=request,
        user=user,
        time_zone=settings.study_timezone,
        local=lambda dt: fmt.local_time(dt, tz),
    )
    response = templates.TemplateResponse(request, name, context, status_code=status_code)
    response.headers["Cache-Control"] = "no-store"
    return response


def html_errors(handler):
    """A domain error answers an HTML page with the API's status and message."""

    @functools.wraps(handler)
    def wrapper(*args, **kwargs):
        try:
            return handler(*args, **kwargs)
        except FoodvolError as exc:
            request: Request = kwargs["request"]
            user = kwargs.get("user")
            return page(request, "error.html", user, status_code=exc.http_status, error=exc)

    return wrapper


def _readable(session, user: User, capture_pk: str) -> Capture:
    capture = session.get(Capture, capture_pk)
    if capture is None:
        raise NotFound(f"no capture with id {capture_pk!r}")
    if not can_read_capture(user.principal, capture):
        raise Forbidden("this capture belongs to another study")
    return capture


def _study_q(user: User, study_id: str | None) -> str | None:
    """Researchers are held to their study; an admin may name one."""
    return user.study_id if user.principal.role == "researcher" else (study_id or None)


# ----------------------------------------------------------------------------- sign-in


@router.get("", response_class=RedirectResponse)
@router.get("/", response_class=RedirectResponse)
def home() -> RedirectResponse:
    return RedirectResponse("/ui/captures", status_code=303)


def _safe_next(next_path: str | None) -> str:
    # Only a path of this site: never an absolute or scheme-relative URL (an open redirect).
    if not next_path or not next_path.startswith("/ui") or next_path.startswith("//"):
        return "/ui/captures"
    return next_path


def _signin_page(request: Request, signer, next_path: str, error: str | None = None, status_code: int = 200):
    nonce = secrets.token_urlsafe(16)
    response = page(
        request,
        "signin.html",
        None,
        status_code=status_code,
        csrf=signer.signin_csrf(nonce),
        next_path=_safe_next(next_path),
        error=error,
    )
    secure = request.url.scheme == "https"
    response.set_cookie(SIGNIN_COOKIE, nonce, httponly=True, samesite="strict", secure=secure, path="/ui", max_age=3600)
    return response


@router.get("/signin", response_class=HTMLResponse)
def signin_form(request: Request, signer: SignerDep, next: str | None = None):
    return _signin_page(request, signer, next)


@router.post("/signin", response_class=HTMLResponse)
def signin(
    request: Request,
    signer: SignerDep,
    session: SessionDep,
    token: Annotated[str, Form(max_length=200)] = "",
    csrf: Annotated[str, Form(max_length=200)] = "",
    next: Annotated[str, Form(max_length=2000)] = "/ui/captures",
):
    nonce = request.cookies.get(SIGNIN_COOKIE)
    if not nonce or not secrets.compare_digest(csrf, signer.signin_csrf(nonce)):
        return _signin_page(request, signer, next, "The sign-in form had expired: sign in again.", 403)
    throttle = request.app.state.auth_throttle
    client = request.client.host if request.client else "unknown"
    try:
        principal = authenticate(session, f"Bearer {token.strip()}")
    except Unauthorized as exc:
        try:  # the API's limit on refused tokens: guesses here are slowed too
            throttle.check(client)
        except TooManyRequests as slow:
            return _signin_page(request, signer, next, f"Too many refused tokens: {slow.message}", 429)
        throttle.failed(client)
        return _signin_page(request, signer, next, f"That token was refused: {exc.message}", 401)
    if principal.role not in UI_ROLES:
        return _signin_page(
            request,
            signer,
            next,
            f"A {principal.role} token cannot sign in here: use a researcher or admin token.",
            403,
        )
    response = RedirectResponse(_safe_next(next), status_code=303)
    secure = request.url.scheme == "https"
    response.set_cookie(
        COOKIE,
        signer.issue(principal.token_id),
        httponly=True,
        samesite="strict",
        secure=secure,
        path="/ui",
        max_age=int(signer.lifetime_s),
    )
    response.delete_cookie(SIGNIN_COOKIE, path="/ui")
    return response


@router.post("/signout", response_class=HTMLResponse)
@html_errors
def signout(request: Request, user: UserDep, csrf: Annotated[str, Form(max_length=200)] = ""):
    check_csrf(user, csrf)
    response = RedirectResponse("/ui/signin", status_code=303)
    response.delete_cookie(COOKIE, path="/ui")
    return response


# ----------------------------------------------------------------------------- captures


def _day(value: str | None) -> date | None:
    if not value:
        return None
    try:
        return date.fromisoformat(value)
    except ValueError:
        raise InvalidInput(f"the date {value!r} is not a date such as 2026-12-05") from None


@router.get("/captures", response_class=HTMLResponse)
@html_errors
def captures_page(
    request: Request,
    user: UserDep,
    session: SessionDep,
    settings: SettingsDep,
    participant_id: Annotated[str | None, Query(max_length=128)] = None,
    day: Annotated[str | None, Query(max_length=10)] = None,
    status: Annotated[str | None, Query(max_length=16)] = None,
    study_id: Annotated[str | None, Query(max_length=128)] = None,
    page_number: Annotated[int, Query(alias="page", ge=1, le=10_000)] = 1,
):
    filters = CaptureFilters(participant_id or None, _day(day), status or None, _study_q(user, study_id))
    listed = list_captures(session, user.principal, filters, _zone(settings), page_number)
    rows = [{"capture": c, "flags": flags(c)} for c in listed.captures]
    query = {k: v for k, v in {"participant_id": participant_id, "day": day, "status": status}.items() if v}
    if user.principal.role == "admin" and study_id:
        query["study_id"] = study_id
    return page(
        request,
        "captures.html",
        user,
        rows=rows,
        filters={
            "participant_id": participant_id or "",
            "day": day or "",
            "status": status or "",
            "study_id": study_id or "",
        },
        statuses=(*STATUSES, ATTENTION),
        participants=participants(session, user.principal, filters.study_id),
        page_number=page_number,
        more=listed.more,
        query=query,
        urlencode=urlencode,
        export_query=urlencode({k: v for k, v in query.items() if k in ("participant_id", "study_id")}),
    )


@router.get("/captures/{capture_pk}", response_class=HTMLResponse)
@html_errors
def capture_page(request: Request, capture_pk: str, user: UserDep, session: SessionDep, saved: int | None = None):
    capture = _readable(session, user, capture_pk)
    out = capture_out(capture)
    events = history(session, capture)
    return page(
        request,
        "capture.html",
        user,
        capture=out,
        flags=flags(out),
        events=events,
        saved=next((e for e in events if e["sequence"] == saved), None) if saved else None,
        has_depth=any(b.kind == "depth" for b in capture.blobs) or out["result"] is not None,
    )


@router.get("/captures/{capture_pk}/overlay.png")
@html_errors
def overlay_png(
    request: Request, capture_pk: str, user: UserDep, session: SessionDep, blobs: BlobsDep, processor: ProcessorDep
):
    response = captures_api.get_overlay_png(capture_pk, session, user.principal, blobs, processor)
    response.headers["Cache-Control"] = "private, no-cache"
    return response


@router.get("/captures/{capture_pk}/thumb.jpg")
@html_errors
def thumb_jpg(
    request: Request, capture_pk: str, user: UserDep, session: SessionDep, blobs: BlobsDep, processor: ProcessorDep
):
    rgb = captures_api.overlay_thumbnail_rgb(capture_pk, session, user.principal, blobs, processor, THUMB_WIDTH)
    return Response(jpeg(rgb), media_type="image/jpeg", headers={"Cache-Control": "private, no-cache"})


@router.get("/captures/{capture_pk}/depth.png")
@html_errors
def depth_png(
    request: Request, capture_pk: str, user: UserDep, session: SessionDep, blobs: BlobsDep, processor: ProcessorDep
):
    png16 = captures_api.get_depth_png(capture_pk, session, user.principal, blobs, processor).body
    return Response(depth_picture(png16), media_type="image/png", headers={"Cache-Control": "private, no-cache"})


# ----------------------------------------------------------------------------- corrections


def _food_choices(foods, q: str | None) -> list[dict]:
    if not q or foods is None:
        return []
    return foods.search(q.strip()[:200], 15)


def _item(capture: dict, item_id: str) -> dict:
    items = (capture.get("result") or {}).get("items", [])
    item = next((i for i in items if i.get("item_id") == item_id), None)
    if item is None:
        raise NotFound(f"no item {item_id!r} in this capture's current result (it may have been reprocessed)")
    return item


def _correct_page(request, user, session, foods, capture_pk, item_id, q=None, form=None, error=None, status_code=200):
    capture = _readable(session, user, capture_pk)
    out = capture_out(capture)
    item = _item(out, item_id)
    events = [e for e in history(session, capture) if e["item_id"] == item_id]
    return page(
        request,
        "correct.html",
        user,
        status_code=status_code,
        capture=out,
        item=item,
        events=events,
        kinds=CORRECTION_KINDS,
        q=q or "",
        foods=_food_choices(foods, q),
        form=form or {},
        error=error,
    )


@router.get("/captures/{capture_pk}/items/{item_id}", response_class=HTMLResponse)
@html_errors
def correct_form(
    request: Request,
    capture_pk: str,
    item_id: str,
    user: UserDep,
    session: SessionDep,
    foods: FoodRepositoryDep,
    q: Annotated[str | None, Query(max_length=200)] = None,
):
    form = {"kind": "food"} if q else {}
    return _correct_page(request, user, session, foods, capture_pk, item_id, q=q, form=form)


@router.get("/foods", response_class=HTMLResponse)
@html_errors
def food_choices(
    request: Request, user: UserDep, foods: FoodRepositoryDep, q: Annotated[str, Query(max_length=200)] = ""
):
    """The food choices of the correction form, as the fragment its script swaps in."""
    return page(request, "_foods.html", user, foods=_food_choices(foods, q), q=q, form={})


def _number(value: str | None, what: str) -> float | None:
    if value is None or not value.strip():
        return None
    try:
        return float(value.replace(",", "."))
    except ValueError:
        raise InvalidInput(f"{what} must be a number, got {value!r}") from None


def _correction(kind: str, item_id: str, food: str | None, volume_ml, mass_g, reason: str) -> CorrectionIn:
    body: dict = {"kind": kind, "item_id": item_id, "reason": reason.strip()}
    if kind == "food":
        if not food or ":" not in food:
            raise InvalidInput("pick the food: search the nutrient table and choose one of the foods found")
        source, _, value = food.partition(":")
        if source == "fdc" and value.isdigit():
            body["fdc_id"] = int(value)
        elif source == "ndb" and value:
            body["ndb_number"] = value
        else:
            raise InvalidInput("pick the food from the list of foods found")
    elif kind == "volume":
        body["volume_ml"] = _number(volume_ml, "the volume")
    elif kind == "mass":
        body["mass_g"] = _number(mass_g, "the mass")
    elif kind not in CORRECTION_KINDS:
        raise InvalidInput("choose what is wrong with the item")
    try:
        return CorrectionIn.model_validate(body)
    except ValidationError as exc:
        messages = "; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())
        raise InvalidInput(messages) from None


@router.post("/captures/{capture_pk}/items/{item_id}", response_class=HTMLResponse)
@html_errors
def correct(
    request: Request,
    capture_pk: str,
    item_id: str,
    user: UserDep,
    session: SessionDep,
    foods: FoodRepositoryDep,
    csrf: Annotated[str, Form(max_length=200)] = "",
    kind: Annotated[str, Form(max_length=16)] = "",
    food: Annotated[str | None, Form(max_length=64)] = None,
    volume_ml: Annotated[str | None, Form(max_length=32)] = None,
    mass_g: Annotated[str | None, Form(max_length=32)] = None,
    reason: Annotated[str, Form(max_length=2000)] = "",
    q: Annotated[str | None, Form(max_length=200)] = None,
):
    check_csrf(user, csrf)
    form = {"kind": kind, "food": food, "volume_ml": volume_ml, "mass_g": mass_g, "reason": reason}
    capture = _readable(session, user, capture_pk)
    try:
        body = _correction(kind, item_id, food, volume_ml, mass_g, reason)
        event = post_correction(session, foods, user.principal, capture, body)
    except (InvalidInput, Conflict, NotImplementedYet) as exc:
        # The form again, with what was typed and why it was not saved.
        session.rollback()
        return _correct_page(
            request, user, session, foods, capture_pk, item_id, q=q, form=form, error=exc.message, status_code=422
        )
    return RedirectResponse(f"/ui/captures/{capture_pk}?saved={event.sequence}#items", status_code=303)


# ----------------------------------------------------------------------------- meals, intake


@router.get("/meals/{meal_id}", response_class=HTMLResponse)
@html_errors
def meal_page(
    request: Request,
    meal_id: str,
    user: UserDep,
    session: SessionDep,
    settings: SettingsDep,
    study_id: Annotated[str | None, Query(max_length=128)] = None,
):
    captures = meal_captures(session, user.principal, meal_id, _study_q(user, study_id))
    meal = build_meal(captures, settings.study_timezone)
    by_pk = {c.id: capture_out(c) for c in captures}
    return page(
        request,
        "meal.html",
        user,
        meal=meal,
        before=by_pk[meal["before"]],
        afters=[by_pk[pk] for pk in meal["after"]],
    )


def _period(since: str | None, until: str | None, tz) -> tuple[datetime | None, datetime | None]:
    start = _day(since)
    end = _day(until)
    return (
        datetime.combine(start, time(0), tzinfo=tz) if start else None,
        datetime.combine(end + timedelta(days=1), time(0), tzinfo=tz) if end else None,
    )


@router.get("/participants", response_class=HTMLResponse)
@html_errors
def participants_page(
    request: Request,
    user: UserDep,
    session: SessionDep,
    study_id: Annotated[str | None, Query(max_length=128)] = None,
):
    study = _study_q(user, study_id)
    return page(
        request, "participants.html", user, participants=participants(session, user.principal, study), study_id=study
    )


@router.get("/participants/{participant_id}", response_class=HTMLResponse)
@html_errors
def participant_page(
    request: Request,
    participant_id: str,
    user: UserDep,
    session_factory: SessionFactoryDep,
    settings: SettingsDep,
    study_id: Annotated[str | None, Query(max_length=128)] = None,
    since: Annotated[str | None, Query(max_length=10)] = None,
    until: Annotated[str | None, Query(max_length=10)] = None,
):
    tz = _zone(settings)
    start, end = _period(since, until, tz)
    study = _study_q(user, study_id)
    query = IntakeQuery(user.principal, participant_id, study, start, end, settings.study_timezone)
    report = intake(session_factory, query)
    export_query = {"participant_id": participant_id}
    if study and user.principal.role == "admin":
        export_query["study_id"] = study
    if start:
        export_query["since"] = start.isoformat()
    if end:
        export_query["until"] = end.isoformat()
    return page(
        request,
        "participant.html",
        user,
        participant_id=participant_id,
        report=report,
        plot=intake_svg(report["days"]),
        since=since or "",
        until=until or "",
        export_query=urlencode(export_query),
        study_id=study,
    )


# ----------------------------------------------------------------------------- exports


def _instant(value: str | None) -> datetime | None:
    if not value:
        return None
    try:
        return datetime.fromisoformat(value)
    except ValueError:
        raise InvalidInput(f"{value!r} is not an ISO 8601 time") from None


@router.get("/export/{name}")
@html_errors
def export(
    request: Request,
    name: str,
    user: UserDep,
    session_factory: SessionFactoryDep,
    settings: SettingsDep,
    participant_id: Annotated[str | None, Query(max_length=128)] = None,
    study_id: Annotated[str | None, Query(max_length=128)] = None,
    since: Annotated[str | None, Query(max_length=40)] = None,
    until: Annotated[str | None, Query(max_length=40)] = None,
):
    """The API's exports, for the signed-in researcher (a link cannot send a bearer token)."""
    principal, study = user.principal, _study_q(user, study_id)
    start, end = _instant(since), _instant(until)
    tz = settings.study_timezone
    if name == "results.csv":
        return results_api.export_results_csv(request, principal, study, participant_id or None, start, end)
    if name == "results.parquet":
        return exports_api.export_results_parquet(session_factory, principal, study, participant_id or None, start, end)
    if name == "intake.parquet":
        return exports_api.export_intake_parquet(
            session_factory, principal, settings, participant_id or None, study, start, end, tz
        )
    if name == "intake.fhir.json":
        if not participant_id:
            raise InvalidInput("the FHIR export is per participant: open a participant's page and use its link")
        return exports_api.export_intake_fhir(
            session_factory, principal, settings, participant_id, study, start, end, tz
        )
    raise NotFound(f"no export {name!r}: the exports are {', '.join(EXPORTS)}")
