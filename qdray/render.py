"""Pictures of an ANT-MAZE episode: MuJoCo's offscreen renderer, seen from above the maze.

``episode_gif`` plays one noiseless episode of one policy in ``AntMazeEnv`` and writes an
animated GIF of it (``frames`` pictures spread over the episode, the score in a corner). It
needs an OpenGL context without a display, which MuJoCo picks from ``MUJOCO_GL`` when it is first
imported (``egl`` or ``osmesa``): ``render_in_subprocess`` therefore renders in a fresh Python
with ``MUJOCO_GL=egl`` unless the environment says otherwise, so a run never depends on a
display. Where no context can be made, :class:`RenderError` says so and a run logs its other
artifacts without the picture.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from qdray.mlp import TanhPolicies
from qdray.td3 import BatchedActors

#: The hidden layers' nonlinearity of the policy played: QD-TD3's actor's, or the ME-ES code's
#: network's (the ES family's default, qdray.mlp).
ACTIVATIONS = {"relu": BatchedActors, "tanh": TanhPolicies}


class RenderError(RuntimeError):
    """No offscreen OpenGL context could be made."""


def _top_camera():
    import mujoco

    from qdray.envs import ant_maze

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (ant_maze.FLOOR_CENTRE[0], ant_maze.FLOOR_CENTRE[1], 0.0)
    cam.distance = 95.0
    cam.elevation = -90.0
    cam.azimuth = 90.0
    return cam


def episode_frames(
    params: np.ndarray,
    hidden: tuple[int, ...],
    seed: int = 0,
    frames: int = 60,
    size: int = 320,
    max_episode_steps: int | None = None,
    hidden_activation: str = "relu",
) -> tuple[list[np.ndarray], list[int], np.ndarray]:
    """Plays one noiseless episode of the policy ``params`` and renders it from above.

    Args:
        params: ``(p,)`` or ``(1, p)`` flat actor parameters (an archive member's).
        hidden: the actor's hidden layer sizes.
        hidden_activation: ``"relu"`` (QD-TD3's actor) or ``"tanh"`` (the ME-ES code's
            network, :mod:`qdray.mlp`).
        seed: the start state's seed.
        frames: pictures taken, evenly over the episode (the last step included).
        size: width and height of a picture, in pixels.
        max_episode_steps: the episode's length (default: the spec's 3000).

    Returns:
        The pictures, ``(size, size, 3)`` uint8 each, the step each was taken at, and the
        torso's ``(steps + 1, 2)`` path.

    Raises:
        RenderError: no offscreen OpenGL context (see the module's docstring).
    """
    import mujoco

    from qdray.envs import ant_maze

    env = ant_maze.AntMazeEnv(max_episode_steps or ant_maze.MAX_EPISODE_STEPS)
    actor = ACTIVATIONS[hidden_activation](
        np.asarray(params, np.float32).reshape(1, -1),
        ant_maze.OBS_DIM,
        ant_maze.ACTION_DIM,
        tuple(hidden),
    )
    try:
        renderer = mujoco.Renderer(env.model, size, size)
    except Exception as err:  # the GL backend's own errors vary with the backend
        raise RenderError(
            f"no offscreen OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {err}"
        ) from None
    camera = _top_camera()
    steps = env.max_episode_steps
    shots = set(np.linspace(0, steps, max(frames, 2)).round().astype(int).tolist())
    obs, info = env.reset(seed=seed)
    path = [info["outcome"]]
    pictures, taken = [], []
    try:
        for t in range(steps + 1):
            if t in shots:
                renderer.update_scene(env.data, camera)
                pictures.append(renderer.render().copy())
                taken.append(t)
            if t == steps:
                break
            obs, _, _, _, info = env.step(actor.act(obs[None])[0])
            path.append(info["outcome"])
    finally:
        renderer.close()
    return pictures, taken, np.asarray(path)


def episode_gif(
    params: np.ndarray,
    hidden: tuple[int, ...],
    path: str | Path,
    seed: int = 0,
    frames: int = 60,
    size: int = 320,
    max_episode_steps: int | None = None,
    title: str = "",
    hidden_activation: str = "relu",
) -> Path:
    """Writes ``path``, an animated GIF of one episode (see :func:`episode_frames`), each
    picture with the score so far in a corner."""
    from PIL import Image, ImageDraw

    from qdray.envs import ant_maze

    pictures, taken, trail = episode_frames(
        params, hidden, seed, frames, size, max_episode_steps, hidden_activation
    )
    steps = len(trail) - 1
    images = []
    for picture, t in zip(pictures, taken, strict=True):
        image = Image.fromarray(picture)
        score = -float(np.linalg.norm(trail[t] - ant_maze.GOAL))
        ImageDraw.Draw(image).text(
            (4, 4), f"{title} step {t}/{steps} score {score:.1f}".strip(), fill=(255, 255, 255)
        )
        # A palette without dithering: the checkered floor would otherwise dither into noise
        # that makes the file ten times larger.
        images.append(image.quantize(colors=64, dither=Image.Dither.NONE))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=80, loop=0)
    return path


def render_in_subprocess(
    params: np.ndarray,
    hidden: tuple[int, ...],
    path: str | Path,
    seed: int = 0,
    frames: int = 60,
    size: int = 320,
    max_episode_steps: int | None = None,
    title: str = "",
    timeout_s: float = 600,
    hidden_activation: str = "relu",
) -> Path:
    """:func:`episode_gif` in a fresh Python whose MuJoCo uses an offscreen context
    (``MUJOCO_GL``, default ``egl``).

    Raises:
        RenderError: the rendering failed; the message is its last line of output.
    """
    path = Path(path).resolve()
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    with tempfile.TemporaryDirectory() as tmp:
        npy = Path(tmp) / "params.npy"
        np.save(npy, np.asarray(params, np.float32).reshape(-1))
        command = [sys.executable, "-m", "qdray.render", str(npy), str(path), "--hidden"]
        command += [str(h) for h in hidden]
        command += ["--seed", str(seed), "--frames", str(frames), "--size", str(size)]
        command += ["--title", title, "--activation", hidden_activation]
        if max_episode_steps:
            command += ["--steps", str(max_episode_steps)]
        try:
            done = subprocess.run(
                command, env=env, capture_output=True, text=True, timeout=timeout_s
            )
        except subprocess.TimeoutExpired:
            raise RenderError(f"rendering took more than {timeout_s:g} s") from None
    if done.returncode != 0 or not path.is_file():
        lines = (done.stderr or done.stdout).strip().splitlines()
        last = lines[-1] if lines else f"rendering exited with {done.returncode}"
        raise RenderError(last.removeprefix(f"{RenderError.__module__}.RenderError: "))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m qdray.render", description="an animated GIF of one ANT-MAZE episode"
    )
    parser.add_argument("params", help="a .npy file of one actor's flat parameters")
    parser.add_argument("out", help="the GIF to write")
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--steps", type=int, default=None, help="episode length")
    parser.add_argument("--title", default="")
    parser.add_argument(
        "--activation", choices=sorted(ACTIVATIONS), default="relu", help="hidden layers'"
    )
    args = parser.parse_args(argv)
    episode_gif(
        np.load(args.params),
        tuple(args.hidden),
        args.out,
        seed=args.seed,
        frames=args.frames,
        size=args.size,
        max_episode_steps=args.steps,
        title=args.title,
        hidden_activation=args.activation,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
