"""The sink protocol: what the closed loop hands each step record to.

A sink is any callable taking one step record (a plain JSON-able dict, SPEC section 7). It may also
have `on_shift(event)` (told when a shift is injected; `event` is `{"t": now, **shift.to_dict()}`) and
`close()` (flush and release files; idempotent).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable


@runtime_checkable
class StepSink(Protocol):
    def __call__(self, record: dict) -> None: ...


def close_quietly(sink: object) -> Exception | None:
    """Call `sink.close()` if it has one; return the exception instead of raising it."""
    close = getattr(sink, "close", None)
    if close is None:
        return None
    try:
        close()
    except Exception as e:  # noqa: BLE001 - closing must go on for the other sinks
        return e
    return None
