"""The collection server: a Starlette app that serves a batch's HITs to annotators and stores their answers.

Routes (every one that shows or takes data needs a token; a wrong or missing one gets 403):

- ``GET /a/{token}``: the annotator's current HIT (the same page as the HTMLQuestion, from
  ``hits/form.html.j2``, or ``hits/verify_form.html.j2`` for a verify batch, whose HITs never go
  to an author of their instructions), or the completion page when nothing is left;
- ``POST /a/{token}/submit``: the HIT form; validated (400 with the reasons), stored in one
  committed transaction, then answered: 303 to the next HIT, or JSON for ``Accept: application/json``;
- ``GET /a/{token}/next.json``: the current HIT as JSON, for scripted clients;
- ``GET /a/{token}/images/{name}``: an image the batch shows (only those; nothing else on disk);
- ``GET /p?PROLIFIC_PID=&STUDY_ID=&SESSION_ID=``: Prolific entry (only with a completion URL):
  registers the participant and redirects to a fresh session link; new participant ids are
  bounded per client address and per minute (``arrivals``), and a study id other than the
  configured one is refused;
- ``GET /admin?token=``: progress, answers per annotator, recent answers;
  ``GET /admin/results.csv?token=``: writes and downloads ``results.csv``;
- ``GET /healthz``: "ok".

Pages carry a strict Content-Security-Policy (scripts allowed by hash only), no-referrer (tokens
in URLs never leak to other sites), no caching and no framing. Blocking work (SQLite, files) runs
in the thread pool, so a slow disk never stalls the event loop.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import re
import secrets
from contextlib import asynccontextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import jinja2
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import MutableHeaders
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse, RedirectResponse, Response
from starlette.routing import Route
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from hits import templates as hit_templates
from paragon_data.serve import assign
from paragon_data.serve.answers import AnswerError, answer_bounds, validate_answers, validate_verify_answers
from paragon_data.serve.arrivals import ArrivalLimits, ArrivalRefused, Arrivals
from paragon_data.serve.batch import IMAGE_NAME, Batch, Hit, load_batch
from paragon_data.serve.export import export_results
from paragon_data.serve.form import FormError, read_form
from paragon_data.serve.store import STORE_NAME, Store

PROLIFIC_ID = re.compile(r"^[0-9a-fA-F]{24}$")  # Prolific's participant, study and session ids
MAX_BODY_BYTES = 256 * 1024
DEFAULT_EXAMPLE = {"text": "", "bad": []}
SCRIPT = re.compile(r"<script\b[^>]*>(.*?)</script>", re.DOTALL | re.IGNORECASE)


@dataclass(frozen=True)
class ServeSettings:
    """How one server runs; the CLI fills it from flags and ``[serve]`` of paragon.toml."""

    timeout_minutes: float = 30.0  # a lease not submitted in this time frees its slot
    completion_url: str = ""  # Prolific's completion URL; "" = Prolific entry is off
    completion_code: str = ""  # "" = the batch's stored (or a new random) code
    max_hits_per_annotator: int = 0  # 0 = no limit
    recent_answers: int = 50  # rows on the admin page
    prolific_study_id: str = ""  # "" = any STUDY_ID; else Prolific entry takes only this study
    prolific_new_per_address: int = 3  # new participant ids per client address per hour (0 = no limit)
    prolific_new_per_minute: int = 30  # new participant ids per minute, all addresses (0 = no limit)

    def __post_init__(self) -> None:
        if not 0 < self.timeout_minutes <= 7 * 24 * 60:
            raise ValueError(f"timeout_minutes={self.timeout_minutes}: expected more than 0, at most a week")
        url = self.completion_url
        if url and (not url.startswith(("https://", "http://")) or any(c.isspace() for c in url)):
            raise ValueError(f"completion URL {url!r}: expected an http(s):// URL without spaces")
        if self.completion_code and not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", self.completion_code):
            raise ValueError(f"completion code {self.completion_code!r}: expected 1-64 letters, digits, _ or -")
        if self.max_hits_per_annotator < 0 or self.recent_answers < 0:
            raise ValueError("max_hits_per_annotator and recent_answers must be >= 0")
        if self.prolific_study_id and not PROLIFIC_ID.match(self.prolific_study_id):
            raise ValueError(f"Prolific study id {self.prolific_study_id!r}: expected 24 hexadecimal characters")
        ArrivalLimits(self.prolific_new_per_address, self.prolific_new_per_minute)  # validates them


def completion_redirect(url: str, code: str) -> str:
    """``url`` with ``cc=<code>`` added (Prolific's form), unless it already names a code."""
    parts = urlsplit(url)
    query = parse_qsl(parts.query, keep_blank_values=True)
    if any(key == "cc" for key, _ in query):
        return url
    return urlunsplit(parts._replace(query=urlencode([*query, ("cc", code)])))


def _csp_hash(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode("utf-8")).digest()).decode("ascii") + "'"


