"""The operator screen: devices, the cell's state, progress per stage, the latest image, the log."""

from __future__ import annotations

from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Footer, Static

from fitngp.cell.machine import State, Transition
from fitngp.cell.progress import LogLine, Progress
from fitngp.drivers.base import Arm
from fitngp.tui.images import ImagePane
from fitngp.tui.widgets import (
    HELP_BINDING,
    LOGGED_STAGES,
    QUIT_BINDING,
    STATE_STYLE,
    STOP_BINDING,
    CellLog,
    ExplainsDisabledKeys,
    FaultBanner,
    StageBars,
    device_lines,
)

# the cell command behind each key: a key the cell refuses now shows disabled and says why
ACTION_COMMANDS = {"connect": "connect", "start": "run_job", "pause": "pause", "resume": "resume",
                   "abort": "abort", "calibrate": "calibrate"}


class OperatorScreen(ExplainsDisabledKeys, Screen):
    """The base screen. Keys here: c s p r a; STOP (space, escape) is the app's, on every screen."""

    BINDINGS = [
        STOP_BINDING, QUIT_BINDING, HELP_BINDING,
        # shown only on the simulated cell during a protective stop: second, so 80 columns show it
        Binding("u", "sim_pendant", "Unlock (sim pendant)"),
        Binding("c", "connect", "Connect"),
        Binding("s", "start", "Start"),
        Binding("p", "pause", "Pause"),
        Binding("r", "resume", "Resume"),
        Binding("a", "abort", "Abort"),
        Binding("v", "results", "Results"),
        Binding("k", "calibrate", "Calibrate"),
    ]

    def compose(self) -> ComposeResult:
        yield Static(id="title")
        yield FaultBanner(id="banner")
        with Horizontal(id="main"):
            with Vertical(id="left"):
                yield Static(id="devices")
                yield StageBars(tuple(self.app.config.cell.stages), id="stages")
            yield ImagePane("latest image", renderer=self.app.image_renderer, id="latest")
        yield CellLog(id="log")
        yield Footer(compact=True, show_command_palette=False)  # ctrl+p: the ? help names it

    def __init__(self) -> None:
        super().__init__()
        self._ready = False
        self._shown_state: State | None = None
        self._early: list[object] = []  # cell messages that arrived before the widgets existed
        self._hand_eye = None  # fitngp.cell.hand_eye.HandEyeInUse of the run shown
        self._shown_pending: tuple[str, str] | None = None

    def on_unmount(self) -> None:
        self._ready = False  # a job's last message can arrive while the app is closing: nothing to show it on

    @property
    def _live(self) -> bool:
        """Mounted and its widgets still there: on closing, Textual removes a screen's widgets before it
        unmounts the screen, and a job's last message can land in between."""
        return self._ready and bool(self.query("#title"))

    def on_mount(self) -> None:
        self._ready = True
        for item in self._early:
            self.cell_update(item)
        self._early.clear()
        self.refresh_state()
        self.refresh_devices()
        # 2 Hz: status() reads the latest state the driver already holds; it never blocks
        self.set_interval(0.5, self.refresh_devices)

    # -- updates from the cell (called by the app on the UI thread) --------------------------

    def cell_update(self, item: object) -> None:
        if not self._ready:
            self._early.append(item)
            return
        if not self._live:
            return
        if isinstance(item, Progress) and item.stage in LOGGED_STAGES:
            self.query_one(CellLog).add(LogLine(f"{item.stage}: {item.message or f'{item.k}/{item.n}'}",
                                                time=item.time))
        elif isinstance(item, Progress):
            self.query_one(StageBars).show(item)
            if item.image:
                self.query_one("#latest", ImagePane).show(item.image)
        elif isinstance(item, LogLine):
            self.query_one(CellLog).add(item)
        elif isinstance(item, Transition):
            if item.before in (State.READY, State.DONE) and item.after not in (State.FAULT, State.STOPPED):
                if item.after in (State.SCANNING, State.CALIBRATING):
                    self.query_one(StageBars).reset()
            if item.after is State.DONE:
                self.query_one(StageBars).finish()  # no training text or ETA left over from the run
            self.refresh_state()
            self.refresh_devices()

    def refresh_state(self) -> None:
        if not self._live:
            return
        cell = self.app.cell
        state = cell.machine.state
        pending = cell.pending() if hasattr(cell, "pending") else None
        self._shown_state = state
        self._shown_pending = pending
        title = Text()
        title.append(" fitngp ", style="bold reverse")
        title.append(f"  {self.app.config.cell.name}  ")
        if pending is not None:  # the request is in; the stage has not reached its safe point yet
            title.append(f" {pending[0].upper()}… ", style="bold yellow reverse")
        else:
            title.append(f" {state.value.upper()} ", style=f"{STATE_STYLE.get(state, '')} reverse")
        run_dir = getattr(cell, "run_dir", None)
        if run_dir:
            title.append(f"  run: {run_dir}", style="dim")
        self.query_one("#title", Static).update(title)
        banner = self.query_one(FaultBanner)
        banner.show(state, cell.machine.last_fault, pending)
        offered = getattr(cell, "resumable", None)
        self._hand_eye = self._hand_eye_in_use()
        if offered is not None and state in (State.IDLE, State.READY, State.DONE):
            banner.offer(f"{offered.describe()} — r resumes it, s starts a new run")
        elif self._hand_eye is not None and self._hand_eye.nominal:
            banner.warn("NOMINAL hand-eye: no calibration recorded; poses may be mm off. Calibrate (k).")
        self.refresh_bindings()
        self.refresh_devices()

    def _hand_eye_in_use(self):
        """The hand-eye of the run shown (what its scan used), else what a job started now would use."""
        cell = self.app.cell
        run = getattr(cell, "run", None)
        recorded = getattr(run, "meta", {}).get("hand_eye") if run is not None else None
        if isinstance(recorded, dict):
            from fitngp.cell.hand_eye import HandEyeInUse

            return HandEyeInUse.from_dict(recorded)
        return cell.hand_eye() if hasattr(cell, "hand_eye") else None

    def refresh_devices(self) -> None:
        if not self._live:
            return
        cell = self.app.cell
        pending = cell.pending() if hasattr(cell, "pending") else None
        if cell.machine.state is not self._shown_state or pending != self._shown_pending:
            self.refresh_state()  # a transition the channel did not carry, or the stage reached its safe point
            return
        text = device_lines(getattr(cell, "arm", None), getattr(cell, "camera", None),
                            getattr(cell, "gripper", None))
        he = getattr(self, "_hand_eye", None)
        if he is not None:
            text.append("\n● ", style="yellow" if he.nominal else "green")
            text.append(f"{'hand-eye':<9}")
            text.append(he.short(), style="yellow" if he.nominal else "")
        self.query_one("#devices", Static).update(text)
        arm_status = _status(getattr(cell, "arm", None))
        if arm_status != getattr(self, "_arm_status", None):  # e.g. a protective stop cleared
            self._arm_status = arm_status
            self.refresh_bindings()

    # -- keys ---------------------------------------------------------------------------------

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action == "sim_pendant":  # only the simulated arm has a pendant in software
            arm = self.app.cell.arm
            return hasattr(arm, "clear_protective_stop") and _status(arm) == "protective_stop"
        if action not in ACTION_COMMANDS:
            return True
        return True if self.why_disabled(action) is None else None  # None: shown, disabled

    def why_disabled(self, action: str) -> str | None:
        """The cell's reason a key cannot act now (:meth:`fitngp.cell.cell.Cell.refusal`)."""
        command = ACTION_COMMANDS.get(action)
        if command is None:
            return None
        cell = self.app.cell
        if action == "calibrate" and cell.machine.state is State.IDLE:
            # the wizard opens unconnected (it offers to connect); its steps need READY
            return cell.refusal("connect")
        return cell.refusal(command)

    def action_connect(self) -> None:
        self.app.cell_call("connect")

    def action_start(self) -> None:
        self.app.cell_call("run_job")

    def action_resume(self) -> None:
        self.app.cell_call("resume")

    def action_pause(self) -> None:
        self.app.cell_now("pause")

    def action_abort(self) -> None:
        self.app.confirm_abort()

    def action_results(self) -> None:
        cell = self.app.cell
        if not getattr(cell, "results", None) and cell.machine.state in (State.IDLE, State.READY, State.DONE):
            # nothing in memory (a fresh start): the newest finished run on disk
            from fitngp.cell.runs import latest_run

            latest = latest_run(cell.runs_dir, finished=True) if getattr(cell, "runs_dir", None) else None
            if latest is not None:
                try:
                    cell.open_results(latest.root)
                    self.app.note(f"results of {latest.describe()} ({latest.root}), read from disk")
                    self.refresh_state()
                except Exception as e:  # noqa: BLE001 - a broken run folder: say so, show nothing
                    self.app.note(f"cannot read the results of {latest.root}: {e}", "error")
        self.app.show_results()

    def action_calibrate(self) -> None:
        reason = self.why_disabled("calibrate")  # checked again: the state may have changed since the key
        if reason is not None:
            self.app.note(f"Calibrate: {reason}", "warning")
            return
        self.app.show_wizard()

    def action_sim_pendant(self) -> None:
        """Rehearsal on the simulated cell: what the operator does on the real teach pendant."""
        arm = self.app.cell.arm
        if hasattr(arm, "clear_protective_stop"):
            arm.clear_protective_stop()
            self.app.note("simulated pendant: protective stop cleared; press r to resume")
            self.refresh_devices()
            self.refresh_bindings()


def _status(arm: Arm | None) -> str:
    if arm is None:
        return ""
    try:
        return getattr(arm.status(), "value", "")
    except Exception:  # noqa: BLE001 - status() never raises by contract
        return ""
