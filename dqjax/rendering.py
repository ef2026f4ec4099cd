"""Pictures of trials: the arm moving along a recorded joint trajectory, with its reference paths.

    out = dqjax.rollout(chain, "proportional", gains, q0, goal, steps=2000, record_every=10)
    frames = dqjax.render(chain, out.q[0], goal=goal[0], t=out.t)           # (F, H, W, 3) uint8
    dqjax.render(chain, out.q[0], "trial.gif", goal=goal[0], t=out.t)     # or .mp4

The arm is drawn by MuJoCo's own renderer from the chain's MJCF model (``chain.mj_model``: the
shipped Panda's capsules, floor and ``front`` camera), offscreen. The scene adds the two
references of a pose-to-pose trial from the start pose to the goal — the screw path (ScLERP
positions, orange) and the straight line (blue) — and the flange's path so far (green), with
markers at the start and the goal (math.md §7 defines both references).

OpenGL: MuJoCo needs an offscreen context. ``MUJOCO_GL`` (``egl``, ``osmesa``, ``glfw``) picks
one; unset, EGL is tried (a GPU's driver or Mesa's software renderer on a CPU-only machine), then
OSMesa. Where none can be created, :class:`RenderingUnavailable` says so in one line and names
what to install. GIF files need only Pillow (a dependency of matplotlib); MP4 needs
``imageio`` with its ffmpeg plugin (``pip install "imageio[ffmpeg]"``).
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import numpy as np

from dqjax.errors import InputError

__all__ = ["render", "frames", "trial_paths", "RenderingUnavailable", "PATH_COLORS"]

PATH_COLORS = {
    "screw": (1.0, 0.55, 0.0, 1.0),
    "line": (0.15, 0.35, 1.0, 1.0),
    "flange": (0.1, 0.75, 0.2, 1.0),
}
"""RGBA of the drawn paths: the screw reference, the straight line, the flange's own path."""
_MARKERS = {"start": (0.2, 0.2, 0.2, 1.0), "goal": (0.85, 0.1, 0.1, 1.0)}
_MAX_SEGMENTS = 120  # per drawn path (the scene has a fixed number of geoms)


class RenderingUnavailable(RuntimeError):
    """No OpenGL context for MuJoCo's offscreen renderer could be created on this machine."""