class SecurityHeaders:
    """Adds the headers every response carries (pure ASGI: no per-request overhead beyond them)."""

    HEADERS = {
        "x-content-type-options": "nosniff",
        "referrer-policy": "no-referrer",
        "x-frame-options": "DENY",
        "cross-origin-resource-policy": "same-origin",
    }

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in self.HEADERS.items():
                    headers.setdefault(name, value)
                headers.setdefault("cache-control", "no-store")
                headers.setdefault(
                    "content-security-policy",
                    "default-src 'none'; img-src 'self'; style-src 'unsafe-inline'; "
                    "form-action 'self'; base-uri 'none'; frame-ancestors 'none'",
                )
            await send(message)

        await self.app(scope, receive, send_with_headers)


class Collector:
    """The state behind the routes: the batch, its store, the templates."""

    def __init__(self, batch: Batch, store: Store, settings: ServeSettings) -> None:
        self.batch = batch
        self.store = store
        self.settings = settings
        self.timeout_s = settings.timeout_minutes * 60.0
        self.min_chars, self.max_chars = answer_bounds(batch)
        self.images = {name for hit in batch.hits for unit in hit.units for name in (unit.before, unit.after) if name}
        self.max_reason_chars = int(batch.setting("max_reason_chars", default=300))
        self.images_dir = batch.images_dir.resolve()
        self.env = jinja2.Environment(
            loader=jinja2.FileSystemLoader(str(hit_templates())),
            autoescape=True,
            undefined=jinja2.StrictUndefined,
        )
        example = batch.manifest.get("example")
        if not isinstance(example, dict):
            try:
                from paragon_data.hits import EXAMPLE as example
            except ImportError:
                example = DEFAULT_EXAMPLE
        self.example = example
        code = settings.completion_code or store.meta("completion_code") or secrets.token_hex(4).upper()
        store.set_meta("completion_code", code)
        store.set_meta("timeout_s", str(int(self.timeout_s)))
        self.completion_code = code
        self.arrivals = Arrivals(ArrivalLimits(settings.prolific_new_per_address, settings.prolific_new_per_minute))

    # -- pages -------------------------------------------------------------------------------

    def render(self, name: str, status: int = 200, trust_scripts: bool = False, **context) -> HTMLResponse:
        """A page with its Content-Security-Policy.

        ``trust_scripts``: allow the page's inline scripts by their hashes. Only for the HIT page,
        whose scripts are the templates' own: the only worker text it holds (a verify HIT's
        instructions) is autoescaped, so it can never form a ``<script>`` whose hash is allowed;
        every other page runs no script at all (``script-src 'none'``).
        """
        html = self.env.get_template(name).render(**context)
        response = HTMLResponse(html, status_code=status)
        hashes = sorted({_csp_hash(body) for body in SCRIPT.findall(html)}) if trust_scripts else []
        scripts = " ".join(hashes) if hashes else "'none'"
        response.headers["content-security-policy"] = (
            f"default-src 'none'; img-src 'self'; style-src 'unsafe-inline'; script-src {scripts}; "
            "form-action 'self'; base-uri 'none'; frame-ancestors 'none'"
        )
        return response

    def error(self, request: Request, status: int, message: str, back: bool = False) -> Response:
        if wants_json(request):
            return JSONResponse({"error": message}, status_code=status)
        return self.render("serve/message.html.j2", status=status, title="Cannot do that", message=message, back=back)

    def forbidden(self, request: Request) -> Response:
        return self.error(request, 403, "This link is not valid. Check that you copied all of it.")

    def unit_views(self, token: str, hit: Hit) -> list[dict]:
        """The units of ``hit`` as its page and next.json show them, pictures by this server's URLs."""
        base = f"/a/{token}/images"
        if self.batch.kind == "verify":
            return [
                {"position": u.position, "task_id": u.task_id, "text": u.text, "before": f"{base}/{u.before}"}
                for u in hit.units
            ]
        return [
            {"position": u.position, "task_id": u.task_id, "before": f"{base}/{u.before}", "after": f"{base}/{u.after}"}
            for u in hit.units
        ]

    def hit_page(self, token: str, hit: Hit, nxt: assign.Next) -> Response:
        minutes = max(1, round((nxt.lease.expires_at - nxt.lease.accepted_at) / 60))
        if self.batch.kind == "verify":
            page = dict(form_page="verify_form.html.j2", author_hashes="", max_reason_chars=self.max_reason_chars)
            default_title = "Show a robot where an object goes"
        else:
            page = dict(
                form_page="form.html.j2", example=self.example, min_chars=self.min_chars, max_chars=self.max_chars
            )
            default_title = "Tell a robot how to tidy a table"
        return self.render(
            "serve/hit.html.j2",
            trust_scripts=True,
            units=self.unit_views(token, hit),
            batch_id=self.batch.batch_id,
            hit_id=hit.hit_id,
            title=str(self.batch.setting("title", default=default_title)),
            action=f"/a/{token}/submit",
            hidden={},
            mturk=False,
            submit_label="Submit",
            done=nxt.submitted,
            minutes=minutes,
            **page,
        )

    def finished_page(self, annotator, nxt: assign.Next) -> Response:
        prolific = annotator["kind"] == "prolific"
        redirect = ""
        if prolific and nxt.submitted and self.settings.completion_url:
            redirect = completion_redirect(self.settings.completion_url, self.completion_code)
        if redirect:
            message = "Thank you! Your answers are saved. Taking you back to Prolific to complete the study."
        elif nxt.waiting and not nxt.lease:
            minutes = max(1, math.ceil(((nxt.free_at or 0) - self.store.clock()) / 60))
            message = (
                "Other people are working on the remaining tasks right now. "
                f"Please come back in {minutes} minute{'s' if minutes > 1 else ''}: tasks they leave unfinished "
                "will be offered again."
            )
        elif nxt.submitted:
            message = "Thank you! Your answers are saved. There is nothing more to do."
        elif prolific:
            message = "Sorry, all tasks of this study are taken. Please return the study on Prolific."
        else:
            message = "There are no tasks left for you."
        return self.render(
            "serve/done.html.j2",
            title="Thank you" if nxt.submitted else "Nothing to do",
            message=message,
            submitted=nxt.submitted,
            redirect=redirect,
            code=self.completion_code if prolific and nxt.submitted else "",
        )

    # -- routes ------------------------------------------------------------------------------

    async def annotator(self, request: Request):
        token = request.path_params.get("token", "")
        known = self.store.cached_annotator(token)
        if known is None:
            known = await run_in_threadpool(self.store.annotator_for_token, token)
        return known, token

    async def next_for(self, annotator) -> assign.Next:
        limit = self.settings.max_hits_per_annotator
        return await assign.next_hit_async(self.store, self.batch, session_of(annotator), self.timeout_s, limit)

    async def page(self, request: Request) -> Response:
        annotator, token = await self.annotator(request)
        if annotator is None:
            return self.forbidden(request)
        nxt = await self.next_for(annotator)
        if nxt.lease is None:
            return self.finished_page(annotator, nxt)
        return self.hit_page(token, self.batch.hit(nxt.lease.hit_id), nxt)

    async def next_json(self, request: Request) -> Response:
        annotator, token = await self.annotator(request)
        if annotator is None:
            return JSONResponse({"error": "invalid token"}, status_code=403)
        nxt = await self.next_for(annotator)
        body: dict = {"batch_id": self.batch.batch_id, "submitted": nxt.submitted, "waiting": nxt.waiting}
        if nxt.lease is None:
            body.update(hit_id=None, done=not nxt.waiting)
        else:
            hit = self.batch.hit(nxt.lease.hit_id)
            body.update(
                hit_id=hit.hit_id,
                expires_at=datetime.fromtimestamp(nxt.lease.expires_at, tz=timezone.utc).isoformat(),
                kind=self.batch.kind,
                min_chars=self.min_chars,
                max_chars=self.max_chars,
                units=self.unit_views(token, hit),
            )
        return JSONResponse(body)

    async def submit(self, request: Request) -> Response:
        annotator, token = await self.annotator(request)
        if annotator is None:
            return self.forbidden(request)
        length = request.headers.get("content-length", "")
        if length.isdigit() and int(length) > MAX_BODY_BYTES:
            return self.error(request, 413, f"The form is larger than {MAX_BODY_BYTES // 1024} KiB.")
        try:
            fields = await read_form(request, MAX_BODY_BYTES, max_fields=20 + 8 * self.batch.pairs_per_hit)
        except FormError as error:
            return self.error(request, error.status, error.message)
        hit_ids = fields.get("hit_id", [])
        if len(hit_ids) != 1:
            problem = "has no hit_id field" if not hit_ids else f"names hit_id {len(hit_ids)} times"
            return self.error(request, 400, f"The form {problem}; a HIT form names exactly one HIT.")
        hit = self.batch.hit(hit_ids[0])
        if hit is None:
            return self.error(request, 400, f"hit_id {hit_ids[0][:40]!r} is not a HIT of this batch.")
        try:
            if self.batch.kind == "verify":
                clean = validate_verify_answers(fields, self.batch, hit, self.max_reason_chars)
            else:
                clean = validate_answers(fields, self.batch, hit, self.min_chars, self.max_chars)
            outcome = await assign.submit_async(
                self.store, self.batch, session_of(annotator), hit.hit_id, clean, self.settings.max_hits_per_annotator
            )
        except AnswerError as error:
            return self.error(request, 400, f"Your answers could not be saved: {error}.", back=True)
        except assign.AssignmentError as error:
            return self.error(request, error.status, error.message)
        if wants_json(request):
            return JSONResponse({"status": outcome.value, "hit_id": hit.hit_id})
        return RedirectResponse(f"/a/{token}", status_code=303)

    async def image(self, request: Request) -> Response:
        annotator, _ = await self.annotator(request)
        if annotator is None:
            return self.forbidden(request)
        name = request.path_params.get("name", "")
        if name not in self.images or not IMAGE_NAME.match(name):
            return PlainTextResponse("no such image", status_code=404)
        path = (self.images_dir / name).resolve()
        if path.parent != self.images_dir or not path.is_file():
            return PlainTextResponse("no such image", status_code=404)
        return FileResponse(path, headers={"cache-control": "private, max-age=86400"})

    async def prolific(self, request: Request) -> Response:
        if not self.settings.completion_url:
            return self.error(request, 403, "This server does not take Prolific participants.")
        params = {name: request.query_params.get(name, "") for name in ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID")}
        bad = [name for name, value in params.items() if not PROLIFIC_ID.match(value)]
        if bad:
            return self.error(
                request, 400, f"The link from Prolific is incomplete: {', '.join(bad)} missing or malformed."
            )
        pid, study_id, session_id = (params[name].lower() for name in ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID"))
        wanted = self.settings.prolific_study_id.lower()
        if wanted and study_id != wanted:
            return self.error(request, 403, "This link belongs to another Prolific study than the one running here.")
        if not await run_in_threadpool(self.store.is_participant, pid):
            try:
                self.arrivals.admit(request.client.host if request.client else "")
            except ArrivalRefused as refused:
                response = self.error(request, 429, refused.message)
                response.headers["retry-after"] = str(max(1, round(refused.retry_after_s)))
                return response
        token = await run_in_threadpool(self.store.prolific_session, pid, study_id, session_id)
        return RedirectResponse(f"/a/{token}", status_code=303)

    def is_admin(self, request: Request) -> bool:
        return self.store.is_admin(request.query_params.get("token"))

    async def admin(self, request: Request) -> Response:
        if not await run_in_threadpool(self.is_admin, request):
            return self.error(request, 403, "This admin link is not valid.")
        progress, recent = await run_in_threadpool(self.admin_data)
        return self.render(
            "serve/admin.html.j2",
            title=f"Batch {self.batch.batch_id}",
            batch_id=self.batch.batch_id,
            progress=progress,
            assignments=self.batch.assignments,
            recent=recent,
            answer_label="answer" if self.batch.kind == "verify" else "instruction",
            download=f"/admin/results.csv?{urlencode({'token': request.query_params.get('token', '')})}",
            completion_code=self.completion_code,
            prolific=bool(self.settings.completion_url),
        )

    def admin_data(self):
        progress = assign.progress(self.store, self.batch)
        with self.store.read() as con:
            rows = con.execute(
                "SELECT annotator_id, hit_id, submitted_at, answers FROM assignments "
                "WHERE submitted_at IS NOT NULL ORDER BY submitted_at DESC LIMIT ?",
                [self.settings.recent_answers],
            ).fetchall()
        recent = []
        for row in rows:
            answers = json.loads(row["answers"])
            hit = self.batch.hit(row["hit_id"])
            for unit in hit.units if hit else ():
                recent.append(
                    {
                        "when": datetime.fromtimestamp(row["submitted_at"], tz=timezone.utc).strftime(
                            "%Y-%m-%d %H:%M:%S"
                        ),
                        "annotator_id": row["annotator_id"],
                        "hit_id": row["hit_id"],
                        "task_id": unit.task_id,
                        "instruction": self.answer_text(answers, unit.position),
                        "seconds": answers.get(f"seconds_{unit.position}", ""),
                        "pasted": answers.get(f"pasted_{unit.position}", ""),
                    }
                )
        return progress, recent

    def answer_text(self, answers: dict, k: int) -> str:
        """What the admin page shows of unit k's answer: the instruction written, or a verify
        answer's verdict, click and reason."""
        if self.batch.kind != "verify":
            return answers.get(f"instruction_{k}", "")
        verdict = answers.get(f"verdict_{k}", "")
        click = f" at ({answers.get(f'click_x_{k}', '')}, {answers.get(f'click_y_{k}', '')})"
        where = click if verdict == "placed" else ""
        reason = answers.get(f"reason_{k}", "")
        return f"{verdict}{where}" + (f": {reason}" if reason else "")

    async def results_csv(self, request: Request) -> Response:
        if not await run_in_threadpool(self.is_admin, request):
            return self.error(request, 403, "This admin link is not valid.")

        def write() -> bytes:
            path, _ = export_results(self.batch, self.store)
            return path.read_bytes()

        text = await run_in_threadpool(write)
        return Response(
            text,
            media_type="text/csv; charset=utf-8",
            headers={"content-disposition": f'attachment; filename="results-{self.batch.batch_id}.csv"'},
        )

    async def refuse(self, request: Request) -> Response:
        return self.forbidden(request)

    async def health(self, request: Request) -> Response:
        return PlainTextResponse("ok")


def session_of(annotator: dict) -> assign.Session:
    """The assignment session of an annotator looked up by token (Prolific ids only on session tokens)."""
    return assign.Session(annotator["annotator_id"], annotator.get("study_id"), annotator.get("session_id"))


def wants_json(request: Request) -> bool:
    return "application/json" in request.headers.get("accept", "")


def create_app(batch_dir: Path, settings: ServeSettings | None = None, store: Store | None = None) -> Starlette:
    """The server for the batch in ``batch_dir``; its store is ``batch_dir/collect.sqlite``."""
    batch = load_batch(Path(batch_dir))
    store = store or Store(batch.folder / STORE_NAME, batch.batch_id)
    collector = Collector(batch, store, settings or ServeSettings())
    routes = [
        Route("/a/{token}", collector.page, methods=["GET"]),
        Route("/a/{token}/next.json", collector.next_json, methods=["GET"]),
        Route("/a/{token}/submit", collector.submit, methods=["POST"]),
        Route("/a/{token}/images/{name}", collector.image, methods=["GET"]),
        Route("/a", collector.refuse, methods=["GET", "POST"]),
        Route("/a/", collector.refuse, methods=["GET", "POST"]),
        Route("/p", collector.prolific, methods=["GET"]),
        Route("/admin", collector.admin, methods=["GET"]),
        Route("/admin/results.csv", collector.results_csv, methods=["GET"]),
        Route("/healthz", collector.health, methods=["GET"]),
    ]

    @asynccontextmanager
    async def lifespan(app: Starlette):
        yield
        store.close()

    app = Starlette(
        routes=routes, middleware=[Middleware(SecurityHeaders)], lifespan=lifespan, max_body_size=MAX_BODY_BYTES
    )
    app.state.collector = collector
    return app
