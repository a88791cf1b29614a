"""Choose MuJoCo's headless OpenGL backend before anything imports mujoco.

MuJoCo reads MUJOCO_GL once, when ``mujoco`` is first imported, and picks GLFW (which needs a display) when it
is unset. ``causal_act/__init__.py`` calls ``select_gl_backend`` first thing, and every module of the package is
imported after its package, so no import order inside causal_act can reach mujoco before the backend is set.
This module imports nothing heavy (no mujoco, no OpenGL): ``import causal_act`` stays cheap.

A user's own MUJOCO_GL always wins; a user's PYOPENGL_PLATFORM (egl or osmesa) picks the matching backend.
``GL_CHOICE`` records what was found and chosen, for the error message of ``sim.rendering.make_renderer``.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
import warnings

# backend -> the library ctypes looks for
GL_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}

# What the last select_gl_backend saw and did; read by describe_gl_choice.
GL_CHOICE: dict = {}


def select_gl_backend() -> str:
    """Set MUJOCO_GL (and PYOPENGL_PLATFORM) to a backend whose library exists and return its name."""
    GL_CHOICE.clear()
    GL_CHOICE["mujoco_imported_before"] = "mujoco" in sys.modules
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        GL_CHOICE.update(backend=chosen, source="MUJOCO_GL set by the user")
        return chosen
    if GL_CHOICE["mujoco_imported_before"]:
        warnings.warn(
            "mujoco was imported before causal_act and MUJOCO_GL is unset, so MuJoCo may have picked a windowed "
            "GL backend; for headless rendering set MUJOCO_GL=egl (or osmesa) or import causal_act first",
            stacklevel=2,
        )
    if sys.platform == "darwin":  # macOS has no EGL; MuJoCo's default (glfw/cgl) works there
        GL_CHOICE.update(backend="default", source="macOS: MuJoCo's own default")
        return "default"
    found = {backend: ctypes.util.find_library(lib) for backend, lib in GL_LIBRARIES.items()}
    GL_CHOICE["found"] = found
    order = list(GL_LIBRARIES)
    platform = (os.environ.get("PYOPENGL_PLATFORM") or "").lower()
    if platform in GL_LIBRARIES:  # PyOpenGL is told to use one: MuJoCo must use the same
        order = [platform]
    for backend in order:
        if found[backend]:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            GL_CHOICE.update(backend=backend, source=f"chosen by causal_act ({found[backend]} found)")
            return backend
    # Leave MUJOCO_GL unset: physics still works; the first render raises RenderingUnavailable.
    GL_CHOICE.update(backend="none", source="no EGL or OSMesa library found")
    return "none"


def describe_gl_choice() -> str:
    """One sentence: which backend was tried, why, and which libraries were found."""
    backend = os.environ.get("MUJOCO_GL") or GL_CHOICE.get("backend", "none")
    text = f"MUJOCO_GL={backend} ({GL_CHOICE.get('source', 'set outside causal_act')}"
    if "found" in GL_CHOICE:
        libs = ", ".join(f"{GL_LIBRARIES[b]}: {path or 'not found'}" for b, path in GL_CHOICE["found"].items())
        text += f"; libraries {libs}"
    text += f"; PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM') or 'unset'})"
    if GL_CHOICE.get("mujoco_imported_before"):
        text += "; mujoco was imported before causal_act chose the backend"
    return text
