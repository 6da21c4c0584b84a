"""pygame rendering of a BalArm system (extra ``[render]``), headless-capable via SDL's dummy driver."""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from gymnasium.error import DependencyNotInstalled

from ..physics import body_points
from ..physics import kernel as K

if TYPE_CHECKING:
    from .core import Task

W, H = 640, 480
SCALE = 220.0                 # pixels per metre
ORIGIN = (W * 0.5, H * 0.78)  # base COM at static equilibrium
EXAGGERATION = 20.0           # base bounce and pitch are drawn this many times larger


class Renderer:
    def __init__(self, mode: str, fps: int) -> None:
        if mode == "rgb_array":
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        try:
            import pygame
        except ImportError as e:  # pragma: no cover - exercised only without the extra
            raise DependencyNotInstalled(
                'pygame is not installed; run `pip install "balarm_env[render]"`') from e
        self.pg = pygame
        self.mode = mode
        self.fps = fps
        pygame.display.init()   # not pygame.init(): no audio device is wanted
        pygame.font.init()
        self.font = pygame.font.Font(None, 22)
        if mode == "human":
            self.window = pygame.display.set_mode((W, H))
            pygame.display.set_caption("BalArm")
            self.clock = pygame.time.Clock()
        self.surface = pygame.Surface((W, H))

    def _px(self, p: Sequence[float] | np.ndarray, y0: float) -> tuple[float, float]:
        return (ORIGIN[0] + SCALE * p[0], ORIGIN[1] - SCALE * (p[1] - y0))

    def draw(self, task: Task, x: np.ndarray, s: np.ndarray, t: float, act: np.ndarray) -> np.ndarray | None:
        pg = self.pg
        surf = self.surface
        surf.fill((250, 250, 248))
        qm, _, _ = task.plan.evaluate(t)
        y0 = x[K.X_Y]  # drawn relative to the current bounce, then exaggerated below
        from ..physics import static_equilibrium
        eq_y = getattr(self, "_eq_cache", (None, None))
        if eq_y[0] is not task:
            eq = static_equilibrium(*task.plan.starts, task.q3_start, task.fluid_start, task.params)
            self._eq_cache = (task, eq.y)
        y_s = self._eq_cache[1]
        y_draw = y_s + EXAGGERATION * (y0 - y_s)
        th_draw = EXAGGERATION * x[K.X_TH]
        pts = body_points([y_draw, th_draw, qm[0], qm[1], x[K.X_Q3]], task.params)
        p = task.params
        # ground and springs
        ground_y = ORIGIN[1] + 70
        pg.draw.line(surf, (90, 90, 90), (0, ground_y), (W, ground_y), 3)
        c, sn = math.cos(th_draw), math.sin(th_draw)
        for hx in (p.spring_h1, -p.spring_h2):
            top = self._px((hx * c, y_draw + hx * sn), y_s)
            n = 8
            zig = [(top[0] + (8 if k % 2 else -8) * (0 < k < n), top[1] + (ground_y - top[1]) * k / n)
                   for k in range(n + 1)]
            pg.draw.lines(surf, (60, 110, 60), False, zig, 2)
        # base plate
        hl, hh = p.base_length / 2, p.base_height / 2
        corners = [(-hl, -hh), (hl, -hh), (hl, hh), (-hl, hh)]
        poly = [self._px((cx * c - cy * sn, y_draw + cx * sn + cy * c), y_s) for cx, cy in corners]
        pg.draw.polygon(surf, (120, 130, 150), poly)
        # arms
        pg.draw.line(surf, (40, 60, 160), self._px(pts["main_pivot"], y_s), self._px(pts["elbow"], y_s), 9)
        pg.draw.line(surf, (70, 100, 200), self._px(pts["elbow"], y_s), self._px(pts["payload"], y_s), 7)
        pg.draw.circle(surf, (30, 30, 30), [int(v) for v in self._px(pts["payload"], y_s)], 10)
        pg.draw.line(surf, (180, 90, 30), self._px(pts["comp_pivot"], y_s), self._px(pts["tip"], y_s), 8)
        fill = x[K.X_MF] / max(p.fluid_max, 1e-9)
        tip = [int(v) for v in self._px(pts["tip"], y_s)]
        pg.draw.circle(surf, (200, 200, 200), tip, 18, 2)
        pg.draw.circle(surf, (40, 120, 220), tip, max(2, int(18 * math.sqrt(fill))))
        # fill gauge
        pg.draw.rect(surf, (60, 60, 60), (W - 40, 40, 18, 150), 2)
        hgt = int(146 * fill)
        pg.draw.rect(surf, (40, 120, 220), (W - 38, 40 + 148 - hgt, 14, hgt))
        # readouts
        lines = [f"t = {t:5.2f} s", f"pitch = {1e3 * x[K.X_TH]:+7.3f} mrad",
                 f"bounce dev = {1e3 * (y0 - y_s):+7.4f} mm", f"error torque = {s[K.S_TARMS]:+7.2f} N m",
                 f"tau3 = {s[K.S_TAU3]:+6.1f} N m   valve = {x[K.X_OPEN]:+5.2f}",
                 f"bellows = {x[K.X_MF]:5.2f} kg", f"(base motion drawn x{EXAGGERATION:.0f})"]
        for k, text in enumerate(lines):
            surf.blit(self.font.render(text, True, (20, 20, 20)), (12, 10 + 20 * k))
        if self.mode == "human":
            self.window.blit(surf, (0, 0))
            pg.event.pump()
            pg.display.flip()
            self.clock.tick(self.fps)
            return None
        return np.ascontiguousarray(np.transpose(pg.surfarray.pixels3d(surf), (1, 0, 2)), dtype=np.uint8)

    def close(self) -> None:
        if self.mode == "human":
            self.pg.display.quit()
