"""Runs: create, list, inspect, command, telemetry pages, the SSE stream and the recording.

Routes never touch a loop: they call the `RunManager`, whose worker applies commands between steps.
Blocking manager calls run in sync routes (FastAPI's thread pool), so the event loop stays free.
"""

from __future__ import annotations

import asyncio
import os
import re
from collections.abc import AsyncIterator, Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import StreamingResponse
from fastapi.sse import EventSourceResponse, format_sse_event

from cfdash.telemetry.store import encode

from ..commands import Command, InjectShift, Pause, Resume, Stop
from ..deps import ManagerDep, RunIdDep
from ..errors import storage_error
from ..limits import (
    MAX_LAST_EVENT_ID,
    MAX_LOCKSTEP_NAME,
    MAX_PAGE,
    MAX_STEP_INDEX,
    MAX_TELEMETRY_LIMIT,
    SSE_QUEUE,
)
from ..run import FINAL, StepEvent
from ..schemas import CommandDone, ErrorOut, RunCreate, RunPublic, ShiftAccepted, ShiftCreate, controller_enum

router = APIRouter(tags=["runs"])

ERRORS: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut}, 409: {"model": ErrorOut},
                                           422: {"model": ErrorOut}}


@router.post("/runs", status_code=201, response_model=RunPublic,
             responses={**ERRORS, 429: {"model": ErrorOut}})
def create_run(body: RunCreate, manager: ManagerDep,
               lockstep_with: Annotated[str, Query(max_length=MAX_LOCKSTEP_NAME, description=(
                   "also start a baseline run of this controller, stepped in lockstep"),
                   json_schema_extra=controller_enum)] = None) -> dict:   # type: ignore[assignment]
    """Start a run. `steps` omitted: the scenario's length; `steps: null`: until stopped."""
    ids = manager.create(body.to_run_spec(), lockstep_with=lockstep_with)
    return manager.get(ids[0])


@router.get("/runs", response_model=list[RunPublic])
def list_runs(manager: ManagerDep) -> list[dict]:
    """Every run the service remembers, oldest first (`metrics` as last computed)."""
    return manager.list()


@router.get("/runs/{run_id}", response_model=RunPublic, responses=ERRORS)
def get_run(run_id: RunIdDep, manager: ManagerDep) -> dict:
    """State, step `t`, SPEC section-4 metrics so far, the error of a failed run."""
    return manager.get(run_id)


@router.post("/runs/{run_id}/shifts", status_code=202, response_model=ShiftAccepted,
             responses=ERRORS)
def inject_shift(run_id: RunIdDep, body: ShiftCreate, manager: ManagerDep) -> dict:
    """Inject a shift (SPEC section 2, `at` optional: the next step). Returns the step it applies at."""
    return manager.command(run_id, InjectShift(body.to_shift()))


def _command(run_id: str, manager, cmd: Command) -> dict:
    manager.command(run_id, cmd)
    return {"id": run_id, "state": manager.get(run_id)["state"]}


@router.post("/runs/{run_id}/pause", response_model=CommandDone, responses=ERRORS)
def pause_run(run_id: RunIdDep, manager: ManagerDep) -> dict:
    """Pause a running run (409 otherwise)."""
    return _command(run_id, manager, Pause())


@router.post("/runs/{run_id}/resume", response_model=CommandDone, responses=ERRORS)
def resume_run(run_id: RunIdDep, manager: ManagerDep) -> dict:
    """Resume a paused run (409 otherwise)."""
    return _command(run_id, manager, Resume())


@router.post("/runs/{run_id}/stop", response_model=CommandDone, responses=ERRORS)
def stop_run(run_id: RunIdDep, manager: ManagerDep) -> dict:
    """Stop a running or paused run; returns once its telemetry and recording are closed."""
    return _command(run_id, manager, Stop())


@router.get("/runs/{run_id}/telemetry", responses={
    200: {"description": "step records (SPEC section 7), oldest first",
          "content": {"application/json": {"schema": {"type": "array", "items": {"type": "object"}}}}},
    **ERRORS})
def telemetry(run_id: RunIdDep, manager: ManagerDep,
              since: Annotated[int, Query(ge=0, le=MAX_STEP_INDEX, description="first step t")] = 0,
              limit: Annotated[int, Query(ge=1, le=MAX_TELEMETRY_LIMIT, description=f"at most this many (pages of at most {MAX_PAGE})")] = 1000,
              ) -> Response:
    """Step records t = since .. since+limit-1 that exist. `X-Next-Since` says where the next page starts."""
    lines = manager.telemetry_json(run_id, since, min(limit, MAX_PAGE))
    nxt = since + len(lines)
    return Response("[" + ",".join(lines) + "]", media_type="application/json",
                    headers={"X-Next-Since": str(nxt), "X-Run-T": str(manager.get(run_id)["t"])})


KEEPALIVE_S = 15.0
POLL_S = 0.25          # how soon a quiet stream notices that the service is stopping


def _sse(event: str, data: str, id: str | None = None) -> bytes:
    return format_sse_event(data_str=data, event=event, id=id)


SSE_EVENT_SCHEMA = {   # one event, as OpenAPI before 3.2 reads `schema` for an event stream
    "type": "object", "required": ["data"],
    "properties": {"event": {"type": "string", "enum": ["state", "step", "shift"]},
                   "data": {"type": "string", "contentMediaType": "application/json",
                            "description": "state: {id, state, t, error}; step: a step record (SPEC section 7); "
                                           "shift: the shift event ({t, at, target, ...}, replayed: true for "
                                           "those before the client came)"},
                   "id": {"type": "string", "description": "the step t (step events)"},
                   "retry": {"type": "integer"}}}


