"""The live Viser panel: watch a run, start one, pause/resume/stop it, inject shifts, compare.

    panel = start_panel(manager, "127.0.0.1", 8080, "http://127.0.0.1:8000")
    ...
    panel.stop()

Layout: the control panel (docked right) holds the run picker, the start form, the shift form and
the view settings; a second panel (docked left) holds six live uPlot charts; the 3-D scene in the
middle is a top-down 2-D phase plane (x1 right, x2 up) with the constraint box, the tightened box,
the true state and its trail, the estimate with its magnified 95 % belief ellipse, and the plan.

Threads (viser: tab removal and other structure changes are not thread-safe):
- viser's callback threads only call the RunManager (the same commands as HTTP: `create`, `command`)
  and set a few plain attributes (the wanted selection, view settings);
- the run's worker thread calls `_Feed._on_event`, which only appends to a bounded deque;
- one updater thread (`_loop`, ~15 Hz) does every GUI change after construction: it switches feeds,
  refreshes the run list, and pushes chart data and scene geometry.
"""

from __future__ import annotations

import functools
import json
import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from cfdash.core import registry
from cfdash.core.records import StepRecord, decode_records
from cfdash.core.scenario import A2, C0, DC_OBS, PAPER_SCENARIOS, parse_scenario

from . import panel_views as pv
from .commands import Command, InjectShift, Pause, Resume, Stop
from .run import FINAL, StepEvent
from .schemas import live_shift, run_spec

log = logging.getLogger("cfdash.panel")

HISTORY = 2000                 # records kept per watched run (the window slider's maximum)
UPDATE_HZ = 15.0
MAX_DUTY = 0.10                # most of one core the chart/scene pushes may take
RUNLIST_EVERY_S = 1.0
NONE = "(none)"

def _paper_shift(name: str) -> dict[str, Any]:
    """The shift of a paper scenario as a live shift body (no `at`: the next step)."""
    d = registry.get_scenario(name).shifts[0].to_dict()
    d.pop("at")
    return d


# The preset buttons inject the paper scenarios' own shifts (their definitions in cfdash.core.scenario).
PRESETS: dict[str, dict[str, Any]] = {name: _paper_shift(name) for name in PAPER_SCENARIOS}
_PRESET_TITLES = {"abrupt": "Abrupt: A -> A2", "obs-drift": "Obs drift: C += dC", "gradual": "Gradual: A -> A2"}
PRESET_LABELS = {k: f"{_PRESET_TITLES[k]} ({p['profile']}" + (f", tau {p['tau']:g})" if "tau" in p else ")")
                 for k, p in PRESETS.items()}
MATRIX_SHAPES = {"A": (2, 2), "B": (2, 1), "C": (2, 2)}
MATRIX_EXAMPLES = {("A", "to"): [list(r) for r in A2], ("A", "add"): [[0.0, 0.1], [-0.05, 0.0]],
                   ("B", "to"): [[0.03], [0.06]], ("B", "add"): [[-0.02], [-0.04]],
                   ("C", "to"): (np.array(C0) + np.array(DC_OBS)).tolist(), ("C", "add"): [list(r) for r in DC_OBS]}


def custom_shift(target: str, kind: str, matrix_text: str, profile: str, tau: float, at_text: str) -> dict:
    """The shift body (SPEC section 2) from the custom-shift form; ValueError names the field."""
    try:
        matrix = json.loads(matrix_text)
    except json.JSONDecodeError as e:
        raise ValueError(f"matrix: not valid JSON ({e.msg}); e.g. [[0.9, 0.24], [-0.18, 0.91]]") from None
    shift: dict[str, Any] = {"target": target, kind: matrix, "profile": profile}
    if profile == "exp":
        shift["tau"] = tau
    at = at_text.strip()
    if at:
        try:
            shift["at"] = int(at)
        except ValueError:
            raise ValueError(f"at: must be an integer step or blank (next step), got {at!r}") from None
    return shift


