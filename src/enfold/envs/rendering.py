"""Headless OpenGL selection for MuJoCo, done before `mujoco` is imported.

MuJoCo reads ``MUJOCO_GL`` exactly once, when the ``mujoco`` package is first imported, and without it falls back to
GLFW, which needs a display. So this module must not import mujoco: it only probes the system libraries with ctypes.

Order of preference:

1. an existing ``MUJOCO_GL`` is respected as it is (the user knows their machine);
2. else a ``PYOPENGL_PLATFORM`` of ``egl`` or ``osmesa`` is followed, since mujoco refuses any other pairing;
3. else EGL, if an EGL device display can be initialised (Mesa's software device works on a CPU-only machine);
4. else OSMesa, if ``libOSMesa`` loads (slower, pure software).

Failure is reported by raising :class:`HeadlessGLError`, whose message names each backend's missing piece (library or
Debian package) and points to ``scripts/install_system_deps.sh``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["HEADLESS_BACKENDS", "INSTALL_HINT", "HeadlessGLError", "configure_headless_gl"]

HEADLESS_BACKENDS = ("egl", "osmesa")
INSTALL_HINT = (
    "install the system libraries with `scripts/install_system_deps.sh` (as root; Debian packages libegl1 "
    "libegl-mesa0 libgl1-mesa-dri libosmesa6), or set MUJOCO_GL to a backend that works on this machine"
)

# From EGL_EXT_platform_device: the platform enum for displays opened directly on a device (no window system).
_EGL_PLATFORM_DEVICE_EXT = 0x313F
_NO_EGL_DEVICE = "no EGL device display initialises (software rendering needs Debian package libgl1-mesa-dri)"


class HeadlessGLError(RuntimeError):
    """No headless OpenGL backend is usable; the message says what is missing and how to install it."""


def configure_headless_gl() -> str:
    """Set ``MUJOCO_GL`` (if unset) to a working headless backend and return the backend in use.

    Raises:
        HeadlessGLError: mujoco was already imported without ``MUJOCO_GL`` (too late to choose), or neither EGL nor
            OSMesa is usable; the message lists what each backend lacks.
    """
    existing = os.environ.get("MUJOCO_GL", "").strip().lower()
    if existing:
        return existing
    if "mujoco" in sys.modules:
        raise HeadlessGLError(
            "mujoco was imported before MUJOCO_GL was chosen, so it already fell back to GLFW (which needs a display); "
            "import enfold.envs.metaworld (or call configure_headless_gl()) before anything imports mujoco, "
            "or export MUJOCO_GL=egl"
        )
    candidates = _candidates()
    problems = []
    for backend in candidates:
        problem = _PROBES[backend]()
        if problem is None:
            os.environ["MUJOCO_GL"] = backend
            return backend
        problems.append(f"{backend}: {problem}")
    raise HeadlessGLError(f"no headless OpenGL backend for MuJoCo ({'; '.join(problems)}); {INSTALL_HINT}")


def _candidates() -> tuple[str, ...]:
    """The backends to try, in order: mujoco raises if PYOPENGL_PLATFORM names a different one, so follow it."""
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    return (platform,) if platform in HEADLESS_BACKENDS else HEADLESS_BACKENDS


def _load(name: str, fallback: str) -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library(name) or fallback)
    except OSError:
        return None


def _egl_problem() -> str | None:
    """None if an EGL device display initialises (what mujoco.egl needs), else what is missing."""
    egl = _load("EGL", "libEGL.so.1")
    if egl is None:
        return "libEGL.so.1 not found (Debian package libegl1)"
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    query_address = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
    display_address = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    if not (query_address and display_address):
        return "EGL lacks device enumeration, i.e. no vendor library (Debian package libegl-mesa0)"
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_address)
    count = ctypes.c_int(0)
    if not query_devices(0, None, ctypes.byref(count)) or count.value == 0:
        return "EGL lists no devices (Debian package libegl-mesa0 provides a software one)"
    devices = (ctypes.c_void_p * count.value)()
    query_devices(count.value, devices, ctypes.byref(count))
    return None if _any_device_initialises(egl, display_address, devices) else _NO_EGL_DEVICE


def _any_device_initialises(egl: ctypes.CDLL, display_address: int, devices: ctypes.Array) -> bool:
    get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(display_address)
    egl.eglInitialize.restype = ctypes.c_uint
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    for device in devices:
        display = get_display(_EGL_PLATFORM_DEVICE_EXT, device, None)
        # Left initialised on purpose: displays are per-device singletons that mujoco initialises again (a no-op), and
        # eglTerminate would also tear down any context already made on it in this process.
        if display and egl.eglInitialize(display, None, None):
            return True
    return False


def _osmesa_problem() -> str | None:
    """None if libOSMesa loads (PyOpenGL's osmesa platform needs nothing more), else what is missing."""
    return None if _load("OSMesa", "libOSMesa.so.8") is not None else "libOSMesa not found (Debian package libosmesa6)"


_PROBES = {"egl": _egl_problem, "osmesa": _osmesa_problem}
