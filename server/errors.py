"""Every error as RFC 9457 problem details; request bodies that are not plain JSON; 422s
that can always be sent.

Every error answer of the console is ``application/problem+json``:
``{"type", "title", "status", "detail", "instance"}`` with ``detail`` one sentence for
the operator, and the extension members ``field`` (the request field at fault, ``""``),
``extra`` (further facts) and, for a 422 of validation, ``errors`` (the list of
``{type, loc, msg, input?, ctx?}``). :func:`install_problem_handlers` is the one place
where typed errors become HTTP statuses.

Python's ``json`` module, which FastAPI uses to decode bodies, accepts more than
JSON (RFC 8259): the literals ``NaN``, ``Infinity`` and ``-Infinity``, numbers
beyond a double (``1e999`` becomes ``inf``) and lone UTF-16 surrogates
(``"\\ud800"``), which are not Unicode text. Such values then either reach a
route (a surrogate in a wall name or a lease holder cannot be encoded into any
answer or stored in SQLite) or fail validation, and FastAPI's default 422 echoes
the input, which cannot be serialised either: a 500 either way.

:func:`install_validation_errors` closes both doors:

* :class:`StrictJsonBody`, an ASGI middleware, decodes every body sent as JSON
  (no content type, or ``application/json``/``…+json``, as FastAPI decides)
  strictly first and answers **422** with the field's location and what to send
  instead, before any route, dependency or command sees it. Other bodies pass
  untouched.
* A ``RequestValidationError`` handler lists FastAPI's problems in ``errors``
  (``[{"type", "loc", "msg", "input"?, "ctx"?}]``, which the page flattens into
  words) but echoes an ``input`` only if it is plain, finite, encodable JSON, and
  turns ``ctx`` values into text.
"""

from __future__ import annotations

import email.message
import json
import logging
import math
from collections.abc import Callable, Iterator, Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import HTTPException, RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger(__name__)

#: Most problems listed in one 422 (a hostile body may have thousands).
MAX_PROBLEMS = 20
#: Longest text echoed from the input in a message [characters].
_ECHO_MAX = 80


class _Rejected:
    """Stands in for a value that strict JSON has no place for, while the tree is walked."""

    __slots__ = ("literal",)

    def __init__(self, literal: str) -> None:
        self.literal = literal


