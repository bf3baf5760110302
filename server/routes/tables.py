"""A run's per-step table: `GET /runs/{id}/telemetry.parquet` and `/runs/{id}/telemetry.csv`.

The same flat columns as `cfdash run --out` and `cfdash export` (`cfdash.tables`, docs/tables.md),
read through the manager's public `telemetry_json` (the run's stored records), so a live run gives
the steps recorded so far. `since` and `limit` select rows as for `GET /runs/{id}/telemetry`;
`X-Next-Since` says where the next page starts.
"""

from __future__ import annotations

import io
from typing import Annotated, Any

from fastapi import APIRouter, Query, Response

from cfdash.core.records import decode_records
from cfdash.tables import to_arrow

from ..deps import ManagerDep, RunIdDep
from ..limits import MAX_PAGE, MAX_STEP_INDEX, MAX_TELEMETRY_LIMIT
from ..schemas import ErrorOut

router = APIRouter(tags=["runs"])

ERRORS: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut}, 422: {"model": ErrorOut}}
SinceQ = Annotated[int, Query(ge=0, le=MAX_STEP_INDEX, description="first step t")]
LimitQ = Annotated[int, Query(ge=1, le=MAX_TELEMETRY_LIMIT, description="at most this many rows")]


def _table_bytes(manager: Any, run_id: str, since: int, limit: int, fmt: str) -> tuple[bytes, int]:
    lines: list[str] = []
    pos = since
    while len(lines) < limit:
        page = manager.telemetry_json(run_id, pos, min(MAX_PAGE, limit - len(lines)))
        lines += page
        pos += len(page)
        if not page:
            break
    table = to_arrow(decode_records("\n".join(lines)))
    buf = io.BytesIO()
    if fmt == "parquet":
        import pyarrow.parquet as pq

        pq.write_table(table, buf)
    else:
        import pyarrow.csv as pcsv

        pcsv.write_csv(table, buf)
    return buf.getvalue(), since + len(lines)


def _response(data: bytes, nxt: int, media: str, name: str) -> Response:
    return Response(data, media_type=media, headers={"X-Next-Since": str(nxt),
                                                    "Content-Disposition": f'attachment; filename="{name}"'})


@router.get("/runs/{run_id}/telemetry.parquet", responses={
    200: {"description": "the per-step table (docs/tables.md) as Parquet",
          "content": {"application/vnd.apache.parquet": {"schema": {"type": "string", "format": "binary"}}}},
    **ERRORS})
def telemetry_parquet(run_id: RunIdDep, manager: ManagerDep, since: SinceQ = 0,
                      limit: LimitQ = MAX_TELEMETRY_LIMIT) -> Response:
    """The run's steps t = since .. since+limit-1 that exist, one row each, as a Parquet file."""
    data, nxt = _table_bytes(manager, run_id, since, limit, "parquet")
    return _response(data, nxt, "application/vnd.apache.parquet", f"{run_id}.parquet")


@router.get("/runs/{run_id}/telemetry.csv", responses={
    200: {"description": "the per-step table (docs/tables.md) as CSV",
          "content": {"text/csv": {"schema": {"type": "string"}}}},
    **ERRORS})
def telemetry_csv(run_id: RunIdDep, manager: ManagerDep, since: SinceQ = 0,
                  limit: LimitQ = MAX_TELEMETRY_LIMIT) -> Response:
    """The run's steps t = since .. since+limit-1 that exist, one row each, as CSV with a header."""
    data, nxt = _table_bytes(manager, run_id, since, limit, "csv")
    return _response(data, nxt, "text/csv", f"{run_id}.csv")
