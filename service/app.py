"""The REST API (FastAPI; OpenAPI at /docs). Job lifecycle shaped after OGC API - Processes.

Every route is thin: validate (the engine's pydantic Spec, declared once), check the caller's rights and
limits, read or write the catalog, hand job ids to the dispatcher. Results are served from the HDF5 file
(source of truth) with a sha256 ETag and Range support.
"""
import csv
import datetime as dt
import hashlib
import io
import itertools
import json
import math
import os
import re
from typing import Annotated

import h5py
from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse as _StarletteJSONResponse
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import defer
from starlette.exceptions import HTTPException as StarletteHTTPException

from engine.spec import ECHO_LIMIT_CHARS, Spec, check_stage_times, did_you_mean, field_errors, json_safe

from .catalog import (ACTIVE, METRICS, STATUSES, UNREACHABLE, Catalog, Job, JobTag, Sweep, first_line,
                      indexed_fields, lock_user, now, tag_rows)
from .settings import Settings


class JSONResponse(_StarletteJSONResponse):
    """Starlette's JSON response, able to write every string a request can carry.

    JSON's ``"\\ud800"`` reads as a lone surrogate, a Python string that has no UTF-8 form; pydantic
    refuses it (``string_unicode``), but the 422 that echoes it, and a 404 or 422 naming a key or a path
    that holds one, failed to encode it and answered 500 instead. Here such a character is written back
    as the same escape (``backslashreplace`` writes it as backslash, u and four hex digits, as JSON
    does); it can only stand inside a JSON string, where the escape means what the request sent."""

    def render(self, content):
        return json.dumps(content, ensure_ascii=False, allow_nan=False, indent=None,
                          separators=(",", ":")).encode("utf-8", "backslashreplace")


#: The largest whole number a query's filter or page may hold: SQLite's and PostgreSQL's 64-bit
#: integers (above it, a 500 from the database driver until 2026-12-25).
SQL_INT_MAX = 2**63 - 1

#: A job's label, filterable with GET /jobs?tag=.
Tag = Annotated[str, Field(min_length=1, max_length=200)]


class JobRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    spec: Spec
    tags: list[Tag] = Field([], max_length=20, description="free labels to filter by, 1-200 characters each")


class SweepRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    base: dict = Field(description="a spec (JSON) that each combination starts from")
    parameters: dict[str, list] = Field(description="dotted spec path -> values; one job per combination",
                                        min_length=1)
    tags: list[Tag] = Field([], max_length=20, description="labels of every job of the sweep")


def _iso(t):
    return t.isoformat() if t else None


def status_document(job, base=""):
    href = f"{base}/jobs/{job.id}"
    links = [{"href": href, "rel": "self", "type": "application/json"}]
    if job.result_path:
        links += [{"href": f"{href}/results", "rel": "results", "type": "application/json"},
                  {"href": f"{href}/results/result.h5", "rel": "enclosure", "type": "application/x-hdf5"}]
    return {"jobID": job.id, "status": job.status, "progress": job.progress, "stage": job.stage,
            "message": job.message, "created": _iso(job.created), "started": _iso(job.started),
            "finished": _iso(job.finished), "updated": _iso(job.updated), "eta_s": job.eta_s,
            "attempts": job.attempts, "tags": job.tags, "sweepID": job.sweep_id,
            # The owner's earlier job of the same spec the progress and ETA are read by; null for
            # equal shares (no such job), or before the job's first attempt chose.
            "progress_read_by": job.progress_read_by or None,
            # The catalog's columns, so that a job reads the same alone as in a listing.
            "fibre_length_m": job.fibre_length_m, "fibre_count": job.fibre_count, "spheres": job.spheres,
            "metrics": {m: getattr(job, m) for m in METRICS}, "links": links}


def _set_path(document, path, value):
    keys = path.split(".")
    node = document
    for k in keys[:-1]:
        if isinstance(node, list):
            node = node[int(k)]
        else:
            node = node.setdefault(k, {})
    if isinstance(node, list):
        node[int(keys[-1])] = value
    else:
        node[keys[-1]] = value


