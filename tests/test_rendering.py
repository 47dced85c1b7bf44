"""Tests for sp_gym.envs.rendering (headless, SDL dummy video driver)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from gymnasium.error import DependencyNotInstalled

_MODULE_PATH = Path(__file__).resolve().parents[1] / "sp_gym" / "envs" / "rendering.py"


def _load_by_path(name: str = "_sp_gym_rendering_under_test") -> ModuleType:
    """Loads rendering.py by file path (works before the package exists)."""
    spec = importlib.util.spec_from_file_location(name, _MODULE_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


try:
    from sp_gym.envs import rendering
except ImportError:  # package not importable yet
    rendering = _load_by_path()

W = H = 500
L = 1.0
EXTENT = 2.6  # world half-width in link lengths (documented in draw_arm)


@pytest.fixture(autouse=True)
def _headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")


@pytest.fixture
def pygame(_headless: None) -> ModuleType:
    return pytest.importorskip("pygame")


def _world_to_screen(p: tuple[float, float]) -> tuple[int, int]:
    scale = min(W, H) / (2 * EXTENT * L)
    return round(W / 2 + p[0] * scale), round(H / 2 - p[1] * scale)


def _red(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 150) & (g < 110) & (b < 110)


def _blue(img: np.ndarray) -> np.ndarray:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (b > 150) & (r < 100) & (g < 150)


def _render(draw) -> np.ndarray:
    renderer = rendering.PygameRenderer("rgb_array", width=W, height=H)
    try:
        frame = renderer.render(draw)
    finally:
        renderer.close()
    assert frame is not None
    return frame


def _arm(unsafe: bool, q=(0.0, 0.0), obstacles=((1.5, 1.5),), q_target=(np.pi, 0.0)):
    return _render(
        lambda s: rendering.draw_arm(
            s, np.array(q), L, np.array(obstacles), 0.3, np.array(q_target), unsafe
        )
    )


def test_no_pygame_import_at_module_import(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pygame", None)
    module = _load_by_path("_sp_gym_rendering_no_pygame")
    renderer = module.PygameRenderer("rgb_array")  # construction needs no pygame
    renderer.close()


def test_missing_pygame_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pygame", None)
    renderer = rendering.PygameRenderer("rgb_array")
    with pytest.raises(DependencyNotInstalled, match="pygame is not installed"):
        renderer.render(lambda surf: None)
    with pytest.raises(DependencyNotInstalled):
        rendering.draw_arm(
            None, np.zeros(2), 1.0, np.zeros((0, 2)), 0.1, np.zeros(2), False
        )
    with pytest.raises(DependencyNotInstalled):
        rendering.draw_interval(None, 0.0, -1.0, 1.0, (-2.0, 2.0), False)


def test_invalid_render_mode() -> None:
    with pytest.raises(ValueError, match="ansi"):
        rendering.PygameRenderer("ansi")


def test_rgb_array_shape_dtype(pygame: ModuleType) -> None:
    renderer = rendering.PygameRenderer("rgb_array", width=320, height=200)
    frame = renderer.render(
        lambda surf: surf.fill((255, 0, 0), pygame.Rect(0, 0, 10, 5))
    )
    assert isinstance(frame, np.ndarray)
    assert frame.shape == (200, 320, 3) and frame.dtype == np.uint8
    # Orientation: (row, col) indexing, white background, red top-left corner.
    assert tuple(frame[0, 0]) == (255, 0, 0) and tuple(frame[4, 9]) == (255, 0, 0)
    assert tuple(frame[5, 0]) == (255, 255, 255) and tuple(frame[0, 10]) == (
        255,
        255,
        255,
    )
    # Frame is a copy: a second render does not modify it.
    frame2 = renderer.render(lambda surf: None)
    assert tuple(frame[0, 0]) == (255, 0, 0) and tuple(frame2[0, 0]) == (255, 255, 255)
    renderer.close()
    renderer.close()


def test_human_mode_and_double_close(pygame: ModuleType) -> None:
    renderer = rendering.PygameRenderer("human", width=100, height=80, fps=1000)
    assert renderer.render(lambda surf: None) is None
    assert pygame.display.get_init()
    renderer.close()
    assert not pygame.display.get_init()
    renderer.close()


def test_close_without_render() -> None:
    renderer = rendering.PygameRenderer("human")
    renderer.close()
    renderer.close()


def test_arm_colour_safe_vs_unsafe(pygame: ModuleType) -> None:
    safe, unsafe = _arm(False), _arm(True)
    n_blue_safe, n_blue_unsafe = _blue(safe).sum(), _blue(unsafe).sum()
    n_red_safe, n_red_unsafe = _red(safe).sum(), _red(unsafe).sum()
    assert n_blue_safe > 1000 and n_blue_unsafe == 0
    assert n_red_unsafe - n_red_safe > 1000  # obstacles are red in both
    # Where the safe arm is blue, the unsafe arm is red.
    assert _red(unsafe)[_blue(safe)].mean() > 0.95


def test_arm_geometry(pygame: ModuleType) -> None:
    # q = 0 hangs straight down (y up in world, down on screen).
    down = _arm(False, q=(0.0, 0.0))
    assert _blue(down)[_world_to_screen((0.0, -1.5))[::-1]]
    assert not _blue(down)[_world_to_screen((0.0, 1.5))[::-1]]
    # q1 = pi/2 points along +x (to the right).
    right = _arm(False, q=(np.pi / 2, 0.0))
    assert _blue(right)[_world_to_screen((1.5, 0.0))[::-1]]
    assert not _blue(right)[_world_to_screen((-1.5, 0.0))[::-1]]
    # Target configuration (pointing up) is drawn grey.
    col, row = _world_to_screen((0.0, 1.5))
    r, g, b = down[row, col].astype(int)
    assert 150 < r < 230 and abs(r - g) < 10 and abs(r - b) < 10


def test_obstacles_at_expected_pixels(pygame: ModuleType) -> None:
    obstacles = ((1.5, 1.5), (-1.8, 0.5), (0.5, -2.2))
    frame = _arm(False, obstacles=obstacles)
    red = _red(frame)
    for centre in obstacles:
        col, row = _world_to_screen(centre)
        assert red[row, col], centre
    # No obstacle in the (empty) upper-left quadrant.
    col, row = _world_to_screen((-1.5, 1.5))
    assert not red[row, col]
    # Empty obstacle array is accepted.
    empty = _arm(False, obstacles=np.zeros((0, 2)))
    assert _red(empty).sum() == 0


def _marker_col(mask: np.ndarray) -> float:
    cols = np.nonzero(mask)[1]
    assert cols.size > 0
    return float(cols.mean())


def _interval(x, unsafe, **kw) -> np.ndarray:
    return _render(
        lambda s: rendering.draw_interval(s, x, -1.0, 1.0, (-3.0, 3.0), unsafe, **kw)
    )


def test_interval_marker_side(pygame: ModuleType) -> None:
    below, above, inside = (
        _interval(-2.5, True),
        _interval(2.5, True),
        _interval(0.0, False),
    )
    # Safe interval [-1, 1] maps to columns [~175, ~325] of a 500 px image.
    assert _marker_col(_red(below)) < 150
    assert _marker_col(_red(above)) > 350
    assert abs(_marker_col(_blue(inside)) - W / 2) < 5
    assert _blue(below).sum() == 0 and _red(inside).sum() == 0
    # Shading: green inside the interval, light red outside, on the axis row.
    row = H // 2 - 60
    r, g, b = inside[row, W // 2].astype(int)
    assert g > r and g > b
    r, g, b = inside[row, 60].astype(int)
    assert r > 230 and r > g + 30 and r > b + 30
    # Out-of-extent state is pinned to the edge, still visible.
    assert _marker_col(_red(_interval(-10.0, True))) < 50


def test_interval_with_z_and_target(pygame: ModuleType) -> None:
    frame = _interval(-2.0, True, z=2.0, z_label_value=0.0, target=0.5)
    red = _red(frame)
    top, bottom = red[: H // 2], red[H // 2 :]
    assert _marker_col(top) < W / 2  # x on the left, upper row
    assert _marker_col(bottom) > W / 2  # z on the right, lower row
    # z marker is hollow: its centre is not marker-coloured.
    zc = round(W * 0.05 + (2.0 + 3.0) / 6.0 * W * 0.9)
    assert not red[int(1.5 * H / 2), zc]
    # Target line at x = 0.5 (dark green).
    tc = round(W * 0.05 + (0.5 + 3.0) / 6.0 * W * 0.9)
    r, g, b = frame[H // 4 - 30, tc].astype(int)
    assert g > 80 and r < 60 and b < 60


def test_interval_bad_extent(pygame: ModuleType) -> None:
    surf = pygame.Surface((10, 10))
    with pytest.raises(ValueError):
        rendering.draw_interval(surf, 0.0, -1.0, 1.0, (1.0, 1.0), False)