@router.get("/runs/{run_id}/stream", responses={
    200: {"description": "Server-Sent Events: `state`, `step` (id = t) and `shift`",
          "content": {"text/event-stream": {"schema": SSE_EVENT_SCHEMA}}}, **ERRORS, 429: {"model": ErrorOut}})
async def stream(run_id: RunIdDep, manager: ManagerDep, request: Request,
                 since: Annotated[int | None, Query(ge=0, le=MAX_STEP_INDEX,
                                                    description="replay the records from this step first")] = None,
                 last_event_id: Annotated[str | None, Header(max_length=MAX_LAST_EVENT_ID)] = None,
                 ) -> EventSourceResponse:
    """Server-Sent Events: `state` (first, and on every change), `step` (one record per step, id = t)
    and `shift` (those injected before the client connected come first, with `"replayed": true`).
    Ends after the run's final state. `since` (or a `Last-Event-ID` on reconnection)
    replays the stored records from that step before the live ones.

    The events are produced by our own generator inside FastAPI's `EventSourceResponse` (not a
    `yield` endpoint). The subscription is taken here, before the 200 goes out, so that the limit
    of streams per run is a 429 and never a 200 carrying an error; the generator's `finally` (or,
    if the response never starts, the subscription's finaliser) gives it back.
    """
    if since is None and last_event_id is not None and re.fullmatch(r"[0-9]{1,18}", last_event_id.strip()):
        since = int(last_event_id.strip()) + 1
    if since is not None:   # a storage fault is answered (503) before the 200 goes out
        await asyncio.to_thread(manager.telemetry_json, run_id, since, 1)
    sub = _Subscription(asyncio.get_running_loop())
    sub.unsubscribe = manager.subscribe(run_id, sub.on_event)   # RunLimitError (429) at the limit
    stopping = getattr(request.app.state, "shutting_down", None) or asyncio.Event()
    return EventSourceResponse(_events(manager, run_id, since, stopping, sub),
                               headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


class _Subscription:
    """One stream's subscription: its queue, fed from the run's worker thread, and its release
    (idempotent; also when it is collected without its response ever having started)."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self.q: asyncio.Queue = asyncio.Queue(maxsize=SSE_QUEUE)
        self.unsubscribe: Any = None

    def _put(self, item: tuple) -> None:
        if self.q.full():
            self.q.get_nowait()
        self.q.put_nowait(item)

    def on_event(self, event: str, data: Any) -> None:   # worker thread: cheap, hands over to the loop
        try:
            self.loop.call_soon_threadsafe(self._put, (event, data))
        except RuntimeError:   # the loop is closed (shutdown): nobody is listening any more
            self.close()

    def close(self) -> None:
        unsub, self.unsubscribe = self.unsubscribe, None
        if unsub is not None:
            unsub()

    def __del__(self) -> None:
        self.close()


async def _events(manager, run_id: str, since: int | None, stopping: asyncio.Event,
                  sub: _Subscription) -> AsyncIterator[bytes]:
    q = sub.q
    try:
        info = manager.get(run_id)
        yield _sse("state", encode({"id": run_id, "state": info["state"], "t": info["t"], "error": info["error"]}))
        for ev in info["shifts"]:   # shifts injected before this client came, marked as such
            yield _sse("shift", encode({**ev, "replayed": True}))
        seen_shifts = len(info["shifts"])
        last_t = -1
        if since is not None:
            pos = since
            while not stopping.is_set():
                page = await asyncio.to_thread(manager.telemetry_json, run_id, pos, 1000)
                for line in page:
                    yield _sse("step", line, str(pos))
                    pos += 1
                if len(page) < 1000:
                    break
            last_t = pos - 1
        if info["state"] in FINAL:
            return
        idle = 0.0
        while True:
            try:
                event, data = await asyncio.wait_for(q.get(), POLL_S)
            except TimeoutError:
                if stopping.is_set():   # the service is stopping: end now, not at uvicorn's timeout
                    return
                idle += POLL_S
                if idle >= KEEPALIVE_S:
                    idle = 0.0
                    yield b": ping\n\n"
                continue
            idle = 0.0
            if stopping.is_set():
                return
            if isinstance(data, StepEvent):
                t = data.record.t
                if t <= last_t:
                    continue
                last_t = t
                yield _sse("step", data.json, str(t))
            elif event == "shift" and seen_shifts > 0 and data in info["shifts"]:
                seen_shifts -= 1     # already sent above (it arrived between subscribe and get)
            else:
                yield _sse(event, encode(data))
                if event == "state" and data.get("state") in FINAL:
                    return
    finally:
        sub.close()


@router.get("/runs/{run_id}/recording.rrd", responses={
    200: {"description": "the run's Rerun recording, complete (it verifies), also while the run is live",
          "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}},
    **ERRORS})
def recording(run_id: RunIdDep, manager: ManagerDep) -> Response:
    """The .rrd file. For a live run, a snapshot of the steps so far, written on request, with its
    footer (so that `rerun rrd verify` and every reader accept it); the run's own file gets its
    footer when the run ends."""
    path, temporary = manager.recording_file(run_id)
    try:
        f = open(path, "rb")   # held open: the download survives the file being removed
    except OSError as e:
        raise storage_error(e, f"the recording of run {run_id}") from None
    finally:
        if temporary:
            try:
                os.remove(path)   # unlinked at once: nothing is left behind, whatever the client does
            except OSError:
                pass
    size = os.fstat(f.fileno()).st_size

    def chunks() -> Iterator[bytes]:
        with f:
            left = size
            while left > 0:
                b = f.read(min(1 << 20, left))
                if not b:
                    break
                left -= len(b)
                yield b

    return StreamingResponse(chunks(), media_type="application/octet-stream",
                             headers={"Content-Length": str(size),
                                      "Content-Disposition": f'attachment; filename="{run_id}.rrd"'})