def json_body_problems(body: bytes) -> list[dict[str, Any]]:
    """What makes ``body`` not strict JSON, as FastAPI-style error records (empty if fine).

    Refused: bytes that are not UTF-8/16/32 text, syntax errors, ``NaN``/``Infinity``/
    ``-Infinity``, numbers beyond a double (``1e999``), integers too long to convert,
    nesting too deep to decode, and strings or keys with a lone surrogate.

    Args:
        body: The raw request body.

    Returns:
        Up to :data:`MAX_PROBLEMS` records ``{"type": "json_invalid", "loc": ["body",
        …], "msg": …}``; ``loc`` names the field (keys and indices) where known.
    """
    try:
        tree = json.loads(body, parse_constant=_rejected_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        return [_problem(["body", exc.pos], f"JSON decode error: {exc.msg}", error=exc.msg)]
    except UnicodeDecodeError as exc:
        return [
            _problem(
                ["body", exc.start],
                "the body is not UTF-8 text (JSON must be): invalid byte "
                f"0x{body[exc.start]:02x} at offset {exc.start}"
                if exc.start < len(body)
                else "the body is not UTF-8 text (JSON must be)",
            )
        ]
    except RecursionError:
        return [_problem(["body"], "JSON nested too deeply to decode")]
    except ValueError as exc:  # e.g. an integer literal with more than 4300 digits
        return [_problem(["body"], f"JSON number cannot be decoded: {_safe_text(str(exc))}")]
    problems: list[dict[str, Any]] = []
    for loc, message in _walk(tree):
        problems.append(_problem(["body", *loc], message))
        if len(problems) >= MAX_PROBLEMS:
            break
    return problems


def _rejected_constant(literal: str) -> _Rejected:
    return _Rejected(literal)


def _finite_float(text: str) -> float | _Rejected:
    value = float(text)
    return value if math.isfinite(value) else _Rejected(text)


def _walk(tree: Any) -> Iterator[tuple[list[str | int], str]]:
    """Depth-first (no recursion: the decoder already bounded the depth, this must not
    hit Python's limit first) over a decoded body, yielding each bad value's path."""
    stack: list[tuple[list[str | int], Any]] = [([], tree)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, _Rejected):
            yield path, _constant_message(value.literal)
        elif isinstance(value, str):
            bad = _surrogate_at(value)
            if bad is not None:
                yield path, _surrogate_message("string", value, bad)
        elif isinstance(value, dict):
            items = list(value.items())
            for key, item in reversed(items):
                bad = _surrogate_at(key)
                if bad is not None:
                    yield [*path, _safe_text(key)], _surrogate_message("key", key, bad)
                    continue
                stack.append(([*path, key], item))
        elif isinstance(value, list):
            for index in range(len(value) - 1, -1, -1):
                stack.append(([*path, index], value[index]))


def _constant_message(literal: str) -> str:
    if literal in ("NaN", "Infinity", "-Infinity"):
        return f"{literal} is not JSON (RFC 8259 has no NaN or Infinity): send a finite number"
    return (
        f"{_safe_text(literal)[:_ECHO_MAX]} is beyond the range of a double (it would be "
        "infinite): send a finite number"
    )


def _surrogate_at(text: str) -> int | None:
    """Index of the first lone surrogate in ``text``, or ``None`` if it is Unicode text."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        return exc.start
    return None


def _surrogate_message(what: str, text: str, index: int) -> str:
    return (
        f"the {what} has a lone UTF-16 surrogate (\\u{ord(text[index]):04x} at character "
        f"{index}), which is not Unicode text: send valid UTF-8"
    )


def _problem(loc: list[Any], msg: str, **ctx: str) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "json_invalid", "loc": loc, "msg": msg}
    if ctx:
        out["ctx"] = ctx
    return out


def _safe_text(text: str) -> str:
    """``text`` with anything that is not encodable Unicode as ``\\uXXXX`` escapes."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _json_safe(value: Any) -> bool:
    """Whether ``value`` encodes as strict JSON in UTF-8 (finite numbers, Unicode text)."""
    try:
        json.dumps(value, allow_nan=False, ensure_ascii=False).encode("utf-8")
    except (TypeError, ValueError, RecursionError):
        return False
    return True


def sanitize_errors(errors: Any) -> list[dict[str, Any]]:
    """pydantic/FastAPI validation errors made safe to send: ``type``, ``loc`` and ``msg``
    as text, ``input`` only when it is plain finite JSON, ``ctx`` values as text."""
    out: list[dict[str, Any]] = []
    for error in list(errors)[: MAX_PROBLEMS * 5]:
        if not isinstance(error, dict):
            out.append({"type": "value_error", "loc": ["body"], "msg": _safe_text(str(error))})
            continue
        loc = [
            part if isinstance(part, int) and not isinstance(part, bool) else _safe_text(str(part))
            for part in error.get("loc", ())
        ]
        record: dict[str, Any] = {
            "type": _safe_text(str(error.get("type", "value_error"))),
            "loc": loc,
            "msg": _safe_text(str(error.get("msg", ""))),
        }
        if "input" in error and _json_safe(error["input"]):
            record["input"] = error["input"]
        ctx = error.get("ctx")
        if isinstance(ctx, dict):
            record["ctx"] = {
                _safe_text(str(k)): v
                if isinstance(v, int | str | bool) and _json_safe(v)
                else _safe_text(str(v))
                for k, v in ctx.items()
            }
        out.append(record)
    return out


# --- problem details (RFC 9457) ----------------------------------------------------------------

#: The media type of every error answer.
PROBLEM_MEDIA_TYPE = "application/problem+json"
#: Problem types of this console: ``tag:`` URIs (RFC 9457 §3.1.1: identifiers that are
#: not meant to be dereferenced), each with its title. HTTP errors with nothing more to
#: say are ``about:blank`` with the status phrase as title.
_TYPE_PREFIX = "tag:roboship.console,2025:"
PROBLEM_TITLES: dict[str, str] = {
    "invalid-request": "The request is not valid",
    "invalid-json": "The body is not strict JSON",
    "invalid-target": "The setpoint is not a valid target",
    "unreachable-target": "The arm cannot reach the setpoint",
    "unauthorized": "The console token is missing or wrong",
    "lease": "The control lease is missing, someone else's or expired",
    "backend-state": "The arm is not in a state to do that",
    "communication": "The servo bus did not answer",
    "refused": "The console refused the command",
    "loop-not-running": "The loop is stopped",
    "loop-lost": "The control loop's process is gone",
    "servo-blocked": "A servo cannot hold the arm",
    "stale-proposal": "The proposal is no longer the one confirmed",
    "carriage": "The carriage cannot move now",
    "not-ready": "The console is not ready yet",
    "internal": "The console failed while answering",
}


def problem_type(kind: str) -> str:
    """The ``type`` URI of a problem kind of :data:`PROBLEM_TITLES` (``about:blank`` for
    ``about:blank``)."""
    return kind if kind == "about:blank" else _TYPE_PREFIX + kind


class ProblemResponse(JSONResponse):
    """A JSON answer sent as ``application/problem+json``."""

    media_type = PROBLEM_MEDIA_TYPE


class ApiProblem(HTTPException):
    """An HTTP error a route raises, with a problem kind and extension members.

    Args:
        status_code: The HTTP status.
        detail: The sentence for the operator (what is wrong and what to do).
        kind: A key of :data:`PROBLEM_TITLES`, or ``about:blank``.
        field: The request field at fault (``""`` if none).
        extra: Further facts (JSON-able).
        headers: Extra response headers.
    """

    def __init__(
        self,
        status_code: int,
        detail: str,
        *,
        kind: str = "about:blank",
        field: str = "",
        extra: dict[str, Any] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(status_code, detail, headers)
        self.kind = kind
        self.field = field
        self.extra = dict(extra or {})


def problem(
    status: int,
    detail: str,
    *,
    kind: str = "about:blank",
    instance: str | None = None,
    field: str = "",
    extra: dict[str, Any] | None = None,
    errors: list[dict[str, Any]] | None = None,
    headers: Mapping[str, str] | None = None,
) -> ProblemResponse:
    """The problem-details answer (RFC 9457) every error of the console is sent as.

    ``{"type", "title", "status", "detail", "instance"}`` and the extension members the
    clients read: ``field`` (the request field at fault, ``""`` if none), ``extra``
    (further facts, e.g. the residual of an unreachable target) and, for a 422 of
    validation, ``errors`` (``[{type, loc, msg, input?, ctx?}]``, one per problem;
    ``detail`` says them in one sentence). Text and numbers are made strict JSON.
    """
    if kind == "about:blank":
        try:
            title = HTTPStatus(status).phrase
        except ValueError:
            title = "Error"
    else:
        title = PROBLEM_TITLES.get(kind, "Error")
    body: dict[str, Any] = {
        "type": problem_type(kind),
        "title": title,
        "status": status,
        "detail": _safe_text(detail),
    }
    if instance is not None:
        body["instance"] = _safe_text(instance)
    body["field"] = _safe_text(field)
    body["extra"] = _json_clean(extra or {})
    if errors is not None:
        body["errors"] = errors
    return ProblemResponse(
        status_code=status, content=body, headers=None if headers is None else dict(headers)
    )


def errors_sentence(errors: list[dict[str, Any]]) -> str:
    """Validation problems in one sentence: ``"u_m: Input should be a finite number;
    a wall setpoint needs u_m and v_m"`` (at most :data:`MAX_PROBLEMS` named)."""
    parts = []
    for error in errors[:MAX_PROBLEMS]:
        loc = [str(p) for p in error.get("loc", ()) if p not in ("body",)]
        msg = str(error.get("msg", "")).removeprefix("Value error, ")
        parts.append(f"{'.'.join(loc)}: {msg}" if loc else msg)
    if len(errors) > MAX_PROBLEMS:
        parts.append(f"and {len(errors) - MAX_PROBLEMS} more")
    return "; ".join(parts) or "the request is not valid"


def _first_field(errors: list[dict[str, Any]]) -> str:
    """The field of the first problem, as a dotted path without ``body`` (``""``)."""
    for error in errors:
        loc = [str(p) for p in error.get("loc", ()) if p != "body"]
        if loc:
            return ".".join(loc)
    return ""


def validation_problem(errors: list[dict[str, Any]], instance: str, kind: str) -> ProblemResponse:
    """The 422 for a request that failed validation (``kind`` ``invalid-request``) or is
    not strict JSON (``invalid-json``)."""
    return problem(
        422,
        errors_sentence(errors),
        kind=kind,
        instance=instance,
        field=_first_field(errors),
        errors=errors,
    )


def _json_clean(value: Any) -> Any:
    """``value`` with non-finite floats as ``None`` and text made encodable."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str):
        return _safe_text(value)
    if isinstance(value, dict):
        return {_safe_text(str(k)): _json_clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_clean(v) for v in value]
    if value is None or isinstance(value, bool | int):
        return value
    return _safe_text(str(value))


async def _validation_failed(request: Request, exc: Exception) -> ProblemResponse:
    errors = exc.errors() if isinstance(exc, RequestValidationError) else [str(exc)]
    return validation_problem(sanitize_errors(errors), request.url.path, "invalid-request")


#: Stops are never refused for their body (the routes read it leniently).
STOP_PATHS = frozenset({"/api/stop", "/api/estop"})


class StrictJsonBody:
    """ASGI middleware: a request body sent as JSON must be strict JSON (422 if not).

    "Sent as JSON" is what FastAPI would decode as JSON: a non-empty body with no
    content type, or ``application/json`` / ``application/…+json``. Checked whatever
    the route (one that takes no body gets the same 422: its client sent something
    that is not JSON), before routing, dependencies and the route run.

    Args:
        app: The next ASGI app.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _sent_as_json(scope) or scope["path"] in STOP_PATHS:
            await self.app(scope, receive, send)
            return
        messages: list[Message] = []
        body = bytearray()
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break  # the client went away: let the app see it
            body += message.get("body", b"")
            if not message.get("more_body", False):
                break
        problems = json_body_problems(bytes(body)) if body else []
        if problems:
            response = validation_problem(problems, scope["path"], "invalid-json")
            await response(scope, receive, send)
            return
        await self.app(scope, _replay(messages, receive), send)


def _sent_as_json(scope: Scope) -> bool:
    """The content type FastAPI decodes as JSON (none, ``application/json``, ``…+json``)."""
    content_type = dict(scope.get("headers") or ()).get(b"content-type")
    if content_type is None:
        return True
    message = email.message.Message()
    message["content-type"] = content_type.decode("latin-1")
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (
        subtype == "json" or subtype.endswith("+json")
    )


def _replay(messages: list[Message], receive: Receive) -> Receive:
    """A ``receive`` that hands out the already-read messages first."""
    pending = list(messages)

    async def replay() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replay


def install_validation_errors(app: FastAPI) -> None:
    """Strict JSON bodies and serialisable 422s on ``app`` (see the module docstring)."""
    handler: Callable[[Request, Exception], Any] = _validation_failed
    app.add_exception_handler(RequestValidationError, handler)
    app.add_middleware(StrictJsonBody)


def install_problem_handlers(app: FastAPI) -> None:
    """Every error of ``app`` as problem details: strict JSON and validation (422), HTTP
    errors of the routes and of routing (404, 405), the console's typed errors (the one
    place where they become statuses), and anything unexpected (500, logged)."""
    # Imported here: the layers below know nothing of HTTP, this is where they meet it.
    from controller.errors import InvalidTargetError, RoboshipError, UnreachableTargetError
    from hardware.errors import BackendStateError, CommunicationError
    from server.loop import LoopLostError
    from server.security import AuthError, LeaseError

    install_validation_errors(app)

    async def _http(request: Request, exc: Exception) -> ProblemResponse:
        assert isinstance(exc, StarletteHTTPException)
        detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
        if isinstance(exc, ApiProblem):
            return problem(
                exc.status_code,
                detail,
                kind=exc.kind,
                instance=request.url.path,
                field=exc.field,
                extra=exc.extra,
                headers=exc.headers,
            )
        return problem(exc.status_code, detail, instance=request.url.path, headers=exc.headers)

    async def _invalid(request: Request, exc: Exception) -> ProblemResponse:
        assert isinstance(exc, InvalidTargetError)
        return problem(
            422, exc.reason, kind="invalid-target", instance=request.url.path, field=exc.field
        )

    async def _unreachable(request: Request, exc: Exception) -> ProblemResponse:
        assert isinstance(exc, UnreachableTargetError)
        extra = {"residual_m": exc.residual_m, "residual_deg": math.degrees(exc.residual_rad)}
        return problem(
            422,
            exc.reason,
            kind="unreachable-target",
            instance=request.url.path,
            field="target",
            extra=extra,
        )

    async def _unauthorized(request: Request, exc: Exception) -> ProblemResponse:
        challenge = getattr(exc, "challenge", 'Bearer realm="roboship"')
        return problem(
            401,
            str(exc),
            kind="unauthorized",
            instance=request.url.path,
            headers={"WWW-Authenticate": challenge},
        )

    async def _unexpected(request: Request, exc: Exception) -> ProblemResponse:
        log.error("unhandled error answering %s", request.url.path, exc_info=exc)
        return problem(
            500,
            "the console failed while answering (the log has the traceback); the arm is "
            "not affected by this request",
            kind="internal",
            instance=request.url.path,
        )

    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(InvalidTargetError, _invalid)
    app.add_exception_handler(UnreachableTargetError, _unreachable)
    app.add_exception_handler(AuthError, _unauthorized)
    # Errors whose message is the whole story: the class decides the status.
    for kind, status_code, name in (
        (LeaseError, 409, "lease"),
        (BackendStateError, 409, "backend-state"),
        (CommunicationError, 503, "communication"),
        (LoopLostError, 503, "loop-lost"),
        (RoboshipError, 400, "refused"),
    ):

        async def _plain(
            request: Request, exc: Exception, status_code: int = status_code, name: str = name
        ) -> ProblemResponse:
            return problem(status_code, str(exc), kind=name, instance=request.url.path)

        app.add_exception_handler(kind, _plain)
    app.add_exception_handler(Exception, _unexpected)


class TrustedHosts(TrustedHostMiddleware):
    """Starlette's Host check (DNS rebinding: a page on another name gets 400), with its
    refusal as problem details like every other error (Starlette sends plain text)."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await super().__call__(scope, receive, send)
            return
        refused = False

        async def send_problem(message: Message) -> None:
            nonlocal refused
            if message["type"] == "http.response.start" and message["status"] == 400:
                types = [v for k, v in message.get("headers", []) if k == b"content-type"]
                if types and types[0].startswith(b"text/plain"):
                    refused = True  # the check's own answer: sent as a problem below
                    return
            if not refused:
                await send(message)
            elif not message.get("more_body", False):
                host = dict(scope.get("headers") or ()).get(b"host", b"").decode("latin-1")
                answer = problem(
                    400,
                    f"this console does not answer to the host {host!r}: open it by one of "
                    "its own names (settings: allowed_hosts)",
                    instance=scope["path"],
                )
                await answer(scope, receive, send)

        await super().__call__(scope, receive, send_problem)
