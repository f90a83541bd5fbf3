"""The calibration wizard: one step at a time, each repeatable, the whole wizard abandonable.

Steps: board check (live corner detection) → planned poses → capture (per-view quality) →
solve → report (residuals, method agreement) → save. The wizard only shows and sequences; the
work is done by a *flow* object (:class:`WizardFlow`) from ``fitngp.cell`` (the calibration
steps that move the arm live in the cell, which owns kinematics and the safety checks). Each
step runs in a worker thread; ``update`` may be called from it any number of times (for the
live board check and each captured view) and is forwarded to the UI with ``post_message``.
STOP (space, escape) works here as everywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from rich.text import Text
from textual import work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, VerticalScroll
from textual.message import Message
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Static

from fitngp.cell.calibrate import StepResult, wizard_flow
from fitngp.tui.images import ImagePane
from fitngp.tui.widgets import HELP_BINDING, QUIT_BINDING, STOP_BINDING, ExplainsDisabledKeys

STEPS: tuple[tuple[str, str], ...] = (
    ("board", "Board check"),
    ("plan", "Planned poses"),
    ("capture", "Capture"),
    ("solve", "Solve"),
    ("report", "Report"),
    ("save", "Save"),
)
STEP_HELP = {
    "board": "Point the camera at the board: its corners are detected. Enter checks again.",
    "plan": "Poses around the board, checked against the arm's limits and the workspace.",
    "capture": "The arm visits each planned pose; each view's corners and reprojection error.",
    "solve": "Intrinsics, then hand-eye (Tsai), compared with the other methods.",
    "report": "Residuals and method agreement: accept, or repeat a step.",
    "save": "Write the calibration files the cell loads.",
}


class WizardFlow(Protocol):
    """The calibration steps, as the wizard drives them. Blocking; called in a worker thread."""

    def run_step(self, step: str, update: Callable[[StepResult], None]) -> StepResult:
        """Run ``step`` (a name in :data:`STEPS`); raise to report a failure (shown, repeatable)."""

    def abandon(self) -> None:
        """Leave the calibration: stop what runs, keep the old calibration files."""


def default_flow(cell: Any) -> WizardFlow:
    """The cell's calibration flow (:func:`fitngp.cell.calibrate.wizard_flow`)."""
    return wizard_flow(cell)


class StepUpdate(Message):
    def __init__(self, step: str, result: StepResult | None, error: str = "") -> None:
        super().__init__()
        self.step = step
        self.result = result
        self.error = error


