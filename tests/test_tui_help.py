"""A UI that explains itself (#24 item 6): ``?`` shows every key, what it does, when it acts and
whether it acts now; at 80 columns the footer keeps STOP, quit and help."""

from __future__ import annotations

import asyncio

import pytest
from test_tui_app import wait_for
from test_tui_fakecell import fake_cell

from fitngp.cell.machine import State
from fitngp.tui.app import make_app
from fitngp.tui.help import KEY_HELP, HelpScreen

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def operator_now(table) -> dict[str, str]:
    """key → "yes"/"no" for the operator screen's rows of the help table."""
    out, section = {}, None
    for k, n in zip(table.columns[0].cells, table.columns[3].cells):
        if not str(n) and not isinstance(k, str):
            section = str(k)
        elif section == "operator":
            out[str(k)] = str(n)
    return out


def test_question_mark_shows_the_key_help_on_every_screen(tmp_path):
    cell = fake_cell(tmp_path)

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.press("question_mark")
            await wait_for(pilot, lambda: isinstance(app.screen, HelpScreen), what="the help screen")
            table = app.screen.key_table()
            keys = [str(c) for c in table.columns[0].cells]
            does = [str(c) for c in table.columns[1].cells]
            now = operator_now(table)
            assert {"space / esc", "c", "s", "p", "r", "a", "v", "k", "ctrl+q", "?"} <= set(keys)
            assert any("STOP" in d for d in does) and "idle" in [str(c) for c in table.columns[2].cells]
            assert now["c"] == "yes" and now["s"] == "no"  # idle: connect acts, start does not
            await pilot.press("question_mark")
            await wait_for(pilot, lambda: app.screen is app.operator, what="help closed")
            await pilot.press("c")
            await wait_for(pilot, lambda: cell.state is State.READY, what="ready")
            await pilot.press("question_mark")
            await wait_for(pilot, lambda: isinstance(app.screen, HelpScreen), what="the help screen")
            now = operator_now(app.screen.key_table())
            assert now["s"] == "yes" and now["c"] == "no"
            await pilot.press("q")
            await pilot.press("v")
            await pilot.press("question_mark")  # the results screen too
            await wait_for(pilot, lambda: isinstance(app.screen, HelpScreen), what="help over the results")
    asyncio.run(main())


def test_every_operator_key_is_in_the_help():
    from fitngp.tui.operator import OperatorScreen

    helped = {k for screen, k, _, _ in KEY_HELP if screen == "operator"}
    keys = {b.key for b in OperatorScreen.BINDINGS if b.key not in ("space", "ctrl+q", "question_mark")}
    assert keys <= helped


def palette_has_hits(app, name: str) -> bool:
    """The palette's highlighted hit is the command ``name`` (its search has caught up)."""
    from textual.command import CommandList, CommandPalette

    if not isinstance(app.screen, CommandPalette):
        return False
    lst = app.screen.query(CommandList)
    if not lst or lst.first().option_count == 0 or lst.first().highlighted is None:
        return False
    prompt = lst.first().get_option_at_index(lst.first().highlighted).prompt
    return name in getattr(prompt, "plain", str(prompt))


def test_the_command_palette_has_the_cell_commands_and_asks_the_cell_first(tmp_path):
    cell = fake_cell(tmp_path)
    notes = []

    async def main():
        app = make_app(cell.config, cell, image_renderer="halfcell")
        async with app.run_test(size=(120, 40)) as pilot:
            real_note = app.note
            app.note = lambda m, level="info": (notes.append(m), real_note(m, level))
            await pilot.press("ctrl+p")
            await pilot.press(*"Start a job")
            await wait_for(pilot, lambda: palette_has_hits(app, "Start a job"), what="the palette's hit")
            await pilot.press("enter")
            await wait_for(pilot, lambda: any("not connected" in n for n in notes), what="the refusal")
            assert cell.state is State.IDLE
            await pilot.press("ctrl+p")
            await pilot.press(*"Connect the")
            await wait_for(pilot, lambda: palette_has_hits(app, "Connect the cell"), what="the palette's hit")
            await pilot.press("enter")
            await wait_for(pilot, lambda: cell.state is State.READY, what="connected from the palette")
    asyncio.run(main())