def _scheduled_shift_times(info: dict) -> list[int]:
    """Shift times from the run's scenario (a registered name or a SPEC section-2 dict)."""
    sc = info.get("scenario")
    try:
        if isinstance(sc, str) and sc in registry.scenario_names():
            return [s.at for s in registry.get_scenario(sc).shifts]
        if isinstance(sc, dict):
            return [s.at for s in parse_scenario(sc).shifts]
    except Exception:   # a bad scenario never reaches a run; this is only a display hint
        return []
    return []


class _Feed:
    """A bounded copy of one run's step records and shift events, filled from its worker thread."""

    def __init__(self, manager: Any, run_id: str, info: dict):
        self.run_id = run_id
        self.records: deque[StepRecord] = deque(maxlen=HISTORY)
        self.shift_times: list[int] = _scheduled_shift_times(info) + [
            int(e["at"]) for e in info.get("shifts") or [] if isinstance(e, dict) and isinstance(e.get("at"), int)]
        self.events: deque[str] = deque(maxlen=8)
        self.state = info.get("state", "?")
        self.version = 0
        self._lock = threading.Lock()
        self._unsub = manager.subscribe(run_id, self._on_event)
        t_now = int(info.get("t") or 0)
        try:
            lines = manager.telemetry_json(run_id, max(0, t_now - HISTORY), HISTORY)
            hist = decode_records("\n".join(lines))
        except Exception as e:   # history is a nicety; the live feed is what matters
            log.warning("panel: no telemetry backfill for %s: %s", run_id, e)
            hist = []
        with self._lock:
            first = self.records[0].t if self.records else None
            self.records.extendleft(reversed([r for r in hist if first is None or r.t < first]))
            self.version += 1

    def _on_event(self, event: str, data: Any) -> None:
        # Called on the run's worker thread: append only, never block.
        with self._lock:
            if isinstance(data, StepEvent):
                self.records.append(data.record)
            elif event == "shift":
                at = data.get("applies_at", data.get("at"))
                if isinstance(at, int):
                    self.shift_times.append(at)
                self.events.append(f"t={data.get('t')}: shift {data.get('target', '?')} "
                                   f"{data.get('profile', '')} at {at}")
            elif event == "state":
                self.state = data.get("state", self.state)
                self.events.append(f"state -> {self.state}")
            self.version += 1

    def snapshot(self, n: int) -> tuple[list[StepRecord], list[int], int]:
        with self._lock:
            k = len(self.records)
            recs = [self.records[i] for i in range(max(0, k - n), k)]
            return recs, list(self.shift_times), self.version

    def close(self) -> None:
        try:
            self._unsub()
        except Exception as e:
            log.debug("panel: unsubscribe %s: %s", self.run_id, e)


