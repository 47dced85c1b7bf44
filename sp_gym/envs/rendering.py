"""Pygame rendering helpers shared by the sp_gym environments.

The module follows the conventions of gymnasium's ``classic_control``
renderers: pygame is an optional dependency that is imported lazily (only when
something is actually drawn), ``"human"`` mode opens a window and ticks a clock
at the environment's render fps, and ``"rgb_array"`` mode returns an
``(height, width, 3)`` ``uint8`` frame.

Importing this module never imports pygame, so environments can be created
(and stepped) without it; a :class:`gymnasium.error.DependencyNotInstalled`
error is raised only when rendering is requested.

World-to-screen convention used by the drawing functions: world ``y`` points
up, screen ``y`` points down, so ``screen_y = offset_y - world_y * scale``.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
from gymnasium.error import DependencyNotInstalled

if TYPE_CHECKING:  # pragma: no cover - only for static type checkers
    import pygame

__all__ = ["PygameRenderer", "draw_arm", "draw_interval"]

_RENDER_MODES = ("human", "rgb_array")

# Colours (RGB).
_WHITE = (255, 255, 255)
_BLACK = (0, 0, 0)
_JOINT = (40, 40, 40)
_SAFE_BLUE = (30, 90, 200)
_UNSAFE_RED = (220, 30, 30)
_OBSTACLE_RED = (204, 50, 50)
_TARGET_GREY = (190, 190, 190)
_SAFE_GREEN = (170, 225, 170)
_UNSAFE_SHADE = (255, 205, 205)
_TARGET_LINE = (0, 110, 0)
_REFERENCE_GREY = (120, 120, 120)

# Half-width of the square world window drawn by ``draw_arm``, in link lengths.
_ARM_WORLD_EXTENT = 2.6


def _import_pygame() -> ModuleType:
    """Imports pygame lazily.

    Returns:
        The ``pygame`` module.

    Raises:
        DependencyNotInstalled: If pygame cannot be imported.
    """
    try:
        import pygame
    except ImportError as e:
        raise DependencyNotInstalled(
            'pygame is not installed, run `pip install "sp-gym[render]"`'
        ) from e
    return pygame


def _import_gfxdraw() -> ModuleType:
    """Imports ``pygame.gfxdraw`` lazily.

    Returns:
        The ``pygame.gfxdraw`` module.

    Raises:
        DependencyNotInstalled: If pygame cannot be imported.
    """
    _import_pygame()
    try:
        from pygame import gfxdraw
    except ImportError as e:
        raise DependencyNotInstalled(
            'pygame is not installed, run `pip install "sp-gym[render]"`'
        ) from e
    return gfxdraw


class PygameRenderer:
    """Owns the pygame surface / window and the clock for one env.

    The drawing itself is delegated to a callback, so an environment's
    ``render`` method reduces to::

        return self.renderer.render(lambda surf: draw_arm(surf, ...))

    Attributes:
        render_mode: Either ``"human"`` or ``"rgb_array"``.
        width: Width of the surface in pixels.
        height: Height of the surface in pixels.
        fps: Frame rate the clock is ticked at in ``"human"`` mode.
    """

    def __init__(
        self, render_mode: str, width: int = 500, height: int = 500, fps: int = 100
    ) -> None:
        """Initialises the renderer; no pygame resources are created yet.

        Args:
            render_mode: ``"human"`` (draw to a window) or ``"rgb_array"``
                (return frames as arrays).
            width: Width of the surface in pixels.
            height: Height of the surface in pixels.
            fps: Frame rate for ``"human"`` mode.

        Raises:
            ValueError: If ``render_mode`` is not one of the supported modes.
        """
        if render_mode not in _RENDER_MODES:
            raise ValueError(
                f"Invalid render_mode {render_mode!r}; expected one of {_RENDER_MODES}."
            )
        self.render_mode = render_mode
        self.width = int(width)
        self.height = int(height)
        self.fps = int(fps)

        self.surf: pygame.Surface | None = None
        self.window: pygame.Surface | None = None
        self.clock: pygame.time.Clock | None = None
        self._display_open = False

    def render(self, draw: Callable[[pygame.Surface], None]) -> np.ndarray | None:
        """Draws one frame.

        The surface (and, in ``"human"`` mode, the window and clock) is created
        on the first call. The surface is filled white before ``draw`` is
        called on it.

        Args:
            draw: Callback that draws the scene onto the given surface.

        Returns:
            ``None`` in ``"human"`` mode; in ``"rgb_array"`` mode a copy of the
            frame as a ``(height, width, 3)`` ``uint8`` array.

        Raises:
            DependencyNotInstalled: If pygame is not installed.
        """
        pygame = _import_pygame()

        if self.render_mode == "human":
            if self.window is None:
                pygame.display.init()
                self._display_open = True
                self.window = pygame.display.set_mode((self.width, self.height))
            if self.clock is None:
                self.clock = pygame.time.Clock()
        if self.surf is None:
            self.surf = pygame.Surface((self.width, self.height))

        self.surf.fill(_WHITE)
        draw(self.surf)

        if self.render_mode == "human":
            assert self.window is not None and self.clock is not None
            self.window.blit(self.surf, (0, 0))
            pygame.event.pump()
            self.clock.tick(self.fps)
            pygame.display.flip()
            return None

        # render_mode == "rgb_array"
        pixels = pygame.surfarray.pixels3d(self.surf)
        try:
            frame = np.ascontiguousarray(
                np.transpose(np.array(pixels, dtype=np.uint8), axes=(1, 0, 2))
            )
        finally:
            del pixels  # releases the surface lock
        return frame

    def close(self) -> None:
        """Closes the window (if one was opened) and drops the surfaces.

        Safe to call several times, and a no-op if nothing was rendered.
        """
        if self._display_open:
            pygame = _import_pygame()
            pygame.display.quit()
            pygame.quit()
            self._display_open = False
        self.window = None
        self.surf = None
        self.clock = None


def _draw_filled_circle(
    surface: pygame.Surface,
    centre: tuple[int, int],
    radius: int,
    color: tuple[int, int, int],
) -> None:
    """Draws an anti-aliased filled circle.

    Args:
        surface: Surface to draw on.
        centre: Centre in screen pixels.
        radius: Radius in pixels.
        color: RGB colour.
    """
    gfxdraw = _import_gfxdraw()
    radius = max(int(radius), 1)
    gfxdraw.aacircle(surface, centre[0], centre[1], radius, color)
    gfxdraw.filled_circle(surface, centre[0], centre[1], radius, color)


def _draw_thick_line(
    surface: pygame.Surface,
    start: tuple[float, float],
    end: tuple[float, float],
    width: float,
    color: tuple[int, int, int],
) -> None:
    """Draws a thick anti-aliased segment with rounded ends.

    Args:
        surface: Surface to draw on.
        start: Start point in screen pixels.
        end: End point in screen pixels.
        width: Line thickness in pixels.
        color: RGB colour.
    """
    gfxdraw = _import_gfxdraw()
    p0 = np.asarray(start, dtype=np.float64)
    p1 = np.asarray(end, dtype=np.float64)
    direction = p1 - p0
    length = float(np.hypot(*direction))
    half = max(width / 2.0, 0.5)
    if length > 1e-9:
        normal = np.array([-direction[1], direction[0]]) / length * half
        corners = [
            tuple(p0 + normal),
            tuple(p1 + normal),
            tuple(p1 - normal),
            tuple(p0 - normal),
        ]
        gfxdraw.aapolygon(surface, corners, color)
        gfxdraw.filled_polygon(surface, corners, color)
    for p in (p0, p1):
        _draw_filled_circle(surface, (round(p[0]), round(p[1])), int(half), color)


def _arm_points(q: np.ndarray, link_length: float) -> np.ndarray:
    """Forward kinematics of the 2-link planar arm in world coordinates.

    Args:
        q: Joint angles ``(q1, q2)``; ``q = 0`` hangs straight down.
        link_length: Length of each link.

    Returns:
        A ``(3, 2)`` array with the base, elbow and end-effector positions
        (world frame, ``y`` up).
    """
    q1, q2 = float(q[0]), float(q[1])
    elbow = np.array([link_length * np.sin(q1), -link_length * np.cos(q1)])
    end = elbow + np.array(
        [link_length * np.sin(q1 + q2), -link_length * np.cos(q1 + q2)]
    )
    return np.stack([np.zeros(2), elbow, end])


def draw_arm(
    surface: pygame.Surface,
    q: np.ndarray,
    link_length: float,
    obstacle_centres: np.ndarray,
    obstacle_radius: float,
    q_target: np.ndarray,
    unsafe: bool,
) -> None:
    """Draws a 2-link planar arm among circular obstacles.

    The arm base sits at the centre of the surface. World coordinates have
    ``y`` up and span about ``+-2.6`` link lengths in the shorter surface
    dimension. The end effector is at
    ``p(q) = (l sin q1 + l sin(q1 + q2), -l cos q1 - l cos(q1 + q2))``.

    Drawing order: obstacles (filled red circles), the target configuration
    (faint grey arm), the arm links (thick lines, blue when safe and red when
    unsafe), and the joints (circles).

    Args:
        surface: Surface to draw on.
        q: Joint angles ``(q1, q2)`` in radians.
        link_length: Length ``l`` of each link in world units.
        obstacle_centres: Obstacle centres, shape ``(n, 2)`` (world frame);
            may be empty.
        obstacle_radius: Obstacle radius in world units.
        q_target: Target joint angles ``(q1, q2)``, drawn as a grey arm.
        unsafe: Whether the current state is unsafe (selects the arm colour).

    Raises:
        DependencyNotInstalled: If pygame is not installed.
    """
    _import_pygame()
    width, height = surface.get_size()
    scale = min(width, height) / (2.0 * _ARM_WORLD_EXTENT * float(link_length))
    offset = np.array([width / 2.0, height / 2.0])

    def to_screen(p: np.ndarray) -> np.ndarray:
        return np.array([offset[0] + p[0] * scale, offset[1] - p[1] * scale])

    def to_pixel(p: np.ndarray) -> tuple[int, int]:
        s = to_screen(p)
        return round(s[0]), round(s[1])

    link_width = 0.15 * link_length * scale
    joint_radius = round(0.09 * link_length * scale)

    # Obstacles.
    centres = np.asarray(obstacle_centres, dtype=np.float64).reshape(-1, 2)
    obstacle_px = round(float(obstacle_radius) * scale)
    for centre in centres:
        _draw_filled_circle(surface, to_pixel(centre), obstacle_px, _OBSTACLE_RED)

    # Target configuration (faint).
    target_pts = [to_screen(p) for p in _arm_points(np.asarray(q_target), link_length)]
    for a, b in itertools.pairwise(target_pts):
        _draw_thick_line(surface, tuple(a), tuple(b), 0.6 * link_width, _TARGET_GREY)

    # Current arm.
    arm_color = _UNSAFE_RED if unsafe else _SAFE_BLUE
    pts = _arm_points(np.asarray(q), link_length)
    screen_pts = [to_screen(p) for p in pts]
    for a, b in itertools.pairwise(screen_pts):
        _draw_thick_line(surface, tuple(a), tuple(b), link_width, arm_color)

    # Joints: base and elbow in dark grey, end effector in the arm colour.
    _draw_filled_circle(surface, to_pixel(pts[0]), joint_radius, _JOINT)
    _draw_filled_circle(surface, to_pixel(pts[1]), int(0.8 * joint_radius), _JOINT)
    _draw_filled_circle(surface, to_pixel(pts[2]), joint_radius, arm_color)


def draw_interval(
    surface: pygame.Surface,
    x: float,
    lower: float,
    upper: float,
    extent: tuple[float, float],
    unsafe: bool,
    z: float | None = None,
    z_label_value: float | None = None,
    target: float | None = None,
) -> None:
    """Draws a 1-D state on a horizontal axis with its safe interval.

    The axis spans ``extent`` (world units) across the surface width, with a
    small margin. The safe interval ``[lower, upper]`` is shaded green and the
    rest of the axis light red. The state ``x`` is a filled circle (blue when
    safe, red when unsafe); values outside ``extent`` are pinned to the edge.
    If ``z`` is given, the surface is split into two rows and ``z`` (the fast
    state) is drawn as a hollow circle on a second axis below, using the same
    ``extent``.

    Args:
        surface: Surface to draw on.
        x: The (slow) state.
        lower: Lower bound of the safe interval.
        upper: Upper bound of the safe interval.
        extent: ``(min, max)`` world range shown on the axes.
        unsafe: Whether the current state is unsafe (selects marker colour).
        z: Optional fast state, drawn as a hollow circle on the second axis.
        z_label_value: Optional reference value on the ``z`` axis (e.g. the
            slow-manifold value of ``z``), drawn as a short grey tick. Ignored
            when ``z`` is ``None``.
        target: Optional target for ``x``, drawn as a vertical line.

    Raises:
        ValueError: If ``extent`` is empty.
        DependencyNotInstalled: If pygame is not installed.
    """
    pygame = _import_pygame()
    lo, hi = float(extent[0]), float(extent[1])
    if not hi > lo:
        raise ValueError(f"extent must satisfy extent[0] < extent[1], got {extent!r}")

    width, height = surface.get_size()
    margin = 0.05 * width
    span_px = width - 2.0 * margin
    rows = 1 if z is None else 2
    row_height = height / rows

    def to_px(v: float) -> int:
        v = min(max(float(v), lo), hi)
        return round(margin + (v - lo) / (hi - lo) * span_px)

    left, right = to_px(lo), to_px(hi)
    marker_radius = max(3, int(min(0.2 * row_height, 0.04 * width)))
    band_half = max(marker_radius + 2, int(0.25 * row_height))
    marker_color = _UNSAFE_RED if unsafe else _SAFE_BLUE

    # Row 1: x with its safe interval.
    axis_y = round(0.5 * row_height)
    band_top = axis_y - band_half
    pygame.draw.rect(
        surface, _UNSAFE_SHADE, pygame.Rect(left, band_top, right - left, 2 * band_half)
    )
    safe_lo, safe_hi = max(float(lower), lo), min(float(upper), hi)
    if safe_hi > safe_lo:
        a, b = to_px(safe_lo), to_px(safe_hi)
        pygame.draw.rect(
            surface, _SAFE_GREEN, pygame.Rect(a, band_top, max(b - a, 1), 2 * band_half)
        )
    pygame.draw.line(surface, _BLACK, (left, axis_y), (right, axis_y), 2)
    if target is not None:
        tx = to_px(target)
        pygame.draw.line(
            surface, _TARGET_LINE, (tx, band_top), (tx, band_top + 2 * band_half), 3
        )
    _draw_filled_circle(surface, (to_px(x), axis_y), marker_radius, marker_color)

    # Row 2: the fast state z.
    if z is not None:
        z_axis_y = round(1.5 * row_height)
        pygame.draw.line(surface, _BLACK, (left, z_axis_y), (right, z_axis_y), 1)
        if z_label_value is not None:
            rx = to_px(z_label_value)
            pygame.draw.line(
                surface,
                _REFERENCE_GREY,
                (rx, z_axis_y - band_half // 2),
                (rx, z_axis_y + band_half // 2),
                2,
            )
        zx = to_px(z)
        gfxdraw = _import_gfxdraw()
        pygame.draw.circle(
            surface,
            marker_color,
            (zx, z_axis_y),
            marker_radius,
            max(2, marker_radius // 4),
        )
        gfxdraw.aacircle(surface, zx, z_axis_y, marker_radius, marker_color)
