"""The picture of the arm wiping: MuJoCo offscreen frames of a Basic wipe, side by side in one PNG.

Run as ``python -m ttnpb.experiments.render OUT.png SETTINGS_JSON`` by the reproduction's render stage, in
a fresh process per OpenGL backend, because MuJoCo reads ``MUJOCO_GL`` once, when it loads.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from ttnpb.config import ConfigError, check_field_types


@dataclass(frozen=True)
class RenderSettings:
    """The picture of the arm wiping (MuJoCo offscreen, software OpenGL)."""

    enabled: bool = True
    surface: str = "foam"
    steps: int = 40  # control steps wiped before the frames are taken
    frames: int = 4  # frames side by side in the picture
    width: int = 480  # [px] per frame
    height: int = 360  # [px]

    def __post_init__(self) -> None:
        check_field_types(self, "render")
        for name in ("steps", "frames", "width", "height"):
            value = getattr(self, name)
            if value <= 0:  # an integer: check_field_types
                raise ConfigError(f"render.{name} = {value!r}: expected a positive integer")


def render_wiping_picture(out_path: str | Path, settings: RenderSettings) -> Path:
    """Wipe ``settings.steps`` steps with the Basic input on the simulator and save ``settings.frames``
    offscreen frames, side by side, as one PNG. Needs OpenGL (``MUJOCO_GL`` set before mujoco loads)."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    import numpy as np

    from ttnpb.envs.wipe import SimCamera, WipeEnv, basic_agent

    env = WipeEnv(surface=settings.surface, max_steps=settings.steps)
    try:
        observation, _ = env.reset(seed=0)
        camera = SimCamera(env.robot, settings.width, settings.height, follow=False)
        agent = basic_agent(env)
        every = max(1, settings.steps // settings.frames)
        frames, times = [], []
        for step in range(1, settings.steps + 1):
            observation, _, terminated, truncated, info = env.step(agent(observation))
            if step % every == 0 and len(frames) < settings.frames:
                frames.append(camera.render())
                times.append(step * env.robot.control_period)
            if terminated or truncated:
                break
        if not frames:
            frames.append(camera.render())
            times.append(env.elapsed_steps * env.robot.control_period)
        camera.close()
    finally:
        env.close()
    aspect = settings.height / settings.width
    fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 3.2 * aspect), squeeze=False)
    for ax, frame, t in zip(axes[0], frames, times, strict=True):
        ax.imshow(np.asarray(frame))
        ax.set_title(f"t = {t:.1f} s", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, out_path, dpi=110)


def settings_json(settings: RenderSettings) -> str:
    return json.dumps(dataclasses.asdict(settings))


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m ttnpb.experiments.render OUT.png SETTINGS_JSON", file=sys.stderr)
        return 2
    render_wiping_picture(args[0], RenderSettings(**json.loads(args[1])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
