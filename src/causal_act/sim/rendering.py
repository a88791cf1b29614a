"""Headless OpenGL for MuJoCo: EGL (Mesa on CPU, NVIDIA on GPU), OSMesa as the fallback.

MuJoCo reads MUJOCO_GL once, when ``mujoco`` is first imported, so the backend is chosen by
``causal_act._gl.select_gl_backend``, which ``causal_act/__init__.py`` runs before any module of the package can
import mujoco. A user's own MUJOCO_GL always wins.
"""

from __future__ import annotations

import importlib.util
import os
import sys

from causal_act._gl import GL_CHOICE, GL_LIBRARIES, describe_gl_choice, select_gl_backend

__all__ = ["RenderingUnavailable", "make_renderer", "select_gl_backend"]

GL_PACKAGES_HINT = (
    "Headless rendering needs EGL or OSMesa. On Debian/Ubuntu install them with: "
    "apt-get install -y libegl1 libgl1-mesa-dri libosmesa6"
)


class RenderingUnavailable(RuntimeError):
    pass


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


def _mujoco_context_backend(mujoco) -> str | None:
    """The backend MuJoCo actually bound at its import ('egl', 'osmesa', 'glfw', ...), or None if unknown."""
    context = getattr(mujoco, "GLContext", None)
    module = getattr(context, "__module__", "") or ""
    return module.split(".")[1] if module.startswith("mujoco.") else None


def _gl_hint(wanted: str, bound: str | None) -> str:
    """What to do next, blaming only what is really missing."""
    if bound is not None and wanted in GL_LIBRARIES and bound != wanted:
        return (f"mujoco was imported before MUJOCO_GL={wanted} was set, so it bound its '{bound}' backend "
                f"(which needs a display): set MUJOCO_GL={wanted} in the environment before starting Python")
    found = GL_CHOICE.get("found") or {}
    if found and not any(found.values()):
        return GL_PACKAGES_HINT
    others = [b for b, path in found.items() if path and b != wanted]
    library = found.get(wanted)
    hint = (f"the {GL_LIBRARIES[wanted]} library is present ({library}) but could not make a context; "
            if library else "")
    if wanted == "egl":
        hint += "with Mesa on a CPU the EGL driver also needs its DRI drivers (Debian/Ubuntu: libgl1-mesa-dri)"
    else:
        hint += "check the GL driver"
    if others:
        hint += f", or set MUJOCO_GL={others[0]} ({found[others[0]]} is present)"
    return hint


def make_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer``, or one clear error saying what was tried and what to do."""
    import mujoco  # after select_gl_backend (causal_act/__init__): MUJOCO_GL must be set first

    _preload_triton()

    if os.environ.get("MUJOCO_GL") is None and sys.platform != "darwin":
        raise RenderingUnavailable(f"No EGL or OSMesa library found ({describe_gl_choice()}). {GL_PACKAGES_HINT}")
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # MuJoCo raises several types depending on the backend
        bound = _mujoco_context_backend(mujoco)
        raise RenderingUnavailable(
            f"Could not create a MuJoCo renderer: tried {describe_gl_choice()}; MuJoCo bound its "
            f"'{bound or 'unknown'}' backend: {exc}. {_gl_hint(os.environ.get('MUJOCO_GL', ''), bound)}"
        ) from exc