def _gl_context(width: int, height: int):
    """An offscreen OpenGL context (made current) and the name of its backend."""
    wanted = os.environ.get("MUJOCO_GL", "").strip().lower()
    names = [wanted] if wanted in ("egl", "osmesa", "glfw") else ["egl", "osmesa"]
    errors = []
    for name in names:
        try:
            if name == "egl":
                from mujoco.egl import GLContext  # noqa: PLC0415
            elif name == "osmesa":
                from mujoco.osmesa import GLContext  # noqa: PLC0415
            else:
                from mujoco.glfw import GLContext  # noqa: PLC0415
            ctx = GLContext(width, height)
            ctx.make_current()
            return ctx, name
        except Exception as exc:  # noqa: BLE001  (any failure: try the next backend)
            errors.append(f"{name}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
    raise RenderingUnavailable(
        "rendering needs an OpenGL context for MuJoCo and none could be created ("
        + "; ".join(errors)
        + "); install EGL (Debian/Ubuntu: apt install libegl1 libgl1-mesa-dri) or OSMesa "
        "(apt install libosmesa6) and, if needed, set MUJOCO_GL=egl or MUJOCO_GL=osmesa"
    )


def _as_trajectory(chain, q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = chain.n_joints
    if q.ndim == 1 and q.shape[0] == n:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != n or q.shape[0] < 1:
        raise InputError(f"q must be a joint trajectory of shape (T, {n}), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InputError("q holds NaN or infinite joint angles (a diverged trial?)")
    return q


def trial_paths(chain, q, goal=None, samples: int = 101) -> dict[str, np.ndarray]:
    """The drawn paths of a trial, positions ``(P, 3)`` in the base frame (m): ``"flange"`` (the
    flange at every sample of ``q``) and, given the ``goal`` (``(8,)`` or a sequence ``(K, 8)``),
    ``"screw"`` (ScLERP positions from the start pose through each goal in turn) and ``"line"``
    (the straight segments between the same positions)."""
    import jax.numpy as jnp  # noqa: PLC0415

    from dqjax import dq  # noqa: PLC0415
    from dqjax.kinematics import forward_kinematics  # noqa: PLC0415

    q = _as_trajectory(chain, q)
    poses = np.asarray(forward_kinematics(chain, jnp.asarray(q)), np.float64)
    out = {"flange": np.asarray(dq.translation(jnp.asarray(poses)), np.float64)}
    if goal is None:
        return out
    goals = np.asarray(goal, np.float64)
    goals = goals[None] if goals.ndim == 1 else goals
    if goals.ndim != 2 or goals.shape[1] != 8:
        raise InputError(f"goal must have shape (8,) or (K, 8), got shape {np.shape(goal)}")
    s = np.linspace(0.0, 1.0, samples)
    screw, line, start = [], [], poses[0]
    for g in goals:
        a = jnp.broadcast_to(jnp.asarray(start), (samples, 8))
        b = jnp.broadcast_to(jnp.asarray(g), (samples, 8))
        screw.append(np.asarray(dq.translation(dq.sclerp(a, b, jnp.asarray(s))), np.float64))
        p0, p1 = np.asarray(dq.translation(jnp.asarray(start))), np.asarray(dq.translation(b[0]))
        line.append(p0 + s[:, None] * (p1 - p0))
        start = g
    out["screw"] = np.concatenate(screw)
    out["line"] = np.concatenate(line)
    return out


def _polyline(points: np.ndarray, upto: int | None = None) -> np.ndarray:
    points = points[: len(points) if upto is None else max(upto, 1)]
    if len(points) > _MAX_SEGMENTS + 1:
        keep = np.unique(np.linspace(0, len(points) - 1, _MAX_SEGMENTS + 1).round().astype(int))
        points = points[keep]
    return points


def _add_geom(scene, kind: str, rgba, size=None, a=None, b=None, width: float = 0.0) -> None:
    import mujoco  # noqa: PLC0415

    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    if kind == "segment":
        # a line (width in pixels): capsules cost the software renderer ~10× more per segment
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3),
                            np.eye(3).ravel(), np.asarray(rgba, np.float32))  # fmt: skip
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_LINE, width, a, b)
    else:  # a sphere at a
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.full(3, size), a,
                            np.eye(3).ravel(), np.asarray(rgba, np.float32))  # fmt: skip
    scene.ngeom += 1


def _frame_indices(n_samples: int, t, fps: float, speed: float, max_frames: int) -> np.ndarray:
    if t is None:
        idx = np.arange(n_samples)
    else:
        t = np.asarray(t, np.float64)
        if t.shape != (n_samples,):
            raise InputError(f"t must have shape ({n_samples},) like q's first axis, got {t.shape}")
        times = np.arange(t[0], t[-1] + 1e-12, speed / fps)
        idx = np.clip(np.searchsorted(t, times), 0, n_samples - 1)
        idx = np.unique(np.append(idx, n_samples - 1))
    if len(idx) > max_frames:
        idx = idx[np.unique(np.linspace(0, len(idx) - 1, max_frames).round().astype(int))]
    return idx