class Panel:
    """The viser server, its GUI handles and the updater thread. Create with `start_panel`."""

    def __init__(self, manager: Any, host: str = "127.0.0.1", port: int = 8080, api_base_url: str = "",
                 token: str | None = None):
        import viser

        self.manager = manager
        self.api_base_url = api_base_url.rstrip("/")
        self.token = token      # the service's: its links carry it (the panel itself is loopback-only)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = int(self.server.get_port())
        if self.port != port:
            log.warning("panel: port %d was busy, viser took %d", port, self.port)
        self.feed: _Feed | None = None
        self.base: _Feed | None = None
        self._wanted: str | None = None        # set by callbacks, applied by the updater
        self._user_chose_none = False
        self._programmatic = False
        self._msg = ""
        self._info: dict = {}
        self._base_ctl = ""
        self._final_info = False
        self._dirty = True
        self._last_version: tuple[int, int] | tuple[()] = ()
        self._last_runlist = 0.0
        self._next_push = 0.0
        self._rows, self._base_rows = pv.RowCache(), pv.RowCache()
        self._stop = threading.Event()
        self._build()
        self._thread = threading.Thread(target=self._loop, name="cfdash-panel", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ construction (one thread)
    def _build(self) -> None:
        controllers = registry.controller_names()
        s, gui = self.server, self.server.gui
        gui.configure_theme(control_width="medium", show_share_button=False,
                            titlebar_content=None, brand_color=(31, 119, 180))
        s.scene.set_up_direction("+z")
        s.initial_camera.position = (0.0, 0.0, 7.5)
        s.initial_camera.look_at = (0.0, 0.0, 0.0)
        s.initial_camera.up = (0.0, 1.0, 0.0)
        gui.main_panel.dock_right()

        with gui.add_folder("Run"):
            self.h_run = gui.add_dropdown("Run", options=(NONE,), initial_value=NONE)
            self.h_status = gui.add_markdown("No run selected.")
            self.h_pause = gui.add_button("Pause", icon=viser_icon("PLAYER_PAUSE"))
            self.h_resume = gui.add_button("Resume", icon=viser_icon("PLAYER_PLAY"))
            self.h_stop = gui.add_button("Stop", color="red", icon=viser_icon("PLAYER_STOP"))
            self.h_msg = gui.add_markdown("")
        self._build_diagnosis()
        with gui.add_folder("Start a run", expand_by_default=False):
            self.h_scn = gui.add_dropdown("Scenario", options=tuple(registry.scenario_names()),
                                          initial_value="abrupt")
            self.h_ctl = gui.add_dropdown("Controller", options=tuple(controllers), initial_value="cf")
            self.h_mdl = gui.add_dropdown("Model", options=tuple(registry.model_names()), initial_value="linear")
            self.h_seed = gui.add_number("Seed", initial_value=0, min=0, step=1)
            self.h_steps = gui.add_number("Steps (0 = scenario, -1 = until stopped)", initial_value=0, min=-1,
                                          step=1)
            self.h_rate = gui.add_number("Rate Hz (0 = max)", initial_value=25.0, min=0.0, step=1.0)
            self.h_cmp = gui.add_checkbox("Compare (lockstep)", initial_value=True)
            self.h_basectl = gui.add_dropdown("Baseline", options=tuple(c for c in controllers if c != "cf"),
                                              initial_value="nominal")
            self.h_start = gui.add_button("Start", color="green", icon=viser_icon("PLAYER_PLAY"))
        with gui.add_folder("Inject a shift", expand_by_default=False):
            self.h_at = gui.add_text("At step (blank = next)", initial_value="")
            self.h_presets = {k: gui.add_button(PRESET_LABELS[k]) for k in PRESETS}
            gui.add_markdown("**Custom shift**")
            self.h_tgt = gui.add_dropdown("Target", options=("A", "B", "C"), initial_value="A")
            self.h_kind = gui.add_dropdown("Kind", options=("to", "add"), initial_value="to")
            self.h_mat = gui.add_text("Matrix (JSON)", initial_value="[[0.9, 0.24], [-0.18, 0.91]]")
            self.h_prof = gui.add_dropdown("Profile", options=("step", "exp"), initial_value="step")
            self.h_tau = gui.add_number("tau", initial_value=80.0, min=0.001, step=1.0)
            self.h_apply = gui.add_button("Apply custom shift")
        with gui.add_folder("View"):
            self.h_window = gui.add_slider("Window N", min=50, max=HISTORY, step=50, initial_value=300)
            self.h_ell = gui.add_slider("Ellipse x", min=1, max=50, step=1, initial_value=10)
            self.h_trail = gui.add_checkbox("State trail", initial_value=True)
            gui.add_markdown(
                "Phase plane: red box |x| <= x_max, blue box tightened (x_max - beta), blue dot true x, "
                "green dot x_hat with its 95 % ellipse (magnified by *Ellipse x*), red line the plan, "
                "grey cross the reference; orange = baseline run.")
            self.h_runs = gui.add_markdown("")

        charts = gui.add_panel()
        self.h_charts: dict[str, Any] = {}
        with charts.add_tab("Live charts"):
            empty = (np.zeros(2), np.zeros(2))
            for ch in pv.CHARTS:
                cfg = pv.uplot_config(ch, compare=False)
                data = empty[:1] + tuple(np.zeros(2) for _ in range(len(cfg["series"]) - 1))
                self.h_charts[ch.key] = gui.add_uplot(data=data, aspect=3.0, **cfg)
        charts.dock_left()
        charts.set_width(560)
        self._compare_shown = False

        self._build_scene()
        self._wire()

    def _build_scene(self) -> None:
        sc = self.server.scene
        # A hand-made grid of line segments: viser's shader grid cost ~3 s of shader work per client
        # under software WebGL.
        sc.add_line_segments("/grid/cells", pv.grid_segments(4.0, 0.5), (225, 225, 225), thickness=1,
                             thickness_units="screen")
        sc.add_line_segments("/grid/axes", pv.grid_segments(4.0, 4.0), (150, 150, 150), thickness=1.5,
                             thickness_units="screen")
        z = 0.01
        # The hard box is drawn above the tightened one: where they coincide there is no tightening.
        self.s_box = sc.add_line_segments("/phase/box", pv.box_segments([3, 3], 0.016), (214, 39, 40),
                                          thickness=3, thickness_units="screen")
        self.s_tight = sc.add_line_segments("/phase/tight", pv.box_segments([3, 3], z), (31, 119, 180),
                                            thickness=2, thickness_units="screen")
        self.s_btight = sc.add_line_segments("/phase/base_tight", pv.box_segments([3, 3], z), (255, 127, 14),
                                             thickness=1.5, thickness_units="screen", visible=False)
        self.s_trail = sc.add_point_cloud("/phase/trail", np.zeros((1, 3)), (150, 170, 210), point_size=0.03,
                                          point_shape="circle")
        self.s_plan = sc.add_line_segments("/phase/plan", pv.polyline_segments(np.zeros((2, 2)), z),
                                           (214, 39, 40), thickness=3, thickness_units="screen")
        self.s_bplan = sc.add_line_segments("/phase/base_plan", pv.polyline_segments(np.zeros((2, 2)), z),
                                            (255, 127, 14), thickness=2, thickness_units="screen", visible=False)
        self.s_ell = sc.add_line_segments("/phase/ellipse", pv.ellipse_segments([0, 0], np.eye(2) * 1e-4, 1.0, z=z),
                                          (44, 160, 44), thickness=2, thickness_units="screen")
        self.s_ref = sc.add_line_segments("/phase/ref", self._cross(0.0, 0.0), (127, 127, 127),
                                          thickness=2, thickness_units="screen")
        # Markers are one-point clouds moved by `.position`: unlike icospheres (lit, shadowed meshes)
        # they need no expensive shader compile, which froze software-WebGL clients for ~8 s.
        self.s_x = self._dot("/phase/x", (31, 119, 180), 0.16, 0.02)
        self.s_xhat = self._dot("/phase/x_hat", (44, 160, 44), 0.10, 0.04)
        self.s_bx = self._dot("/phase/base_x", (255, 127, 14), 0.13, 0.012, visible=False)
        self.s_lab1 = sc.add_label("/phase/label_x1", "x1", position=(3.1, 0.0, 0.0), anchor="center-left")
        self.s_lab2 = sc.add_label("/phase/label_x2", "x2", position=(0.0, 3.1, 0.0), anchor="bottom-center")
        self._box_half = (3.0, 3.0)

    def _dot(self, name: str, color: tuple[int, int, int], size: float, z: float, visible: bool = True) -> Any:
        return self.server.scene.add_point_cloud(name, np.zeros((1, 3)), color, point_size=size,
                                                 point_shape="circle", position=(0.0, 0.0, z), visible=visible)

    @staticmethod
    def _cross(x: float, y: float, d: float = 0.08) -> np.ndarray:
        return np.array([[[x - d, y, 0.01], [x + d, y, 0.01]], [[x, y - d, 0.01], [x, y + d, 0.01]]])

    def _wire(self) -> None:
        @self.h_run.on_update
        def _(_ev: Any) -> None:
            if self._programmatic:      # our own assignment from the updater, not a user's choice
                return
            v = self.h_run.value
            self._user_chose_none = v == NONE
            self._wanted = None if v == NONE else v

        for cmd, btn in ((Pause(), self.h_pause), (Resume(), self.h_resume), (Stop(), self.h_stop)):
            btn.on_click(functools.partial(self._on_command, cmd))
        for key, btn in self.h_presets.items():
            btn.on_click(functools.partial(self._on_preset, key))
        self.h_apply.on_click(lambda _ev: self._custom())
        self.h_start.on_click(lambda _ev: self._start())
        self.h_tgt.on_update(lambda _ev: self._matrix_example())
        self.h_kind.on_update(lambda _ev: self._matrix_example())
        self.h_window.on_update(lambda _ev: self._mark_dirty())
        self.h_ell.on_update(lambda _ev: self._mark_dirty())
        self.h_trail.on_update(lambda _ev: self._mark_dirty())

    def _matrix_example(self) -> None:
        """Put an example of the right shape in the matrix field unless it already has that shape."""
        tgt, kind = self.h_tgt.value, self.h_kind.value
        try:
            shape = np.array(json.loads(self.h_mat.value), dtype=float).shape
        except (ValueError, TypeError):
            shape = ()
        if shape != MATRIX_SHAPES[tgt]:
            self.h_mat.value = json.dumps(MATRIX_EXAMPLES[(tgt, kind)])  # type: ignore[misc]

    def _on_command(self, cmd: Command, _ev: Any) -> None:
        self._command(cmd)

    def _on_preset(self, key: str, _ev: Any) -> None:
        self._preset(key)

    def _mark_dirty(self) -> None:
        self._dirty = True

    # ------------------------------------------------------------------ actions (viser threads)
    def _say(self, text: str) -> None:
        self._msg = text      # shown by the updater thread
        self._dirty = True

    def _current(self) -> str | None:
        return self.feed.run_id if self.feed else None

    def _command(self, cmd: Command) -> Any:
        name = _COMMAND_NAMES[type(cmd)]
        rid = self._current()
        if rid is None:
            self._say("Select or start a run first.")
            return None
        try:
            out = self.manager.command(rid, cmd)
        except Exception as e:     # a finished run, a refused state change: show it, never crash
            self._say(f"**{name} refused:** {e}")
            return None
        if isinstance(cmd, InjectShift):
            self._say(f"shift applies at t={_applies_at(out)}")
        else:
            self._say(f"{name}: {out.get('state', out) if isinstance(out, dict) else out}")
        return out

    def _shift(self, body: dict) -> None:
        try:
            cmd = InjectShift(live_shift(body))
        except ValueError as e:    # ScenarioError naming the field
            self._say(f"**shift refused:** {e}")
            return
        self._command(cmd)

    def _shift_at(self) -> dict:
        at = self.h_at.value.strip()
        if not at:
            return {}
        try:
            return {"at": int(at)}
        except ValueError:
            raise ValueError(f"at: must be an integer step or blank (next step), got {at!r}") from None

    def _preset(self, key: str) -> None:
        try:
            body = {**PRESETS[key], **self._shift_at()}
        except ValueError as e:
            self._say(f"**shift refused:** {e}")
            return
        self._shift(body)

    def _custom(self) -> None:
        try:
            body = custom_shift(self.h_tgt.value, self.h_kind.value, self.h_mat.value, self.h_prof.value,
                                float(self.h_tau.value), self.h_at.value)
        except ValueError as e:
            self._say(f"**shift refused:** {e}")
            return
        self._shift(body)

    def _start(self) -> None:
        spec: dict[str, Any] = {"scenario": self.h_scn.value, "controller": self.h_ctl.value,
                                "model": self.h_mdl.value, "seed": int(self.h_seed.value),
                                "rate_hz": float(self.h_rate.value) or None}
        steps = int(self.h_steps.value)
        if steps != 0:      # omitted: the scenario's length; None: until stopped (as POST /runs)
            spec["steps"] = None if steps < 0 else steps
        lock = self.h_basectl.value if self.h_cmp.value else None
        try:
            ids = self.manager.create(run_spec(spec), lockstep_with=lock)
        except Exception as e:
            self._say(f"**start refused:** {e}")
            return
        ids = [ids] if isinstance(ids, str) else list(ids)
        self._wanted = ids[0]
        self._user_chose_none = False
        self._say("started " + " + ".join(ids))

    # ------------------------------------------------------------------ the updater thread
    def _loop(self) -> None:
        period = 1.0 / UPDATE_HZ
        while not self._stop.wait(period):
            try:
                self._tick()
            except Exception:   # keep the panel alive whatever one tick hit
                log.exception("panel: update failed")

    def _tick(self) -> None:
        now = time.monotonic()
        if now - self._last_runlist >= RUNLIST_EVERY_S:
            self._last_runlist = now
            self._refresh_runs()
        if self._wanted != self._current():
            self._select(self._wanted)
        if self.feed is None:
            if self._dirty:
                self.h_msg.content = getattr(self, "_msg", "")
                self._dirty = False
            return
        if self.feed.state in FINAL and not self._final_info:
            self._final_info = True     # once: the final metrics and error for the status line
            try:
                self._info = self.manager.get(self.feed.run_id)
            except Exception as e:
                log.debug("panel: final info for %s: %s", self.feed.run_id, e)
            self._dirty = True
        recs, shifts, ver = self.feed.snapshot(int(self.h_window.value))
        bver = -1
        base_recs: list[StepRecord] = []
        if self.base is not None:
            base_recs, _bs, bver = self.base.snapshot(int(self.h_window.value) + 50)
        vkey = (ver, bver)
        if vkey == self._last_version and not self._dirty:
            return
        if time.monotonic() < self._next_push:
            return      # throttled: a later tick pushes (the version stays unseen until then)
        self._last_version = vkey
        self._dirty = False
        self.h_msg.content = getattr(self, "_msg", "")
        t0 = time.thread_time()     # CPU time: waiting for the GIL is not our cost
        if recs:
            with self.server.atomic():
                data = pv.all_chart_data(recs, base_recs if self.base is not None else None, shifts,
                                         self._rows, self._base_rows)
                for key, d in data.items():
                    self.h_charts[key].data = d
                self._draw_scene(recs, base_recs)
        self._draw_status(recs)
        self._draw_diagnosis(recs)
        # Keep the panel under ~MAX_DUTY of one core so it never slows the runs down (see
        # benchmarks/panel_push.py for what a push costs per window size).
        cost = time.thread_time() - t0
        self._next_push = time.monotonic() + min(0.5, cost * (1.0 / MAX_DUTY - 1.0))

    def _refresh_runs(self) -> None:
        try:
            runs = list(self.manager.list())
        except Exception as e:
            log.warning("panel: list runs: %s", e)
            return
        ids = tuple(r["id"] for r in runs)
        cur = self._current()
        if not self._user_chose_none and self._wanted is None and ids:
            self._wanted = _newest_primary(runs)
        opts = (NONE,) + ids
        want: str = self._wanted if self._wanted is not None and self._wanted in ids else (
            cur if cur is not None and cur in ids else NONE)
        self._programmatic = True
        try:
            if tuple(self.h_run.options) != opts:
                self.h_run.options = opts
            if self.h_run.value != want:
                self.h_run.value = want  # type: ignore[misc]
        finally:
            self._programmatic = False
        lines = ["| run | controller | state | t |", "|---|---|---|---|"]
        for r in runs[-8:]:
            pair = " ⇄" if r.get("paired_with") else ""
            lines.append(f"| {r['id']} | {r.get('controller', '')}{pair} | {r.get('state', '')} | {r.get('t', '')} |")
        self.h_runs.content = "\n".join(lines) if runs else "No runs yet."

    def _select(self, run_id: str | None) -> None:
        for f in (self.feed, self.base):
            if f is not None:
                f.close()
        self.feed = self.base = None
        self._rows, self._base_rows = pv.RowCache(), pv.RowCache()
        self._last_version = ()
        self._dirty = True
        if run_id is None:
            self.h_status.content = "No run selected."
            self._draw_diagnosis([])
            self._show_compare(False)
            return
        try:
            info = self.manager.get(run_id)
            self.feed = _Feed(self.manager, run_id, info)
            pair = info.get("paired_with")
            if pair:
                binfo = self.manager.get(pair)
                self.base = _Feed(self.manager, pair, binfo)
                self._base_ctl = binfo.get("controller", "")
        except Exception as e:
            self._say(f"**cannot watch {run_id}:** {e}")
            self._wanted = None
            self._user_chose_none = True
            return
        self._info = info
        self._final_info = False
        self._show_compare(self.base is not None)
        xm = (info.get("x_max") or None)
        if xm:
            self._set_box(xm)

    def _show_compare(self, on: bool) -> None:
        if on == self._compare_shown:
            return
        self._compare_shown = on
        for ch in pv.CHARTS:
            self.h_charts[ch.key].series = pv.uplot_config(ch, compare=on)["series"]
        self.s_bx.visible = on
        self.s_bplan.visible = on
        self.s_btight.visible = on

    def _set_box(self, x_max: list[float]) -> None:
        half = (float(x_max[0]), float(x_max[1]))
        if half == self._box_half:
            return
        self._box_half = half
        self.s_box.points = pv.box_segments(half, 0.016)
        self.s_lab1.position = (half[0] + 0.1, 0.0, 0.0)
        self.s_lab2.position = (0.0, half[1] + 0.1, 0.0)

    def _draw_scene(self, recs: list[StepRecord], base_recs: list[StepRecord]) -> None:
        last = recs[-1]
        self._set_box(last.bounds.x_max)
        self.s_tight.points = pv.box_segments(last.bounds.x_tight, 0.012)
        x, xh = last.x, last.x_hat
        self.s_x.position = (x[0], x[1], 0.02)
        self.s_xhat.position = (xh[0], xh[1], 0.04)
        self.s_ell.points = pv.ellipse_segments(xh, last.z_cov, pv.CHI2_95_2D * float(self.h_ell.value), z=0.015)
        self.s_ref.points = self._cross(float(last.r), 0.0)
        if last.plan is not None and last.plan.x:
            self.s_plan.points = pv.polyline_segments([xh[:2]] + list(last.plan.x), 0.013)
        if self.h_trail.value:
            tr = np.array([[r.x[0], r.x[1], 0.005] for r in recs[-300:]])
            self.s_trail.points = tr
            self.s_trail.visible = True
        else:
            self.s_trail.visible = False
        if base_recs and self.base is not None:
            b = base_recs[-1]
            self.s_bx.position = (b.x[0], b.x[1], 0.012)
            if b.plan is not None and b.plan.x:
                self.s_bplan.points = pv.polyline_segments([b.x_hat[:2]] + list(b.plan.x), 0.011)
            self.s_btight.points = pv.box_segments(b.bounds.x_tight, 0.011)

    # ------------------------------------------------------------------ the diagnosis bar (issue 10 item 4)
    def _build_diagnosis(self) -> None:
        """A folder under "Run": one bar per structural hypothesis (posterior), the adapted one in blue."""
        with self.server.gui.add_folder("Diagnosis: what changed?"):
            self.h_diag = self.server.gui.add_html(pv.diagnosis_html(None, note="No run selected."))
        self._diag_html = ""

    def _draw_diagnosis(self, recs: list[StepRecord]) -> None:
        """Updater thread: re-send the bar only when its HTML changed."""
        if self.feed is None:
            content = pv.diagnosis_html(None, note="No run selected.")
        elif not recs:
            content = pv.diagnosis_html(None, note="Waiting for steps…")
        else:
            content = pv.diagnosis_html(pv.diagnosis(recs), str(self._info.get("controller", "")))
        if content != self._diag_html:
            self._diag_html = content
            self.h_diag.content = content

    def _draw_status(self, recs: list[StepRecord]) -> None:
        f = self.feed
        assert f is not None
        info = getattr(self, "_info", {})
        head = (f"**{f.run_id}** · {info.get('controller', '')} · {_sc_name(info)} · seed {info.get('seed', '')}"
                f" · **{f.state}**")
        if self.base is not None:
            head += f"  \npaired (lockstep, orange) **{self.base.run_id}** · {self._base_ctl} ({self.base.state})"
        if recs:
            r = recs[-1]
            head += (f"  \nt = {r.t} · S_norm {r.surprise_norm:.2f} · CFI {r.cfi:.2f} · "
                     f"QP {r.qp_status} ({r.qp_iters} it){' · FALLBACK' if r.fallback else ''}")
        m = info.get("metrics") if f.state in FINAL else None
        if isinstance(m, dict):
            head += "  \n" + " · ".join(f"{k} {_fmt(m.get(k))}" for k in
                                       ("rmse_x1_post", "violations", "cfi_max", "recovery_steps", "qp_failures"))
        if info.get("error"):
            head += f"  \n**error:** {info['error']}"
        if f.events:
            head += "  \n" + "  \n".join(list(f.events)[-3:])
        if self.api_base_url:
            rrd, page = api_links(self.api_base_url, f.run_id, self.token)
            head += f"  \n[recording.rrd]({rrd}) · [control page]({page})"
        self.h_status.content = head

    # ------------------------------------------------------------------ lifecycle
    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        for f in (self.feed, self.base):
            if f is not None:
                f.close()
        self.server.stop()


def _newest_primary(runs: list[dict]) -> str:
    """The newest live run that is not the baseline half of a lockstep pair (else the newest run)."""
    pos = {r["id"]: i for i, r in enumerate(runs)}
    prim = [r["id"] for i, r in enumerate(runs) if pos.get(r.get("paired_with") or "", len(runs)) > i]
    live = [r["id"] for r in runs if r.get("state") in ("running", "paused") and r["id"] in prim]
    return (live or prim or [runs[-1]["id"]])[-1]


_COMMAND_NAMES: dict[type, str] = {Pause: "pause", Resume: "resume", Stop: "stop", InjectShift: "shift"}


def _fmt(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _applies_at(out: Any) -> Any:
    return out.get("applies_at") if isinstance(out, dict) else out


def _sc_name(info: dict) -> str:
    sc = info.get("scenario")
    return sc if isinstance(sc, str) else (sc or {}).get("name", "custom")


def viser_icon(name: str) -> Any:
    import viser

    return getattr(viser.Icon, name, None)


def api_links(base: str, run_id: str, token: str | None) -> tuple[str, str]:
    """The run's recording and the control page, with the token when the service has one (opening
    the page with it sets the page's cookie)."""
    from urllib.parse import quote

    q = f"?token={quote(token, safe='')}" if token else ""
    return f"{base}/runs/{run_id}/recording.rrd{q}", f"{base}/{q}"


def start_panel(manager: Any, host: str = "127.0.0.1", panel_port: int = 8080, api_base_url: str = "",
                token: str | None = None) -> Panel:
    """Start the viser panel on host:panel_port (viser moves to the next free port if busy: read
    `.port`). Returns the Panel; call `.stop()` to close it."""
    return Panel(manager, host, panel_port, api_base_url, token)
