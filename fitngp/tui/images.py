"""Images in the terminal: textual-image's best protocol, or a half-block / unicode fallback.

textual-image asks the terminal what it supports when ``textual_image.widget`` is first imported,
which must happen before Textual takes over the terminal: :func:`fitngp.tui.app.run_app` imports
this module first. Tests force ``"halfcell"`` so snapshots do not depend on the terminal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from textual.app import ComposeResult
from textual.containers import Vertical
from textual.widgets import Static

RENDERERS = ("auto", "halfcell", "unicode")


def image_class(renderer: str = "auto") -> type:
    """The textual-image widget class for ``renderer`` (one of :data:`RENDERERS`)."""
    from textual_image import widget as ti

    if renderer == "halfcell":
        return ti.HalfcellImage
    if renderer == "unicode":
        return ti.UnicodeImage
    if renderer == "auto":
        return ti.Image
    raise ValueError(f"image renderer {renderer!r}: allowed: {', '.join(RENDERERS)}")


class ImagePane(Vertical):
    """A titled image that shows a placeholder until it has a file, and the file's name below it."""

    DEFAULT_CSS = """
    ImagePane { height: 1fr; }
    ImagePane > .image-title { height: 1; text-style: bold; }
    ImagePane > .image-caption { height: 1; color: $text-muted; }
    ImagePane > .image-empty { height: 1fr; content-align: center middle; color: $text-muted; }
    ImagePane > .image { width: auto; height: 1fr; max-width: 100%; }
    """

    def __init__(self, title: str, renderer: str = "auto", empty: str = "no image yet", **kw) -> None:
        super().__init__(**kw)
        self._title = title
        self._renderer = renderer
        self._empty = empty
        self.path: Path | None = None
        self._pending: tuple[str | Path | None] | None = None

    def compose(self) -> ComposeResult:
        yield Static(self._title, classes="image-title")
        yield Static(self._empty, classes="image-empty")
        image = image_class(self._renderer)(classes="image")
        image.display = False
        yield image
        yield Static("", classes="image-caption")

    def on_mount(self) -> None:
        if self._pending is not None:
            self.show(self._pending[0])

    def show(self, path: str | Path | None) -> None:
        """Show the image at ``path`` (None: the placeholder). A file that cannot be read shows why.
        Before the pane's own parts exist (a screen's ``on_mount`` can come first) the path waits
        for them."""
        from textual.css.query import NoMatches

        try:
            image: Any = self.query_one(".image")  # textual-image's widget; its class depends on the renderer
        except NoMatches:
            self._pending = (path,)
            return
        self._pending = None
        empty = self.query_one(".image-empty", Static)
        caption = self.query_one(".image-caption", Static)
        if path is None:
            self.path = None
            image.display, empty.display = False, True
            caption.update("")
            return
        path = Path(path)
        if path == self.path:
            return
        try:
            from PIL import Image as PILImage

            with PILImage.open(path) as im:  # decode now: a half-written file fails here, not in render
                pil = im.convert("RGB")
        except Exception as e:  # noqa: BLE001 - show any unreadable file as a message
            empty.update(f"cannot show {path.name}: {e}")
            image.display, empty.display = False, True
            return
        self.path = path
        image.image = pil
        image.display, empty.display = True, False
        caption.update(path.name)
