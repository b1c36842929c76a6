"""A live pygame window for frames from :func:`stigmax.render.frames.render_frame`.

pygame is imported when a :class:`Viewer` is created, never at module import, so importing stigmax
opens no window, initialises no SDL and prints no pygame banner. To run without a display (CI, servers),
the *caller* sets ``SDL_VIDEODRIVER=dummy`` before creating the viewer; the library never writes
environment variables itself.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np

from stigmax._closing import Closing


class Viewer(Closing):
    """Shows RGB frames in a window, with pause and quit keys and an optional frame-rate cap.

    Keys: ``space`` pauses and resumes (while paused, :meth:`show` waits, which pauses the caller's
    simulation loop too), ``Esc`` or ``q`` quits; closing the window also quits.

    Example:
        >>> with Viewer("foraging", fps=30) as viewer:  # doctest: +SKIP
        ...     while viewer.show(render_frame(env.render_scene(state))):
        ...         state = advance(state)
    """

    def __init__(self, title: str = "stigmax", fps: float | None = 30.0) -> None:
        """Initialises pygame's display; the window itself opens with the first frame.

        Args:
            title: the window caption.
            fps: the most frames per second :meth:`show` lets through (it sleeps to hold the rate);
                ``None`` or ``0`` shows frames as fast as they come.
        """
        # The banner pygame prints on import would land in every user's stdout.
        with contextlib.redirect_stdout(io.StringIO()):
            import pygame
        self._pg: Any = pygame
        pygame.display.init()
        self.title = title
        self.fps = float(fps) if fps else 0.0
        self._clock = pygame.time.Clock()
        self._screen: Any = None
        self._size: tuple[int, int] | None = None
        self.paused = False
        self._open = True

    @property
    def is_open(self) -> bool:
        """False once the user quit or :meth:`close` ran."""
        return self._open

    def show(self, frame: np.ndarray) -> bool:
        """Displays one frame and handles the keyboard and window events.

        Args:
            frame: ``(H, W, 3)`` uint8 RGB, row 0 at the top. The window follows the frame's size.

        Returns:
            False when the user closed the window or pressed ``Esc``/``q`` (the window is then closed
            and further calls return False at once); True otherwise.
        """
        if not self._open:
            return False
        pg = self._pg
        rgb = np.ascontiguousarray(frame)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) uint8 frame, got {rgb.dtype} {rgb.shape}")
        h, w = rgb.shape[:2]
        if self._screen is None or self._size != (w, h):
            self._screen = pg.display.set_mode((w, h))
            pg.display.set_caption(self.title)
            self._size = (w, h)
        self._screen.blit(pg.image.frombuffer(rgb.tobytes(), (w, h), "RGB"), (0, 0))
        pg.display.flip()
        self._handle_events(pg.event.get())
        while self._open and self.paused:
            # Waiting on the event queue sleeps instead of spinning; the timeout keeps the window
            # responsive to the window manager.
            event = pg.event.wait(100)
            self._handle_events([event] if event.type != pg.NOEVENT else [])
        if not self._open:
            return False
        if self.fps > 0:
            self._clock.tick(self.fps)
        return True

    def _handle_events(self, events: list[Any]) -> None:
        pg = self._pg
        for event in events:
            if event.type == pg.QUIT:
                self.close()
                return
            if event.type == pg.KEYDOWN:
                if event.key in (pg.K_ESCAPE, pg.K_q):
                    self.close()
                    return
                if event.key == pg.K_SPACE:
                    self.paused = not self.paused
                    caption = f"{self.title} (paused)" if self.paused else self.title
                    pg.display.set_caption(caption)

    def close(self) -> None:
        """Closes the window; safe to call more than once."""
        if not self._open:
            return
        self._open = False
        self.paused = False
        self._screen = None
        self._pg.display.quit()
