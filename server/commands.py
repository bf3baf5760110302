"""What a run can be told, one frozen type per kind; its worker applies them between two steps.

    manager.command(run_id, Pause())                         -> {"state": "paused"}
    manager.command(run_id, InjectShift(shift))              -> {"applies_at": t}

The worker dispatches on the type (`match`), never on a string.
"""

from __future__ import annotations

from dataclasses import dataclass

from cfdash.core.scenario import Shift


@dataclass(frozen=True, slots=True)
class Pause:
    """Pause a running run (409 otherwise)."""


@dataclass(frozen=True, slots=True)
class Resume:
    """Resume a paused run (409 otherwise)."""


@dataclass(frozen=True, slots=True)
class Stop:
    """Stop a running or paused run; answered once its files are closed."""


@dataclass(frozen=True, slots=True)
class InjectShift:
    """Schedule a shift (`shift.at` in the past: the next step)."""

    shift: Shift


Command = Pause | Resume | Stop | InjectShift
COMMANDS: tuple[type, ...] = (Pause, Resume, Stop, InjectShift)
