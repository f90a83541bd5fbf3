"""The operator's terminal app: ``make_app(config, cell)`` builds it, ``run_app`` runs it.

Attributes down, messages up: the cell's progress channel publishes from worker threads, and
the app forwards each item with ``post_message`` (thread-safe) to the screens. Every blocking
cell call (connect, run_job, resume, run_calibration) runs in a ``@work(thread=True)`` worker so
the UI never freezes; pause, abort and STOP are immediate calls on the UI thread. STOP (space,
escape) is an App binding with ``priority=True``: it reaches ``cell.stop()`` in every state and
on every screen, before any widget sees the key.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from textual import work
from textual.app import App
from textual.binding import Binding
from textual.screen import Screen

from fitngp.cell.machine import ACTIVE, State, TransitionError
from fitngp.cell.progress import LogLine
from fitngp.tui.commands import CellCommands
from fitngp.tui.messages import CellUpdate, JobEnded
from fitngp.tui.operator import OperatorScreen
from fitngp.tui.results import ResultsScreen
from fitngp.tui.widgets import CellLog

log = logging.getLogger(__name__)


class FitngpApp(App):
    """The operator UI on one cell (real or simulated)."""

    CSS_PATH = "fitngp.tcss"
    TITLE = "fitngp"
    ENABLE_COMMAND_PALETTE = True  # ctrl+p: the cell's commands (fitngp.tui.commands), not Textual's own
    COMMAND_PALETTE_DISPLAY = "^p"
    BINDINGS = [
        # every screen also lists widgets.STOP_BINDING first, which puts this one first in the footer
        Binding("space,escape", "stop", "STOP", key_display="space/esc", priority=True),
        Binding("ctrl+q", "quit", "Quit", priority=True),
        Binding("question_mark", "help", "Help", key_display="?"),
    ]

    COMMANDS = {CellCommands}

    def __init__(self, config: Any, cell: Any, image_renderer: str = "auto",
                 calibration_flow: Callable[[Any], Any] | None = None, start: str = "operator",
                 resume_dir: Any = None, offer_latest: bool = True) -> None:
        super().__init__()
        if start not in ("operator", "calibrate"):
            raise ValueError(f"start={start!r}: allowed: operator, calibrate")
        self.start = start
        self.config = config
        self.cell = cell
        self.image_renderer = image_renderer
        self.calibration_flow = calibration_flow
        """Builds the wizard's flow from the cell (default: fitngp.cell.calibrate.wizard_flow)."""
        self.operator = OperatorScreen()
        self._unsubscribe = None
        self.resume_dir = resume_dir
        """``fitngp run --resume RUN_DIR``: the UI opens on that run and ``r`` continues it."""
        self.offer_latest = offer_latest
        """Without ``resume_dir``: offer the newest unfinished run of the runs folder for ``r``."""

    def get_default_screen(self) -> Screen:
        return self.operator

    def on_mount(self) -> None:
        self._unsubscribe = self.cell.channel.subscribe(self._from_cell)
        self._offer_run()
        if self.start == "calibrate":  # `fitngp calibrate`: the wizard over the operator screen
            self.show_wizard()

    def _offer_run(self) -> None:
        """The run ``r`` continues: ``--resume RUN_DIR``, else the newest unfinished run on disk."""
        from fitngp.cell.runs import latest_run

        run = None
        try:
            if self.resume_dir is not None:
                run = self.cell.offer_run(self.resume_dir)
            elif self.offer_latest and self.start == "operator" and getattr(self.cell, "runs_dir", None):
                latest = latest_run(self.cell.runs_dir, finished=False)
                if latest is not None:
                    run = self.cell.offer_run(latest.root)
        except Exception as e:  # noqa: BLE001 - a broken run folder must not keep the UI from starting
            self.note(f"cannot offer the run {self.resume_dir}: {e}", "error")
            return
        if run is not None:
            self.note(f"{run.describe()} — r resumes it, s starts a new run ({run.root})")
            self.operator.refresh_state()

    def on_unmount(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()

    def _from_cell(self, item: object) -> None:
        """Called on whichever thread published: post_message is the thread-safe way in."""
        self.post_message(CellUpdate(item))

    def on_cell_update(self, message: CellUpdate) -> None:
        # a display error must never take the UI (and its STOP key) away while the arm moves
        try:
            self.operator.cell_update(message.item)
            screen = self.screen
            if screen is not self.operator and hasattr(screen, "cell_update"):
                screen.cell_update(message.item)
        except Exception as e:  # noqa: BLE001
            log.exception("showing %r failed", message.item)
            try:
                self.operator.query_one(CellLog).add(LogLine(f"display error: {type(e).__name__}: {e}", "error"))
            except Exception:  # noqa: BLE001
                pass

    def note(self, message: str, level: str = "info") -> None:
        """A line in the operator's log from the UI itself."""
        self.operator.cell_update(LogLine(message, level))

    # -- cell calls -----------------------------------------------------------------------------

    def cell_call(self, name: str, *args: Any) -> None:
        """Run the blocking ``cell.<name>(*args)`` in a worker thread; JobEnded reports back."""
        self._cell_worker(name, args)

    @work(thread=True, group="cell", exit_on_error=False)
    def _cell_worker(self, name: str, args: tuple) -> None:
        try:
            state = getattr(self.cell, name)(*args)
        except TransitionError as e:
            self.post_message(JobEnded(name, None, str(e)))
            return
        except Exception as e:  # noqa: BLE001 - the cell reports device faults as states; this is a bug or a crash
            log.exception("cell.%s failed", name)
            self.post_message(JobEnded(name, None, f"{name} failed: {type(e).__name__}: {e}"))
            return
        self.post_message(JobEnded(name, state))

    def cell_now(self, name: str) -> None:
        """An immediate, thread-safe cell call on the UI thread (pause, abort)."""
        try:
            getattr(self.cell, name)()
        except TransitionError as e:
            self.note(str(e), "warning")
        self.operator.refresh_state()  # PAUSING… / ABORTING… at once, not at the next poll

    def confirm_abort(self) -> None:
        """``a``: ask first — an abort ends the job (the run folder keeps what was done)."""
        from fitngp.tui.dialogs import Confirm

        def answered(yes: bool | None) -> None:
            if yes:
                self.cell_now("abort")
            else:
                self.note("abort cancelled")

        run = getattr(self.cell, "run_dir", None)
        self.push_screen(Confirm("Abort the job?", f"The job ends; {run or 'the run folder'} keeps what was "
                                 "done, but it cannot be resumed from the UI's r after a new job starts."), answered)

    def on_job_ended(self, message: JobEnded) -> None:
        if message.error:
            self.note(message.error, "warning" if message.state is None and "not allowed" in message.error
                      else "error")
            self.notify(message.error, severity="warning", timeout=4)
        self.operator.refresh_state()
        if message.state is State.DONE and message.what in ("run_job", "resume"):
            self.show_results()
        screen = self.screen
        if screen is not self.operator and hasattr(screen, "job_ended"):
            screen.job_ended(message)

    # -- keys -------------------------------------------------------------------------------------

    def action_stop(self) -> None:
        """STOP: the arm first, everything else after."""
        running = self.cell.machine.state in ACTIVE
        try:
            self.cell.stop()
        except Exception as e:  # noqa: BLE001 - never let a failed stop go unnoticed
            log.exception("cell.stop failed")
            self.note(f"STOP FAILED: {e} — use the pendant's e-stop", "error")
            return
        self.operator.refresh_state()
        self.note("STOP: arm.stop() sent" + ("; the job waits for r (resume) or a (abort)" if running else ""),
                  "warning")

    def action_help(self) -> None:
        from fitngp.tui.help import HelpScreen

        if not isinstance(self.screen, HelpScreen):
            self.push_screen(HelpScreen())

    def job_holds_the_cell(self) -> bool:
        """A stage runs (or is still ending): quitting needs a confirmation and a safe stop."""
        return self.cell.machine.state in ACTIVE or bool(getattr(self.cell, "worker_running", False))

    async def action_quit(self) -> None:
        from fitngp.tui.dialogs import Confirm, StoppingSafely

        if isinstance(self.screen, StoppingSafely):  # ctrl+q again while waiting: close now
            self.exit()
            return
        if isinstance(self.screen, Confirm) and self.screen.quitting:
            self.screen.dismiss(True)
            return
        if not self.job_holds_the_cell():
            self.exit()
            return

        def answered(yes: bool | None) -> None:
            if yes:
                self.quit_safely()
            else:
                self.note("quit cancelled")

        dialog = Confirm("Quit while a job runs?", "The arm stops now and the running stage ends at its next "
                         "safe point before the UI closes; the run stays resumable (fitngp run --resume).")
        dialog.quitting = True
        self.push_screen(dialog, answered)

    def quit_safely(self) -> None:
        """Stop the arm, then wait (a screen says so) until the job's thread has ended, then exit."""
        from fitngp.cell.machine import STATE_STAGE
        from fitngp.tui.dialogs import StoppingSafely

        state = self.cell.machine.state
        stage = STATE_STAGE.get(state)
        if state in ACTIVE:
            self.cell.stop()  # never leave the arm moving behind a closed UI
        self.note("quit: arm stopped; waiting for the stage to end", "warning")
        what = f"the {stage.value} stage" if stage is not None else ""
        self.push_screen(StoppingSafely(lambda: not self.job_holds_the_cell(), self.exit, what))

    def show_results(self) -> None:
        if isinstance(self.screen, ResultsScreen):
            self.screen.refresh_results()
        else:
            self.push_screen(ResultsScreen())

    def show_wizard(self) -> None:
        from fitngp.tui.wizard import CalibrationWizard

        if not isinstance(self.screen, CalibrationWizard):
            self.push_screen(CalibrationWizard())


def make_app(config: Any, cell: Any, image_renderer: str = "auto",
             calibration_flow: Callable[[Any], Any] | None = None, start: str = "operator",
             resume_dir: Any = None, offer_latest: bool = True) -> FitngpApp:
    """The app on ``cell`` (a :class:`fitngp.cell.cell.Cell`, real or simulated).

    ``image_renderer``: ``auto`` (the terminal's best graphics protocol), ``halfcell`` or
    ``unicode``. ``calibration_flow(cell)`` builds the wizard's steps (default:
    ``fitngp.cell.calibrate.wizard_flow``; tests pass their own). ``start="calibrate"`` opens the
    calibration wizard first (``fitngp calibrate``). ``resume_dir`` (``fitngp run --resume``): the
    UI opens on that run and ``r`` continues it; without it, the newest unfinished run of the
    cell's runs folder is offered (``offer_latest=False``: not).
    """
    return FitngpApp(config, cell, image_renderer=image_renderer, calibration_flow=calibration_flow, start=start,
                     resume_dir=resume_dir, offer_latest=offer_latest)


def run_app(config: Any, cell: Any, image_renderer: str = "auto",
            calibration_flow: Callable[[Any], Any] | None = None, start: str | None = None,
            resume_dir: Any = None) -> int:
    """Run the operator UI until the operator quits; stops and closes the cell on every path.

    ``start``: ``operator`` or ``calibrate`` (the wizard first); by default the wizard opens when
    a ``calibration_flow`` is given, as ``fitngp calibrate`` does. Returns an exit code: 0, or 1
    when the cell ended in a fault.
    """
    # textual-image asks the terminal about graphics support on import: before Textual owns it
    import textual_image.widget  # noqa: F401

    if start is None:  # `fitngp calibrate` passes its flow: open the wizard
        start = "calibrate" if calibration_flow is not None else "operator"
    app = make_app(config, cell, image_renderer=image_renderer, calibration_flow=calibration_flow, start=start,
                   resume_dir=resume_dir)
    final = None
    try:
        app.run()
        final = cell.machine.state
    finally:
        try:
            if cell.machine.state in ACTIVE:
                cell.stop()
        finally:
            cell.close()
    return 1 if final is State.FAULT else 0
