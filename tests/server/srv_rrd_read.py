"""Read a cfdash .rrd back with rerun's own reader (pyarrow only)."""

from __future__ import annotations

from rerun.chunk import RrdReader


def scalars_by_step(path: str, entity: str) -> dict[int, list[float]]:
    """{step: [values...]} of a Scalars entity."""
    out: dict[int, list[float]] = {}
    for ch in RrdReader(path).stream().to_chunks():
        if ch.entity_path != entity or ch.is_static:
            continue
        b = ch.to_record_batch()
        col = next(n for n in b.schema.names if n.endswith("Scalars:scalars"))
        for s, v in zip(b.column("step").to_pylist(), b.column(col).to_pylist(), strict=True):
            out[int(s)] = v
    return out


def entity_steps(path: str) -> dict[str, set[int]]:
    """entity path -> the steps it has rows at (non-static chunks with a `step` column)."""
    out: dict[str, set[int]] = {}
    for ch in RrdReader(path).stream().to_chunks():
        if ch.is_static:
            continue
        b = ch.to_record_batch()
        if "step" in b.schema.names:
            out.setdefault(ch.entity_path, set()).update(int(s) for s in b.column("step").to_pylist())
    return out


def text_logs(path: str, entity: str) -> list[str]:
    out: list[str] = []
    for ch in RrdReader(path).stream().to_chunks():
        if ch.entity_path != entity:
            continue
        b = ch.to_record_batch()
        for n in b.schema.names:
            if n.endswith("TextLog:text"):
                for v in b.column(n).to_pylist():
                    out.extend(v if isinstance(v, list) else [v])
    return out
