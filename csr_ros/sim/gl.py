"""Choose MuJoCo's OpenGL backend before `mujoco` is imported, and import it from here.

MuJoCo reads MUJOCO_GL once, at import time, so the choice must happen first. Every simulator module does
`from csr_ros.sim.gl import mujoco` instead of importing mujoco itself.

Rules: a MUJOCO_GL the user set is respected as is. Otherwise "egl" is tried, then "osmesa"; each is probed in
a child process (a failed GL context in this process could not be undone, and this process must still be free
to pick the other one). The winner is written to os.environ so child processes inherit it without probing.
If no backend creates a context, importing this module raises a RuntimeError that names MUJOCO_GL.
"""

from __future__ import annotations

import os
import subprocess
import sys

BACKENDS: tuple[str, ...] = ("egl", "osmesa")

# A 16x16 offscreen render: creating the context is what fails when a backend is unusable.
_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 16, 16)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "r.render()\n"
)


def probe_backend(backend: str, timeout_s: float = 60.0) -> bool:
    """True when a child process can create a MuJoCo offscreen context with MUJOCO_GL=backend."""
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)  # mujoco derives it from MUJOCO_GL; a stale value would override that
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=timeout_s, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def choose_backend() -> str:
    """The MUJOCO_GL value to use: the user's if set, else the first of BACKENDS that works.

    Raises RuntimeError when neither backend can create a context.
    """
    user = os.environ.get("MUJOCO_GL", "").strip()
    if user:
        return user
    for backend in BACKENDS:
        if probe_backend(backend):
            return backend
    raise RuntimeError(
        "No usable MuJoCo OpenGL backend: MUJOCO_GL=egl and MUJOCO_GL=osmesa both failed to create an "
        "offscreen context. Install Mesa EGL (libegl1) or OSMesa (libosmesa6), or set the environment "
        "variable MUJOCO_GL to a backend that works on this machine."
    )


def _select() -> str:
    if "mujoco" in sys.modules:
        # Too late to choose: whatever mujoco was imported with is what it uses.
        return os.environ.get("MUJOCO_GL", "")
    backend = choose_backend()
    os.environ["MUJOCO_GL"] = backend
    return backend


BACKEND: str = _select()

import mujoco  # noqa: E402  (must come after MUJOCO_GL is set)


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A mujoco.Renderer, with a failure to create its GL context reported in terms of MUJOCO_GL."""
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as err:  # the GL layers raise assorted types (RuntimeError, OSError, GLError, ...)
        raise RuntimeError(
            "MuJoCo could not create an offscreen renderer with "
            f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}"
            f" ({type(err).__name__}: {err}). Set the environment variable MUJOCO_GL to 'egl' or 'osmesa'"
            " (or unset it to let csr_ros.sim probe them)."
        ) from err


__all__ = ["BACKEND", "BACKENDS", "choose_backend", "make_renderer", "mujoco", "probe_backend"]
