"""Headless OpenGL for MuJoCo: EGL (Mesa on CPU, NVIDIA on GPU), OSMesa as the fallback.

MuJoCo reads MUJOCO_GL once, when ``mujoco`` is first imported, so ``select_gl_backend`` runs before that
import (see ``causal_act.sim.__init__``). A user's own MUJOCO_GL always wins.
"""

from __future__ import annotations

import ctypes.util
import importlib.util
import os
import sys
import warnings

GL_PACKAGES_HINT = (
    "Headless rendering needs EGL or OSMesa. On Debian/Ubuntu install them with: "
    "apt-get install -y libegl1 libgl1-mesa-dri libosmesa6"
)


class RenderingUnavailable(RuntimeError):
    pass


def select_gl_backend() -> str:
    """Set MUJOCO_GL to a backend whose library exists and return its name."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    if "mujoco" in sys.modules:
        warnings.warn(
            "mujoco was imported before causal_act and MUJOCO_GL is unset, so MuJoCo may have picked a windowed "
            "GL backend; for headless rendering set MUJOCO_GL=egl (or osmesa) or import causal_act first",
            stacklevel=2,
        )
    if sys.platform == "darwin":  # macOS has no EGL; MuJoCo's default (glfw/cgl) works there
        return "default"
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = backend
            if backend == "egl":
                os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
            else:
                os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            return backend
    # Leave MUJOCO_GL unset: physics still works; the first render raises RenderingUnavailable.
    return "none"


def _preload_triton() -> None:
    """Import triton (if installed) before Mesa's GL driver loads its LLVM.

    Mesa's llvmpipe and triton (a dependency of CUDA builds of torch, imported by torchvision) each carry an
    LLVM; once Mesa's is loaded, importing triton segfaults the process. Loading triton first is safe, and
    cheap (~0.2 s; it does not import torch).
    """
    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        try:
            import triton  # noqa: F401 - optional; imported only to load its LLVM first
        except Exception:  # a broken triton only matters to code that needs it
            pass


def make_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer``, or one clear error saying which system package to install."""
    import mujoco  # after select_gl_backend (causal_act.sim's import): MUJOCO_GL must be set first

    _preload_triton()

    if os.environ.get("MUJOCO_GL") is None and sys.platform != "darwin":
        raise RenderingUnavailable(f"No EGL or OSMesa library found. {GL_PACKAGES_HINT}")
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # MuJoCo raises several types depending on the backend
        raise RenderingUnavailable(
            f"Could not create a MuJoCo renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {exc}. "
            f"{GL_PACKAGES_HINT} (or set MUJOCO_GL=osmesa)"
        ) from exc