def frames(
    chain,
    q,
    *,
    goal=None,
    t=None,
    fps: float = 25.0,
    speed: float = 1.0,
    width: int = 480,
    height: int = 360,
    camera: str | int | None = None,
    paths: bool = True,
    max_frames: int = 500,
) -> np.ndarray:
    """The frames ``(F, height, width, 3)`` (uint8) of the arm following the joint trajectory
    ``q`` ``(T, n)`` (e.g. ``Rollout.q[i]``).

    Args:
        chain: the :class:`dqjax.kinematics.Chain` whose MJCF model is drawn.
        q: joint angles ``(T, n)`` (rad), or one configuration ``(n,)``.
        goal: the trial's goal pose ``(8,)`` (or goal sequence ``(K, 8)``): draws the screw path
            and the straight line to it, and a marker at it.
        t: the times of ``q``'s samples ``(T,)`` (``Rollout.t``): frames are taken every
            ``speed / fps`` seconds of the trial (``speed = 2``: twice as fast); without ``t``,
            one frame per sample.
        width, height: image size in pixels.
        camera: a camera of the model (name or id, e.g. the Panda's ``"front"``); ``None``
            (default) or a missing name: a free camera framing the arm and the paths.
        paths: draw the references and the flange's path.
        max_frames: at most this many frames (evenly spaced, the last sample always included).

    Raises:
        RenderingUnavailable: no OpenGL context could be created (the message says what to
            install).
        ValueError: bad shapes or non-finite joint angles.
    """
    import mujoco  # noqa: PLC0415

    q = _as_trajectory(chain, q)
    if not (int(width) > 0 and int(height) > 0):
        raise InputError(f"width and height must be positive pixel counts, got {width}×{height}")
    if not (fps > 0 and speed > 0):
        raise InputError(f"fps and speed must be > 0, got fps={fps}, speed={speed}")
    drawn = trial_paths(chain, q, goal) if paths else {}
    idx = _frame_indices(len(q), t, fps, speed, max_frames)
    model = copy.deepcopy(chain.mj_model)  # the buffer size is a setting of the model
    model.vis.global_.offwidth = max(int(width), model.vis.global_.offwidth)
    model.vis.global_.offheight = max(int(height), model.vis.global_.offheight)
    data = mujoco.MjData(model)
    ctx, _ = _gl_context(int(width), int(height))
    try:
        con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 4 * _MAX_SEGMENTS + 16)
        cam, opt = mujoco.MjvCamera(), mujoco.MjvOption()
        cam_id = camera if isinstance(camera, int) else -1
        if isinstance(camera, str):
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if 0 <= cam_id < model.ncam:
            cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, cam_id
        else:  # a free camera framing the arm and the paths
            mujoco.mjv_defaultFreeCamera(model, cam)
            if drawn:  # the paths' box and the arm's base
                pts = np.concatenate([*drawn.values(), np.array([[0.0, 0.0, 0.3]])])
                cam.lookat[:] = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
                cam.distance = 2.4 * max(0.5, float(np.ptp(pts, axis=0).max()))
            cam.azimuth, cam.elevation = 135.0, -25.0
        viewport = mujoco.MjrRect(0, 0, int(width), int(height))
        rgb = np.empty((int(height), int(width), 3), np.uint8)
        out = np.empty((len(idx), int(height), int(width), 3), np.uint8)
        adr = np.asarray(chain.qpos_adr)
        for f, i in enumerate(idx):
            data.qpos[adr] = q[i]
            mujoco.mj_forward(model, data)
            mujoco.mjv_updateScene(model, data, opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
            for name in ("screw", "line", "flange"):
                if name in drawn:
                    pts = _polyline(drawn[name], i + 1 if name == "flange" else None)
                    px = 4.0 if name == "flange" else 3.0
                    for a, b in zip(pts[:-1], pts[1:], strict=True):
                        if np.linalg.norm(b - a) > 1e-9:
                            _add_geom(scene, "segment", PATH_COLORS[name], a=a, b=b, width=px)
            if "screw" in drawn:
                _add_geom(scene, "sphere", _MARKERS["start"], size=0.015, a=drawn["line"][0])
                _add_geom(scene, "sphere", _MARKERS["goal"], size=0.015, a=drawn["line"][-1])
            mujoco.mjr_render(viewport, scene, con)
            mujoco.mjr_readPixels(rgb, None, viewport, con)
            out[f] = rgb[::-1]  # OpenGL's rows start at the bottom
        con.free()
    finally:
        ctx.free()
    return out


def render(chain, q, out: str | Path | None = None, *, fps: float = 25.0, **kwargs: Any):
    """The arm following ``q`` as a GIF or MP4 file at ``out`` (by its suffix), or the frames
    ``(F, H, W, 3)`` when ``out`` is ``None``; ``kwargs`` as :func:`frames` (``goal``, ``t``,
    ``speed``, ``width``, ``height``, ``camera``, ``paths``, ``max_frames``). Returns the path
    written (or the frames)."""
    if out is not None:
        out = Path(out)
        if out.suffix.lower() not in (".gif", ".mp4"):
            raise InputError(f"out must name a .gif or .mp4 file, got {str(out)!r}")
    images = frames(chain, q, fps=fps, **kwargs)
    if out is None:
        return images
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        from PIL import Image  # noqa: PLC0415

        first, *rest = (Image.fromarray(im) for im in images)
        first.save(out, save_all=True, append_images=rest, duration=round(1000 / fps), loop=0)
        return out
    try:
        import imageio.v3 as iio  # noqa: PLC0415

        iio.imwrite(out, images, fps=fps)
    except (ImportError, OSError, ValueError, RuntimeError) as exc:
        raise RenderingUnavailable(
            f"writing MP4 needs imageio with an ffmpeg plugin ({str(exc).splitlines()[0]}); "
            "pip install 'imageio[ffmpeg]', or write a .gif"
        ) from None
    return out