def _sweep_loc(spec_loc, names, indices):
    """Where a sweep's request holds the value that an error at ``spec_loc`` (a path into one
    combination's spec) is about: the parameter value that was set at or above that path, as
    ["body", "parameters", name, index, *rest], where a client's form shows what the user typed; a
    field that no parameter sets is the base's, ["body", "base", *spec_loc]."""
    for name, index in zip(names, indices):
        keys = name.split(".")
        if [str(k) for k in spec_loc[:len(keys)]] == keys:
            return ["body", "parameters", name, index, *spec_loc[len(keys):]]
    return ["body", "base", *spec_loc]


class _BodyLimit:
    """ASGI middleware: 413 for request bodies above the limit (declared or streamed)."""

    def __init__(self, app, limit):
        self.app = app
        self.limit = limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or {}).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            return await self._reject(send)
        seen = 0

        async def limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge()
            return message
        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._reject(send)

    async def _reject(self, send):
        body = json.dumps({"detail": f"request body above the limit of {self.limit} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


def request_fingerprint(**request):
    """SHA-256 (hex) of what a POST asks for, its parts named: for /jobs the spec after defaults
    (``spec``, a dict) and its ``tags`` in order, so that two bodies that differ only in spelling a
    default out are the same request; for /sweeps its ``base``, ``parameters`` and ``tags`` as sent."""
    text = json.dumps(request, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _advisories_of_stored(document):
    """The advisories of a job's stored spec; a spec accepted by an earlier build that this one refuses
    (a check added since) says so instead of failing the request: its worker will refuse it by name."""
    try:
        return Spec.model_validate(document).advisories()
    except ValidationError as err:
        first = field_errors(err.errors(include_url=False), document)[0]
        return [f"this server's engine now refuses the job's spec: {'.'.join(map(str, first['loc']))}: "
                f"{first['msg']}"]


def request_errors(errors, body, model=None):
    """A request's validation errors for a 422 body: those inside ``body["spec"]`` placed and worded by
    ``engine.spec.field_errors``, the others with their input made JSON-safe the same way; an unknown
    key of the body names the closest of ``model``'s fields (the route's request model)."""
    spec = body.get("spec") if isinstance(body, dict) else None
    out = []
    for error in errors:
        loc = list(error["loc"])
        if loc[:2] == ["body", "spec"]:
            (placed,) = field_errors([{**error, "loc": loc[2:]}], spec)
            out.append({**placed, "loc": ["body", "spec", *placed["loc"]]})
        else:
            # a missing key's input is the object it is missing from: the whole body, for a key of it
            echo = None if error["type"] == "missing" else json_safe(jsonable_encoder(error.get("input")))
            msg = error["msg"]
            if error["type"] == "extra_forbidden" and model is not None and len(loc) == 2 and loc[0] == "body":
                msg += did_you_mean(str(loc[1]), model.model_fields)
            out.append({"loc": loc, "msg": msg, "type": error["type"],
                        "input": echo if len(json.dumps(echo)) <= ECHO_LIMIT_CHARS else None})
    return out


def known_query_parameters(request: Request):
    """422 for a query parameter the route does not take. FastAPI ignores one: ``GET
    /jobs?stauts=running`` answered every job, a wrong answer that looks right (2026-12-25). Each
    unknown name is an error at ["query", name], naming the closest parameter the route has."""
    route = request.scope.get("route")
    if route is None or not hasattr(route, "dependant"):
        return
    allowed = _query_parameter_names(route.dependant)
    unknown = [name for name in request.query_params if name not in allowed]
    if unknown:
        raise HTTPException(422, [{"loc": ["query", name], "input": request.query_params[name],
                                   "msg": "not a query parameter of this route"
                                          + (did_you_mean(name, allowed) or
                                             (f"; it takes {', '.join(sorted(allowed))}" if allowed
                                              else "; it takes none"))}
                                  for name in dict.fromkeys(unknown)])


def _query_parameter_names(dependant):
    """The query parameters of a route's ``dependant``, its dependencies' included."""
    names = {param.alias for param in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_parameter_names(sub)
    return names


def create_app(settings: Settings | None = None, dispatcher=None):
    """The API on ``settings``' catalog. ``dispatcher(job_id)`` queues a job (Celery or embedded)."""
    settings = settings or Settings()
    catalog = Catalog(settings.database_url)
    app = FastAPI(title="fibredem", version="0.1.0", default_response_class=JSONResponse,
                  dependencies=[Depends(known_query_parameters)],
                  description="DEM simulations of fibre networks: submit a spec, follow the job, fetch results.")
    app.state.settings = settings
    app.state.catalog = catalog
    app.state.dispatch = dispatcher or (lambda job_id: None)
    app.add_middleware(_BodyLimit, limit=settings.max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def unprocessable(request, exc):
        """422 with each error at its place in the body: a spec's errors as ``engine.spec.field_errors``
        words them (the same as ``fibredem validate``), and every input JSON can carry. FastAPI's own
        handler answered 500 for a NaN in a spec (Python's JSON reader takes NaN, the response's
        writer refuses it) and echoed a whole spec back for a check across its fields."""
        route = request.scope.get("route")         # its path as declared, whatever the app is mounted under
        model = {"/jobs": JobRequest, "/sweeps": SweepRequest}.get(getattr(route, "path", None))
        return JSONResponse(status_code=422, content={"detail": request_errors(exc.errors(), exc.body, model)})

    async def catalog_unreachable(request, exc):
        """The catalog's database cannot be reached (catalog.UNREACHABLE): a 503 to try again later,
        where it was a 500 with nothing said (2026-12-25). Nothing half-done stays: every route
        writes in one transaction, rolled back by the error."""
        reason = first_line(getattr(exc, "orig", None) or exc)
        return JSONResponse({"detail": f"the catalog cannot be reached ({reason}); try again later"},
                            status_code=503, headers={"Retry-After": "10"})
    for kind in UNREACHABLE:
        app.add_exception_handler(kind, catalog_unreachable)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request, exc):
        """FastAPI's own handler (``fastapi.exception_handlers.http_exception_handler``) with this
        module's JSONResponse: a 404 naming a path, or a 422 a key, may hold any string."""
        if exc.status_code in (204, 304) or exc.status_code < 200:
            return Response(status_code=exc.status_code, headers=exc.headers)
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)

    def user(authorization: str | None = Header(None)):
        if not settings.auth:
            return catalog.local_user()
        if not authorization or not authorization.lower().startswith("bearer "):
            raise HTTPException(401, "missing bearer token (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})
        found = catalog.user_for_token(authorization.split(None, 1)[1].strip())
        if found is None:
            raise HTTPException(401, "unknown token", headers={"WWW-Authenticate": "Bearer"})
        return found

    def own_job(session, job_id, owner):
        job = session.get(Job, job_id)
        if job is None or job.owner_id != owner.id:
            raise HTTPException(404, f"no job {job_id}")     # another user's job does not exist for you
        return job

    def check_limits(spec, loc_of=lambda path: ["body", "spec", *path], combination=None):
        """422 for a spec above this server's limits; ``loc_of``: a path into the spec as the request's
        loc; ``combination``: the sweep values that made it, named in the message as a sweep's
        validation errors name them."""
        after = f" (with {combination})" if combination else ""
        n = spec.sphere_count()
        if n is not None and n > settings.max_spheres:
            raise HTTPException(422, [{"loc": loc_of(["network"]), "input": n,
                                       "msg": f"{n} spheres is above this server's limit of "
                                              f"{settings.max_spheres}{after}"}])
        # A stage in steps under an automatic dt is checked by the worker once dt is known (the job
        # fails before it compiles or runs: engine.runner.make_simulation).
        try:
            check_stage_times(spec.protocol, None if spec.numerics.dt == "auto" else spec.numerics.dt,
                              settings.max_simulated_time_s)
        except ValueError as err:
            path, msg = str(err).split(": ", 1)
            k, name = path.split(".")[1:]
            raise HTTPException(422, [{"loc": loc_of(["protocol", int(k), name]),
                                       "input": getattr(spec.protocol[int(k)], name), "msg": msg + after}])
        if spec.network.kind == "result":
            raise HTTPException(422, [{"loc": loc_of(["network", "kind"]), "input": "result",
                                       "msg": "result networks read server files: submit the network "
                                              f"explicitly{after}"}])

    def check_quota(session, owner, adding=1):
        """429 where ``adding`` jobs would take ``owner`` above the quota. The caller holds
        ``lock_user`` from before this count until its insert commits."""
        active = session.scalar(select(func.count()).select_from(Job).where(
            Job.owner_id == owner.id, Job.status.in_(ACTIVE)))
        if active + adding > settings.max_queued_per_user:
            raise HTTPException(429, f"{active} jobs queued or running; the quota is {settings.max_queued_per_user}")

    def new_job(session, owner, spec, tags, spec_json=None, **extra):
        job = Job(owner_id=owner.id, spec=spec_json or json.loads(spec.model_dump_json()), tags=tags,
                  tag_rows=tag_rows(tags), **indexed_fields(spec), **extra)
        session.add(job)
        return job

    def replay(existing, idempotency_key, request_sha256):
        """The answer to a key sent again: its job (200), if the request is the one it was first sent
        with (draft-ietf-httpapi-idempotency-key-header-06, "Error Scenarios": a key reused with
        another payload is a 422). A job submitted before its request was kept is answered as it was."""
        if existing.request_sha256 is not None and existing.request_sha256 != request_sha256:
            raise HTTPException(422, [{"loc": ["header", "idempotency-key"], "input": idempotency_key,
                                       "msg": f"already used for job {existing.id}, which was submitted with "
                                              "another spec or other tags: a new job needs a new key"}])
        doc = {**status_document(existing), "advisories": _advisories_of_stored(existing.spec)}
        return JSONResponse(doc, status_code=200, headers={"Location": f"/jobs/{existing.id}"})

    def queue(job_ids, sweep_id=None):
        """Hand the new jobs to the dispatcher. A queue that cannot take them (the broker down) left
        them stored as accepted with no worker ever to hear of them, behind a 500; and a client that
        sent its Idempotency-Key again was answered with the stranded job (2026-12-25). Now the jobs
        (and their sweep) are removed again and the answer is a 503 to try later: nothing is stored
        that will not run. (A job handed on before the failure finds itself gone and is not run.)"""
        try:
            for job_id in job_ids:
                app.state.dispatch(job_id)
        except Exception as err:
            with catalog.session() as s, s.begin():
                for job_id in job_ids:
                    job = s.get(Job, job_id)
                    if job is not None:
                        s.delete(job)
                s.flush()
                if sweep_id is not None and (sw := s.get(Sweep, sweep_id)) is not None:
                    s.delete(sw)
            raise HTTPException(503, f"the job queue cannot be reached ({type(err).__name__}: {first_line(err)}); "
                                     "nothing was stored: submit again later",
                                headers={"Retry-After": "30"})

    @app.post("/jobs", status_code=201)
    def submit(body: JobRequest, request: Request, owner=Depends(user),
               idempotency_key: str | None = Header(None, max_length=200)):
        check_limits(body.spec)
        spec_json = json.loads(body.spec.model_dump_json())
        request_sha256 = request_fingerprint(spec=spec_json, tags=list(body.tags)) if idempotency_key else None

        def with_key(s):
            return s.scalar(select(Job).where(Job.owner_id == owner.id, Job.idempotency_key == idempotency_key))
        try:
            with catalog.session() as s, s.begin():
                lock_user(s, owner.id)
                if idempotency_key and (existing := with_key(s)) is not None:
                    return replay(existing, idempotency_key, request_sha256)
                check_quota(s, owner)
                job = new_job(s, owner, body.spec, body.tags, spec_json=spec_json,
                              idempotency_key=idempotency_key, request_sha256=request_sha256)
                s.flush()
                # Valid but doubtful settings (engine.spec.Spec.advisories), said where the user still acts.
                doc = {**status_document(job), "advisories": body.spec.advisories()}
                job_id = job.id
        except IntegrityError:
            # The same key sent twice at once: the other request inserted its job between this one's
            # look and its insert (the unique owner and key refused this one's). That job is the answer.
            if not idempotency_key:
                raise
            with catalog.session() as s:
                existing = with_key(s)
                if existing is None:
                    raise
                return replay(existing, idempotency_key, request_sha256)
        queue([job_id])
        return JSONResponse(doc, status_code=201, headers={"Location": f"/jobs/{job_id}"})

    @app.get("/jobs/{job_id}")
    def job_status(job_id: str, owner=Depends(user)):
        with catalog.session() as s:
            return status_document(own_job(s, job_id, owner))

    metric_pattern = re.compile(r"^([a-z_0-9]+):([^:]*):([^:]*)$")

    @app.get("/jobs")
    def list_jobs(owner=Depends(user), status: list[str] = Query([]),
                  tag: list[str] = Query([], description="jobs carrying this tag; repeated, jobs carrying all"),
                  created_after: str | None = None, created_before: str | None = None,
                  fibre_length_min: float | None = Query(None, allow_inf_nan=False),
                  fibre_length_max: float | None = Query(None, allow_inf_nan=False),
                  fibre_count: int | None = Query(None, ge=0, le=SQL_INT_MAX), adhesion: bool | None = None,
                  spheres_min: int | None = Query(None, ge=0, le=SQL_INT_MAX),
                  spheres_max: int | None = Query(None, ge=0, le=SQL_INT_MAX),
                  metric: list[str] = Query([], description="NAME:MIN:MAX (either bound may be empty)"),
                  sort: str = "-created", limit: int = Query(50, ge=1, le=500),
                  offset: int = Query(0, ge=0, le=SQL_INT_MAX)):
        q = select(Job).where(Job.owner_id == owner.id)
        for st in status:
            if st not in STATUSES:
                raise HTTPException(422, [{"loc": ["query", "status"], "input": st, "msg": f"one of {STATUSES}"}])
        if status:
            q = q.where(Job.status.in_(status))
        for one in dict.fromkeys(tag):
            q = q.where(Job.id.in_(select(JobTag.job_id).where(JobTag.tag == one)))
        for name, value, op in (("created_after", created_after, "ge"), ("created_before", created_before, "le")):
            if value is not None:
                try:
                    t = dt.datetime.fromisoformat(value)
                except ValueError:
                    raise HTTPException(422, [{"loc": ["query", name], "input": value, "msg": "ISO 8601 time"}])
                try:
                    t = t.replace(tzinfo=dt.timezone.utc) if t.tzinfo is None else t.astimezone(dt.timezone.utc)
                except OverflowError:           # 0001-01-01T00:00+01:00 is in the year 0
                    raise HTTPException(422, [{"loc": ["query", name], "input": value,
                                               "msg": "a time from 0001-01-01 to 9999-12-31 in UTC"}])
                q = q.where(Job.created >= t if op == "ge" else Job.created <= t)
        if fibre_length_min is not None:
            q = q.where(Job.fibre_length_m >= fibre_length_min)
        if fibre_length_max is not None:
            q = q.where(Job.fibre_length_m <= fibre_length_max)
        if fibre_count is not None:
            q = q.where(Job.fibre_count == fibre_count)
        if adhesion is not None:
            q = q.where(Job.adhesion == adhesion)
        if spheres_min is not None:
            q = q.where(Job.spheres >= spheres_min)
        if spheres_max is not None:
            q = q.where(Job.spheres <= spheres_max)
        for m in metric:
            match = metric_pattern.match(m)
            if not match or match.group(1) not in METRICS:
                raise HTTPException(422, [{"loc": ["query", "metric"], "input": m,
                                           "msg": f"NAME:MIN:MAX with NAME one of {METRICS}"}])
            column = getattr(Job, match.group(1))
            try:
                lo = float(match.group(2)) if match.group(2) else None
                hi = float(match.group(3)) if match.group(3) else None
            except ValueError:
                lo = hi = math.nan
            if not all(b is None or math.isfinite(b) for b in (lo, hi)):
                # (NaN orders above every number in PostgreSQL and as NULL in SQLite.)
                raise HTTPException(422, [{"loc": ["query", "metric"], "input": m,
                                           "msg": "bounds must be finite numbers"}])
            if lo is not None:
                q = q.where(column >= lo)
            if hi is not None:
                q = q.where(column <= hi)
        key = sort.lstrip("-")
        sortable = ("created", "updated", "progress", "status", "fibre_length_m", "fibre_count", "spheres") + METRICS
        if key not in sortable:
            raise HTTPException(422, [{"loc": ["query", "sort"], "input": sort, "msg": f"one of {sortable}"}])
        column = getattr(Job, key)
        q = q.order_by(column.desc() if sort.startswith("-") else column.asc(), Job.id)
        with catalog.session() as s:
            # The filters, the count and the page are SQL: a page reads its rows only, and not their
            # specs and summaries, which its documents do not show.
            total = s.scalar(select(func.count()).select_from(q.order_by(None).subquery()))
            page = s.scalars(q.options(defer(Job.spec), defer(Job.summary), defer(Job.sweep_values))
                             .limit(limit).offset(offset)).all()
            items = []
            for j in page:
                items.append(status_document(j))
        return {"jobs": items, "total": total, "limit": limit, "offset": offset}

    def finished_result(s, job_id, owner):
        job = own_job(s, job_id, owner)
        if not job.result_path:
            raise HTTPException(409, f"job {job_id} has no result file yet (status {job.status})")
        if not os.path.exists(job.result_path):
            # Written, then removed from the data directory (by hand, or a clean-up): not "yet".
            raise HTTPException(410, f"job {job_id}'s result file is gone from the server "
                                     f"(status {job.status}); submit the spec again to recompute it")
        return job

    @app.get("/jobs/{job_id}/results")
    def results(job_id: str, owner=Depends(user)):
        with catalog.session() as s:
            job = finished_result(s, job_id, owner)
            base = f"/jobs/{job_id}/results"
            plots = sorted(p for p in os.listdir(os.path.dirname(job.result_path)) if p.endswith(".png"))
            return {"jobID": job_id, "status": job.status, "summary": job.summary,
                    "sha256": job.result_sha256, "bytes": job.result_bytes,
                    "links": {"hdf5": f"{base}/result.h5", "curves_json": f"{base}/curves?format=json",
                              "curves_csv": f"{base}/curves?format=csv",
                              "plots": [f"{base}/plots/{p}" for p in plots]}}

    @app.get("/jobs/{job_id}/results/result.h5")
    def download(job_id: str, owner=Depends(user), range_header: str | None = Header(None, alias="range"),
                 if_none_match: str | None = Header(None)):
        with catalog.session() as s:
            job = finished_result(s, job_id, owner)
            path, size, etag = job.result_path, job.result_bytes, f'"{job.result_sha256}"'
        if if_none_match == etag:
            return Response(status_code=304, headers={"ETag": etag})
        start, end, status = 0, size - 1, 200
        if range_header:
            match = re.match(r"bytes=(\d*)-(\d*)$", range_header.strip())
            if not match or (not match.group(1) and not match.group(2)):
                raise HTTPException(416, "Range must be bytes=START-END", headers={"Content-Range": f"bytes */{size}"})
            if match.group(1):
                start = int(match.group(1))
                end = min(int(match.group(2)), size - 1) if match.group(2) else size - 1
            else:
                start = max(size - int(match.group(2)), 0)
            if start > end or start >= size:
                raise HTTPException(416, "range not satisfiable", headers={"Content-Range": f"bytes */{size}"})
            status = 206

        def body():
            with open(path, "rb") as f:
                f.seek(start)
                left = end - start + 1
                while left > 0:
                    block = f.read(min(1 << 20, left))
                    if not block:
                        break
                    left -= len(block)
                    yield block
        headers = {"ETag": etag, "Content-Length": str(end - start + 1), "Accept-Ranges": "bytes",
                   "Content-Disposition": f'attachment; filename="{job_id}.h5"'}
        if status == 206:
            headers["Content-Range"] = f"bytes {start}-{end}/{size}"
        return StreamingResponse(body(), status_code=status, media_type="application/x-hdf5", headers=headers)

    @app.get("/jobs/{job_id}/results/curves")
    def curves(job_id: str, owner=Depends(user), format: str = Query("json", pattern="^(json|csv)$")):
        with catalog.session() as s:
            job = finished_result(s, job_id, owner)
            path = job.result_path
        with h5py.File(path, "r") as f:
            names = json.loads(f["curves"].attrs["columns"])
            cols = {k: f["curves"][k][()].tolist() for k in names}
        if format == "json":
            clean = {k: [None if (isinstance(x, float) and not math.isfinite(x)) else x for x in v]
                     for k, v in cols.items()}
            return clean
        out = io.StringIO()
        writer = csv.writer(out)
        writer.writerow(names)
        writer.writerows(zip(*[cols[k] for k in names]))
        return Response(out.getvalue(), media_type="text/csv")

    @app.get("/jobs/{job_id}/results/plots/{name}")
    def plot(job_id: str, name: str, owner=Depends(user)):
        if not re.fullmatch(r"[A-Za-z0-9_.-]+\.png", name):
            raise HTTPException(404, f"no plot {name}")
        with catalog.session() as s:
            job = finished_result(s, job_id, owner)
            path = os.path.join(os.path.dirname(job.result_path), name)
        if not os.path.exists(path):
            raise HTTPException(404, f"no plot {name}")
        with open(path, "rb") as f:
            return Response(f.read(), media_type="image/png")

    @app.delete("/jobs/{job_id}")
    def cancel(job_id: str, owner=Depends(user)):
        with catalog.session() as s, s.begin():
            job = own_job(s, job_id, owner)
            checkpoint = settings.checkpoint_path(job.id)
            resumable = os.path.exists(checkpoint)
            if job.status == "accepted" and resumable:
                job.cancel_requested = True     # a suspended job: a worker writes what its checkpoint holds
                job.message = "cancel requested; the results computed so far are being written"
                job.updated = now()
            elif job.status == "accepted":
                job.status = "dismissed"
                job.cancel_requested = True
                job.message = "cancelled before it started"
                job.finished = job.updated = now()
            elif job.status == "running":
                job.cancel_requested = True     # the worker stops after its current chunk
                job.message = "cancel requested"
                job.updated = now()
            else:
                job.status = "dismissed"
                job.updated = now()
                if resumable:       # a failed job's kept checkpoint: its owner will not resume it now
                    try:
                        os.unlink(checkpoint)
                    except FileNotFoundError:
                        pass
            return status_document(job)

    @app.post("/jobs/{job_id}/resume")
    def resume(job_id: str, owner=Depends(user)):
        """A failed job whose checkpoint the server kept (its result file was refused by a full disk,
        or its worker failed on an internal error) queued again: a worker resumes it from that
        checkpoint and writes its result. Such a job's message told its owner the checkpoint was
        there, and nothing could use it but an operator by hand (2026-12-25)."""
        with catalog.session() as s, s.begin():
            lock_user(s, owner.id)
            job = own_job(s, job_id, owner)
            checkpoint = settings.checkpoint_path(job.id)
            if job.status != "failed":
                raise HTTPException(409, f"job {job_id} is {job.status}: only a failed job can be resumed")
            if job.attempts > settings.max_attempts:
                # (Its attempt numbers may be held by workers that were only slow: none is reused.)
                raise HTTPException(409, f"job {job_id} gave up after {settings.max_attempts} attempts, its "
                                         "worker lost each time: submit its spec again")
            if not os.path.exists(checkpoint):
                raise HTTPException(409, f"job {job_id} failed with no checkpoint kept on the server, so "
                                         "there is nothing to resume from: submit its spec again")
            check_quota(s, owner)
            before = {"message": job.message, "finished": job.finished, "cancel_requested": job.cancel_requested}
            job.status = "accepted"
            job.cancel_requested = False    # (asked before it failed: resuming is the owner's later word)
            job.attempts -= 1       # the attempt ended with its run whole: not a lost one (as a suspension)
            job.message = "resumed by its owner: a worker resumes it from its checkpoint"
            job.finished = None
            job.updated = now()
        try:
            app.state.dispatch(job_id)
        except Exception as err:
            # As a submission the queue refused: nothing stays queued that will not run.
            with catalog.session() as s, s.begin():
                job = s.get(Job, job_id, with_for_update=True)
                if job is not None and job.status == "accepted":
                    job.status = "failed"
                    job.attempts += 1
                    job.message, job.finished = before["message"], before["finished"]
                    job.cancel_requested = before["cancel_requested"]
                    job.updated = now()
            raise HTTPException(503, f"the job queue cannot be reached ({type(err).__name__}: {first_line(err)}); "
                                     "the job stays failed with its checkpoint: resume it later",
                                headers={"Retry-After": "30"})
        with catalog.session() as s:
            return status_document(s.get(Job, job_id))

    def sweep_document(sw, job_ids):
        return {"sweepID": sw.id, "jobs": job_ids}

    def replay_sweep(s, existing, idempotency_key, request_sha256):
        """A sweep's key sent again: as ``replay`` for a job, its sweep and jobs (200; the jobs in its
        table's order, GET /sweeps/{id}), or a 422 for a key first sent with another request."""
        if existing.request_sha256 != request_sha256:
            raise HTTPException(422, [{"loc": ["header", "idempotency-key"], "input": idempotency_key,
                                       "msg": f"already used for sweep {existing.id}, which was submitted with "
                                              "another base, other parameters or other tags: a new sweep needs "
                                              "a new key"}])
        ids = list(s.scalars(select(Job.id).where(Job.sweep_id == existing.id).order_by(Job.created, Job.id)))
        return JSONResponse(sweep_document(existing, ids), status_code=200,
                            headers={"Location": f"/sweeps/{existing.id}"})

    @app.post("/sweeps", status_code=201)
    def sweep(body: SweepRequest, owner=Depends(user),
              idempotency_key: str | None = Header(None, max_length=200)):
        names = list(body.parameters)
        for n in names:
            if not body.parameters[n]:
                raise HTTPException(422, [{"loc": ["body", "parameters", n], "input": [],
                                           "msg": "at least one value (an empty list makes no combination)"}])
        # Counted before they are made: 20 parameters of 50 values each fit in a request and are
        # 50^20 combinations, which the list of them tried to hold (2026-12-25).
        count = math.prod(len(body.parameters[n]) for n in names)
        if count > settings.max_sweep_jobs:
            raise HTTPException(422, [{"loc": ["body", "parameters"], "input": count,
                                       "msg": f"{count} combinations; at most {settings.max_sweep_jobs}"}])
        specs = []
        for indices in itertools.product(*[range(len(body.parameters[n])) for n in names]):
            values = [body.parameters[n][i] for n, i in zip(names, indices)]
            document = json.loads(json.dumps(body.base))
            try:
                for n, i, v in zip(names, indices, values):
                    _set_path(document, n, v)
            except (KeyError, IndexError, ValueError, TypeError) as err:
                raise HTTPException(422, [{"loc": ["body", "parameters", n, i], "input": v,
                                           "msg": f"cannot set {n}: {err}"}])
            try:
                spec = Spec.model_validate(document)
            except ValidationError as err:
                raise HTTPException(422, [{**e, "loc": _sweep_loc(e["loc"], names, indices),
                                           "msg": e["msg"] + f" (with {dict(zip(names, values))})"}
                                          for e in field_errors(err.errors(include_url=False), document)])
            check_limits(spec, loc_of=lambda path: _sweep_loc(path, names, indices),
                         combination=dict(zip(names, values)))
            specs.append((spec, dict(zip(names, values))))
        # A client that lost the answer to its POST (a timeout, a dropped connection) and sent it again
        # made the whole sweep twice; with a key it gets the first one back.
        request_sha256 = request_fingerprint(base=body.base, parameters=body.parameters,
                                             tags=list(body.tags)) if idempotency_key else None
        with catalog.session() as s, s.begin():
            lock_user(s, owner.id)       # (also orders a key sent twice at once: the second finds the first)
            if idempotency_key and (existing := s.scalar(select(Sweep).where(
                    Sweep.owner_id == owner.id, Sweep.idempotency_key == idempotency_key))) is not None:
                return replay_sweep(s, existing, idempotency_key, request_sha256)
            check_quota(s, owner, adding=len(specs))
            sw = Sweep(owner_id=owner.id, parameters=body.parameters, idempotency_key=idempotency_key,
                       request_sha256=request_sha256)
            s.add(sw)
            s.flush()
            jobs = [new_job(s, owner, spec, body.tags, sweep_id=sw.id, sweep_values=values)
                    for spec, values in specs]
            s.flush()
            doc = sweep_document(sw, [j.id for j in jobs])
        queue(doc["jobs"], doc["sweepID"])
        return JSONResponse(doc, status_code=201, headers={"Location": f"/sweeps/{doc['sweepID']}"})

    @app.get("/sweeps/{sweep_id}")
    def sweep_table(sweep_id: str, owner=Depends(user)):
        with catalog.session() as s:
            sw = s.get(Sweep, sweep_id)
            if sw is None or sw.owner_id != owner.id:
                raise HTTPException(404, f"no sweep {sweep_id}")
            jobs = s.scalars(select(Job).where(Job.sweep_id == sweep_id).order_by(Job.created, Job.id)).all()
            rows = [{"jobID": j.id, "status": j.status, "progress": j.progress, **(j.sweep_values or {}),
                     **{m: getattr(j, m) for m in METRICS}} for j in jobs]
        return {"sweepID": sweep_id, "parameters": sw.parameters, "columns": list(rows[0]) if rows else [],
                "rows": rows}

    return app
