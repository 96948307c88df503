"""Pillow drawing of the arena.

Draws the robot, goal, obstacles with their radius and velocity, prediction samples and sensor range,
plus whatever the render hooks draw on top (e.g. a filter's dynamic zones).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from PIL import Image, ImageDraw

Color = tuple[int, int, int]

ROBOT = (230, 120, 20)
GOAL = (200, 30, 30)
OBSTACLE = (40, 90, 200)
SAMPLE = (120, 160, 230)
SENSOR = (200, 200, 200)
TEXT = (20, 20, 20)


class Canvas:
    """An RGB image with world coordinates (metres, y up) centred on the origin.

    Args:
        extent: half width [m] of the square world window drawn.
        size: image side [px].
    """

    def __init__(self, extent: float, size: int = 600) -> None:
        self.size = size
        self.scale = size / (2.0 * extent)
        self.extent = extent
        self.image = Image.new("RGB", (size, size), (255, 255, 255))
        self.draw = ImageDraw.Draw(self.image)

    def to_px(self, xy: Sequence[float]) -> tuple[float, float]:
        """Pixel coordinates (column, row) [px] of the world point ``xy`` (2,) [m]."""
        return ((xy[0] + self.extent) * self.scale, (self.extent - xy[1]) * self.scale)

    def circle(self, center, radius: float, outline: Color | None = (0, 0, 0), width: int = 1,
               fill: Color | None = None) -> None:
        """Draw a circle of ``radius`` [m] around the world point ``center`` (2,) [m]; ``width`` in px."""
        x, y = self.to_px(center)
        r = radius * self.scale
        self.draw.ellipse([x - r, y - r, x + r, y + r], outline=outline, width=width, fill=fill)

    def line(self, points, color: Color = (0, 0, 0), width: int = 1) -> None:
        """Draw a polyline through the world points ``points`` (K, 2) [m]; ``width`` in px."""
        self.draw.line([self.to_px(p) for p in points], fill=color, width=width)

    def text(self, xy, string: str, color: Color = TEXT) -> None:
        """Write ``string`` with its top-left corner at the world point ``xy`` (2,) [m]."""
        self.draw.text(self.to_px(xy), string, fill=color)

    def text_px(self, xy_px, string: str, color: Color = TEXT) -> None:
        """Write ``string`` with its top-left corner at the pixel ``xy_px`` (2,) [px]."""
        self.draw.text(tuple(xy_px), string, fill=color)

    def points(self, xy: np.ndarray, color: Color, radius_px: float = 1.5) -> None:
        """Draw a filled dot of ``radius_px`` [px] at each world point of ``xy`` (K, 2) [m]."""
        for x, y in (self.to_px(p) for p in xy):
            self.draw.ellipse([x - radius_px, y - radius_px, x + radius_px, y + radius_px], fill=color)

    def to_array(self) -> np.ndarray:
        """Return the image as a (size, size, 3) uint8 RGB array."""
        return np.asarray(self.image, dtype=np.uint8)


def draw_scene(canvas: Canvas, env, hooks: Sequence[Callable[[Canvas], None]] = ()) -> None:
    """Draw the current state of a :class:`crowd_gym.env.CrowdNavEnv` on ``canvas``."""
    cfg = env.config
    half = cfg.arena_size / 2
    canvas.line([(-half, -half), (half, -half), (half, half), (-half, half), (-half, -half)], (0, 0, 0), 2)
    robot = env.robot
    canvas.circle(robot.position, cfg.sensor_range, outline=SENSOR)
    goal = env.scenario.robot_goal
    canvas.circle(goal, cfg.goal_tolerance, outline=GOAL, width=2)
    canvas.line([goal - (0.25, 0), goal + (0.25, 0)], GOAL, 2)
    canvas.line([goal - (0, 0.25), goal + (0, 0.25)], GOAL, 2)
    obs = env.last_observation
    if obs is not None:
        mask = obs["obstacle_mask"].astype(bool)
        canvas.points(obs["prediction_samples"][mask].reshape(-1, 2), SAMPLE)
    crowd = env.crowd
    for p, v, r in zip(crowd.positions, crowd.velocities, crowd.radii, strict=True):
        canvas.circle(p, r, outline=OBSTACLE, width=2)
        canvas.line([p, p + v], OBSTACLE, 2)
    if len(env.trajectory) > 1:
        canvas.line(env.trajectory, ROBOT, 2)
    canvas.circle(robot.position, cfg.robot_radius, outline=ROBOT, fill=ROBOT)
    canvas.line([robot.position, robot.position + robot.velocity], (0, 0, 0), 2)
    if cfg.robot == "unicycle":  # the heading: a radius of the body disc
        tip = robot.position + cfg.robot_radius * np.array([np.cos(robot.heading), np.sin(robot.heading)])
        canvas.line([robot.position, tip], (255, 255, 255), 3)
    canvas.text_px((8, 8), f"t = {env.elapsed_time:5.1f} s", TEXT)
    for hook in hooks:
        hook(canvas)


class HumanWindow:
    """A matplotlib window that shows successive frames (``render_mode="human"``).

    Without a display (matplotlib picks a non-interactive backend such as Agg) there is nothing to
    show: the window warns once, keeps the latest frame in ``last_frame`` and never sleeps.
    """

    def __init__(self, fps: int) -> None:
        import matplotlib
        from matplotlib.backends import BackendFilter, backend_registry

        self._pause = 1.0 / fps
        self.last_frame: np.ndarray | None = None
        non_interactive = backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE)
        self.headless = matplotlib.get_backend().lower() in non_interactive
        if self.headless:
            import gymnasium as gym

            gym.logger.warn(
                f"render_mode='human' without a display (matplotlib backend {matplotlib.get_backend()!r}): frames are "
                "not shown; use render_mode='rgb_array' to record them"
            )
            return
        import matplotlib.pyplot as plt

        self._plt = plt
        plt.ion()
        self.fig, self.ax = plt.subplots(figsize=(6, 6))
        self.ax.set_axis_off()
        self._im = None

    def show(self, frame: np.ndarray) -> None:
        """Show ``frame`` (H, W, 3) uint8 and wait one frame period (headless: only keep it)."""
        self.last_frame = frame
        if self.headless:
            return
        if self._im is None:
            self._im = self.ax.imshow(frame)
        else:
            self._im.set_data(frame)
        self._plt.pause(self._pause)

    def close(self) -> None:
        """Close the matplotlib figure (nothing to do when headless)."""
        if not self.headless:
            self._plt.close(self.fig)
