"""A video of one evaluation episode, rendered headless with MuJoCo from its saved trajectory.

Rendering happens on the host after the compiled evaluation: for each frame the drone's qpos and
the gates' mocap poses are set in a `mujoco.MjData` of the render model
(`envs.drone.mj_model(render=True)`: the drone, one mocap gate per course slot and a floor) and drawn with
`mujoco.Renderer`. MuJoCo picks its OpenGL backend from `MUJOCO_GL` when it is first imported, so
`configure_headless_gl()` must run before that (the CLI does it first thing): `egl` where libEGL
loads (GPU machines, and Mesa on CPU-only ones), else `osmesa`. If this process imported MuJoCo
with a backend that cannot render headless, the frames are rendered in a child process that
starts with a working backend. MP4 needs imageio's ffmpeg plugin (`imageio-ffmpeg`); GIF always
works (Pillow).

This module imports MuJoCo and JAX only inside functions, so importing it changes nothing.
"""

from __future__ import annotations

import ctypes.util
import functools
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence

import numpy as np

HEADLESS_BACKENDS = ("egl", "osmesa")
DEFAULT_FPS = 25
DEFAULT_SIZE = (480, 360)  # width, height; the model's offscreen buffer allows up to 640 x 480
CHASE_DISTANCE_M = 3.0
CHASE_ELEVATION_DEG = -20.0
_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}


def configure_headless_gl() -> str | None:
    """Choose MuJoCo's OpenGL backend before MuJoCo is imported; returns MUJOCO_GL afterwards.

    A MUJOCO_GL already set is kept. Has no effect once `mujoco` is imported.
    """
    if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
        for backend in HEADLESS_BACKENDS:
            if ctypes.util.find_library(_LIBRARIES[backend]):
                os.environ["MUJOCO_GL"] = backend
                if backend == "osmesa":
                    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
                break
    return os.environ.get("MUJOCO_GL")


_PROBE = "import mujoco; c = mujoco.GLContext(16, 16); c.make_current(); c.free(); print('ok')"


@functools.lru_cache(maxsize=1)
def available_gl_backend() -> str | None:
    """The first headless backend that can create a context here (tested in a child), or None."""
    for backend in HEADLESS_BACKENDS:
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        try:
            out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                                 text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if out.returncode == 0 and out.stdout.strip().endswith("ok"):
            return backend
    return None


def chase_azimuths(positions: np.ndarray, smoothing: float = 0.85) -> np.ndarray:
    """Camera azimuth (deg) per step: behind the drone's direction of travel, low-pass filtered."""
    vel = np.diff(positions[:, :2], axis=0, prepend=positions[:1, :2])
    heading = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    moving = np.linalg.norm(vel, axis=-1) > 1e-4
    if moving.any():  # hold the first real heading until the drone moves
        heading = np.where(moving, heading, heading[np.argmax(moving)])
    out = np.empty_like(heading)
    acc = heading[0]
    for i, h in enumerate(heading):
        acc = smoothing * acc + (1.0 - smoothing) * h
        out[i] = acc
    return np.degrees(out)


def render_frames(positions: np.ndarray, quats: np.ndarray, gate_pos: np.ndarray, gate_yaw: np.ndarray,
                  *, stride: int = 2, size: tuple[int, int] = DEFAULT_SIZE, camera: str = "chase") -> np.ndarray:
    """Frames (F, H, W, 3) uint8 of one episode in this process (needs a working GL backend).

    positions (T, 3) and quats (T, 4) w-x-y-z per control step; gate_pos (G, 3), gate_yaw (G,) for the course's G slots.
    camera: "chase" follows behind the drone, "top" is the model's overhead camera.
    """
    import mujoco

    from icarus_jax.envs.drone import mj_model, yaw_to_quat

    model = mj_model(render=True, render_gates=len(gate_pos))  # the physics model has no geoms or gates
    data = mujoco.MjData(model)
    data.mocap_pos[:] = gate_pos
    data.mocap_quat[:] = yaw_to_quat(np.asarray(gate_yaw, np.float64), xp=np)
    width, height = size
    renderer = mujoco.Renderer(model, height=height, width=width)
    # Shadows and reflections cost 5x per frame on a software renderer and show little here.
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    try:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance = CHASE_DISTANCE_M
        cam.elevation = CHASE_ELEVATION_DEG
        azimuth = chase_azimuths(positions)
        frames = []
        for t in range(0, len(positions), stride):
            data.qpos[:3] = positions[t]
            data.qpos[3:7] = quats[t]
            mujoco.mj_forward(model, data)
            if camera == "top":
                renderer.update_scene(data, camera="top")
            else:
                cam.lookat[:] = positions[t]
                cam.azimuth = azimuth[t]
                renderer.update_scene(data, camera=cam)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames)