class CalibrationWizard(ExplainsDisabledKeys, Screen):
    """The wizard screen. ``flow`` defaults to :func:`default_flow` on the app's cell.

    The wizard moves nothing itself: each step runs through
    :meth:`fitngp.cell.cell.Cell.run_wizard_step`, so the cell's state machine stays the one
    authority over motion (a step runs only from READY, as CALIBRATING, and STOP, faults and
    the one-job-at-a-time rule apply as to any stage)."""

    BINDINGS = [
        STOP_BINDING, QUIT_BINDING, HELP_BINDING,
        Binding("enter", "run_step", "Run step"),
        Binding("n", "next_step", "Next"),
        Binding("u", "previous_step", "Previous"),
        Binding("x", "abandon", "Abandon"),
        Binding("a", "clear_stop", "Clear stop"),
        Binding("c", "connect", "Connect"),
    ]

    def __init__(self, flow: WizardFlow | None = None) -> None:
        super().__init__()
        self._flow = flow
        self.index = 0
        self.status: dict[str, str] = {name: "pending" for name, _ in STEPS}
        self.results: dict[str, StepResult] = {}
        self.errors: dict[str, str] = {}
        self.running: str | None = None

    @property
    def flow(self) -> WizardFlow:
        if self._flow is None:
            factory = getattr(self.app, "calibration_flow", None) or default_flow
            self._flow = factory(self.app.cell)
        return self._flow

    @property
    def step(self) -> str:
        return STEPS[self.index][0]

    def compose(self) -> ComposeResult:
        yield Static(Text(" calibration wizard ", style="bold reverse"), id="wizard-title")
        with Horizontal(id="wizard-main"):
            yield Static(id="wizard-steps")
            with VerticalScroll(id="wizard-body"):  # a long report scrolls (up/down, pgup/pgdn)
                yield Static(id="wizard-help")
                yield Static(id="wizard-summary")
                table: DataTable[Any] = DataTable(id="wizard-table", cursor_type="row", zebra_stripes=True)
                table.can_focus = False  # enter runs the step; the table only shows
                yield table
            yield ImagePane("camera", renderer=self.app.image_renderer, empty="no image", id="wizard-image")
        yield Footer(compact=True, show_command_palette=False)  # ctrl+p: the ? help names it

    def on_mount(self) -> None:
        self.refresh_view()

    # -- display ---------------------------------------------------------------------------------

    def refresh_view(self) -> None:
        if not self.query("#wizard-steps"):
            return  # closing: the widgets went before the screen (a job's last message can land in between)
        marks = {"pending": ("·", "dim"), "running": ("▶", "yellow"), "ok": ("✔", "green"),
                 "failed": ("✘", "red")}
        steps = Text()
        for i, (name, title) in enumerate(STEPS):
            mark, style = marks[self.status[name]]
            line = Text(f"{mark} {i + 1} {title}\n", style=style)
            if i == self.index:
                line.stylize("bold reverse")
            steps.append(line)
        self.query_one("#wizard-steps", Static).update(steps)
        name, title = STEPS[self.index]
        help_text = Text(f"Step {self.index + 1} of {len(STEPS)}: {title}\n", style="bold")
        help_text.append(STEP_HELP[name], style="dim")
        self.query_one("#wizard-help", Static).update(help_text)
        result = self.results.get(name)
        summary = Text()
        if self.cell_halted():
            summary.append(f"the cell is {self.app.cell.machine.state.value}: the arm is halted. "
                           "Press a to clear it, then repeat the step.\n", style="bold red")
        if self.cell_unconnected():
            summary.append("the cell is not connected: press c to connect.\n", style="bold yellow")
        if self.running == name:
            summary.append("running… (space/esc stops the arm)\n", style="yellow")
        if name in self.errors:
            summary.append(f"{self.errors[name]}\n", style="bold red")
        if result is not None:
            summary.append(result.summary, style="" if result.ok else "red")
            if result.final and self.status[name] == "ok" and self.index < len(STEPS) - 1:
                summary.append("\n\nn: next step · enter: repeat this one", style="dim")
            elif result.final and self.status[name] == "ok":
                summary.append("\n\ncalibration saved · x: back to the operator screen", style="dim")
        elif self.running != name and name not in self.errors and self.check_action("run_step", ()):
            summary.append("press enter to run this step", style="dim")
        self.query_one("#wizard-summary", Static).update(summary)
        table = self.query_one(DataTable)
        table.clear(columns=True)
        if result is not None and result.columns:
            table.add_columns(*result.columns)
            for row in result.rows:
                table.add_row(*[r if isinstance(r, Text) else str(r) for r in row])
        table.display = bool(result is not None and result.columns)
        # the step's own image, else the latest one of an earlier step (the board stays in view)
        images = [self.results[n].image for n, _ in STEPS[: self.index + 1]
                  if n in self.results and self.results[n].image is not None]
        image = result.image if result is not None and result.image is not None else (images[-1] if images else None)
        pane = self.query_one("#wizard-image", ImagePane)
        pane.show(image)
        # a long text (the report) gets the whole width
        pane.display = not (result is not None and result.image is None and result.summary.count("\n") > 6)
        self.refresh_bindings()

    # -- keys --------------------------------------------------------------------------------------

    def cell_halted(self) -> bool:
        """The cell is stopped or faulted: nothing moves until the operator clears it."""
        from fitngp.cell.machine import State

        return self.app.cell.machine.state in (State.STOPPED, State.FAULT)

    def cell_unconnected(self) -> bool:
        from fitngp.cell.machine import State

        return self.app.cell.machine.state in (State.IDLE, State.CONNECTING)

    def cell_update(self, item: object) -> None:
        """Cell messages while the wizard shows: a STOP or a fault is said here too."""
        from fitngp.cell.machine import Transition

        if isinstance(item, Transition):
            self.refresh_view()

    def job_ended(self, message: object) -> None:
        self.refresh_view()

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action == "connect":
            from fitngp.cell.machine import State

            return self.app.cell.machine.state is State.IDLE  # shown only while it is needed
        if action == "clear_stop":
            from fitngp.cell.machine import Abort

            return True if self.running is None and self.cell_halted() and \
                self.app.cell.machine.allowed(Abort()) else False
        if action == "run_step":
            return True if self.why_disabled("run_step") is None else None
        if action == "abandon":
            return True if self.running is None else None
        if action == "next_step":
            return True if self.running is None and self.status[self.step] == "ok" and \
                self.index < len(STEPS) - 1 else None
        if action == "previous_step":
            return True if self.running is None and self.index > 0 else None
        return True

    def why_disabled(self, action: str) -> str | None:
        if action == "run_step":
            if self.running is not None:
                return f"the {dict(STEPS)[self.running].lower()} step is running: wait, or STOP (space)"
            earlier = [title for n, title in STEPS[: self.index] if self.status[n] != "ok"]
            if earlier:
                return f"run the earlier steps first: {', '.join(earlier)}"
            return self.app.cell.refusal("calibrate")
        if action == "abandon" and self.running is not None:
            return "a step is running: STOP it first (space), then x leaves the wizard"
        if action == "next_step" and self.running is None and self.status[self.step] != "ok":
            return "this step has not succeeded yet: enter runs it"
        return None

    def action_run_step(self) -> None:
        if self.check_action("run_step", ()) is not True:
            return
        name = self.step
        # repeating a step invalidates what was built on it
        for later, _ in STEPS[self.index:]:
            self.status[later] = "pending"
            self.results.pop(later, None)
            self.errors.pop(later, None)
        self.status[name] = "running"
        self.running = name
        self.refresh_view()
        self._run(name)

    @work(thread=True, group="wizard", exit_on_error=False)
    def _run(self, name: str) -> None:
        def update(result: StepResult) -> None:
            result.final = False
            self.post_message(StepUpdate(name, result))

        try:
            result = self.app.cell.run_wizard_step(self.flow, name, update)
        except Exception as e:  # noqa: BLE001 - any failure is shown and the step can be repeated
            self.post_message(StepUpdate(name, None, f"{type(e).__name__}: {e}"))
            return
        result.final = True
        self.post_message(StepUpdate(name, result))

    def on_step_update(self, message: StepUpdate) -> None:
        name = message.step
        if message.error:
            self.errors[name] = message.error
            self.status[name] = "failed"
            self.running = None
        elif message.result is not None:
            self.results[name] = message.result
            if message.result.final:
                self.status[name] = "ok" if message.result.ok else "failed"
                self.running = None
        if name == self.step or self.running is None:
            self.refresh_view()
        if message.result is not None and message.result.final and message.result.ok:
            self.app.note(f"calibration: {dict(STEPS)[name].lower()} done")

    def action_next_step(self) -> None:
        if self.check_action("next_step", ()) is True:
            self.index += 1
            self.refresh_view()

    def action_previous_step(self) -> None:
        if self.check_action("previous_step", ()) is True:
            self.index -= 1
            self.refresh_view()

    def action_connect(self) -> None:
        self.app.cell_call("connect")

    def action_clear_stop(self) -> None:
        """After a STOP in the wizard: back to ready (the cell's abort), so steps can run again."""
        if self.check_action("clear_stop", ()) is True:
            self.app.cell_now("abort")
            self.refresh_view()

    def action_abandon(self) -> None:
        if self.check_action("abandon", ()) is not True:
            return
        try:
            self.flow.abandon()
        except Exception as e:  # noqa: BLE001
            self.app.note(f"abandoning the calibration: {e}", "warning")
        if self.status["save"] != "ok":
            self.app.note("calibration abandoned; the previous calibration files are unchanged", "warning")
        self.app.pop_screen()
