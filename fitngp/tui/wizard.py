"""The calibration wizard (placeholder until the calibration flow lands)."""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.screen import Screen
from textual.widgets import Footer, Static


class CalibrationWizard(Screen):
    BINDINGS = [Binding("b", "back", "Back")]

    def compose(self) -> ComposeResult:
        yield Static("calibration wizard")
        yield Footer()

    def action_back(self) -> None:
        self.app.pop_screen()