def write_frames(frames: np.ndarray, path: str, fps: float) -> str:
    """Write frames as MP4 (needs imageio-ffmpeg) or GIF, chosen by the file extension."""
    import imageio.v3 as iio

    ext = os.path.splitext(path)[1].lower()
    if ext not in (".mp4", ".gif"):
        raise ValueError(f"video path {path!r}: must end in .mp4 or .gif")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if ext == ".gif":
        iio.imwrite(path, frames, extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        try:
            iio.imwrite(path, frames, extension=".mp4", fps=fps, codec="libx264", macro_block_size=8)
        except (ImportError, ValueError, RuntimeError) as err:
            # imageio raises these when no plugin can write MP4
            raise ValueError(f"cannot write MP4 here ({type(err).__name__}); install imageio-ffmpeg "
                             "or use a .gif path") from err
    return path


def _can_render_here() -> bool:
    """Whether this process's MuJoCo backend can render: a headless one, or GLFW with a display.

    (GLFW without a display only warns when it fails, so it is not tried.)
    """
    import mujoco

    context = getattr(mujoco, "GLContext", None)  # absent where MuJoCo was imported with MUJOCO_GL=disable
    if context is None:
        return False
    backend = getattr(context, "__module__", "") or ""
    if backend.startswith("mujoco.glfw") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    try:
        ctx = context(16, 16)
        ctx.make_current()
        ctx.free()
        return True
    except Exception:  # noqa: BLE001 - any backend failure means "not here"
        return False


def write_episode_video(positions: np.ndarray, quats: np.ndarray, gate_pos: np.ndarray,
                        gate_yaw: np.ndarray, path: str, *, dt_s: float = 0.02, fps: float = DEFAULT_FPS,
                        size: tuple[int, int] = DEFAULT_SIZE, camera: str = "chase") -> str:
    """Render one episode and write it to `path` (.mp4 or .gif); returns the path.

    Renders in this process when its MuJoCo backend works, else in a child with a headless one.
    Raises RuntimeError when no headless backend works on this machine.
    """
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".mp4", ".gif"):
        raise ValueError(f"video path {path!r}: must end in .mp4 or .gif")
    stride = max(1, int(round(1.0 / (fps * dt_s))))
    fps = 1.0 / (stride * dt_s)  # real time
    if _can_render_here():
        frames = render_frames(positions, quats, gate_pos, gate_yaw, stride=stride, size=size, camera=camera)
        return write_frames(frames, path, fps)
    backend = available_gl_backend()
    if backend is None:
        raise RuntimeError("no headless OpenGL backend works here (tried MUJOCO_GL=egl and osmesa; "
                           "install libegl1 or libosmesa6)")
    with tempfile.TemporaryDirectory() as tmp:
        episode = os.path.join(tmp, "episode.npz")
        np.savez(episode, positions=positions, quats=quats, gate_pos=gate_pos, gate_yaw=gate_yaw)
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        cmd = [sys.executable, "-m", "icarus_jax.eval.video", episode, os.path.abspath(path),
               "--stride", str(stride), "--fps", repr(fps), "--size", f"{size[0]}x{size[1]}",
               "--camera", camera]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if out.returncode != 0:
            tail = (out.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise RuntimeError(f"video rendering failed in a child process: {tail}")
    return path


def episode_arrays(trajectories: np.ndarray, episodes: dict, index: int) -> dict[str, np.ndarray]:
    """One episode's positions, quats (cut at its end) and gate poses from an `EvalResult`."""
    end = int(episodes["steps"][index]) + 1
    return {"positions": trajectories[index, :end, :3], "quats": trajectories[index, :end, 3:7],
            "gate_pos": episodes["gate_pos"][index], "gate_yaw": episodes["gate_yaw"][index]}


def pick_episode(episodes: dict) -> int:
    """The episode a video shows by default: the first completed one, else the first."""
    done = np.flatnonzero(episodes["completed"])
    return int(done[0]) if done.size else 0


def _main(argv: Sequence[str] | None = None) -> int:
    """Child-process entry: render an episode .npz (positions, quats, gate_pos, gate_yaw) to a video."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m icarus_jax.eval.video")
    parser.add_argument("episode")
    parser.add_argument("out")
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--fps", type=float, default=DEFAULT_FPS)
    parser.add_argument("--size", default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}")
    parser.add_argument("--camera", default="chase", choices=("chase", "top"))
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    ep = np.load(args.episode)
    frames = render_frames(ep["positions"], ep["quats"], ep["gate_pos"], ep["gate_yaw"],
                           stride=args.stride, size=(width, height), camera=args.camera)
    write_frames(frames, args.out, args.fps)
    return 0


if __name__ == "__main__":
    configure_headless_gl()
    sys.exit(_main())
