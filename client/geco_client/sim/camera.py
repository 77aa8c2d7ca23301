"""The policy's camera: offscreen frames of a Meta-World scene, as the camera models saw them.

Frames are rendered without shadows or reflections (``mjRND_SHADOW``, ``mjRND_REFLECTION``
off; MuJoCo's 4× multisampling kept, so a goal marker a pixel wide still shows): on the
shared CPU machines that is ~20 ms a 64 × 64 frame against ~80–150 ms with them, and it is
how demonstrations (``geco collect --cameras``), evaluations and ``geco-robot`` see the scene
alike. An image feature is named ``observation/images/<camera>`` (Meta-World's cameras:
``corner``, ``corner3``, ``topview``…).

MuJoCo picks its GL backend when first imported: call :func:`offscreen` before that (it sets
``MUJOCO_GL=egl`` unless the environment says otherwise).
"""

from __future__ import annotations

import atexit
import os
import weakref
from typing import Any

import numpy as np

IMAGE_PREFIX = "observation/images/"
_RENDERERS: weakref.WeakKeyDictionary[Any, Any] = weakref.WeakKeyDictionary()


def offscreen() -> None:
    """Offscreen rendering (egl unless ``MUJOCO_GL`` says otherwise), before mujoco loads."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def image_key(camera: str) -> str:
    return f"{IMAGE_PREFIX}{camera}"


def camera_of(key: str) -> str:
    """The Meta-World camera an image feature ``observation/images/<camera>`` shows."""
    if not key.startswith(IMAGE_PREFIX) or len(key) == len(IMAGE_PREFIX):
        raise ValueError(f"image feature {key!r} does not name a camera ({IMAGE_PREFIX}<camera>)")
    return key[len(IMAGE_PREFIX) :]


def render(env: Any, camera: str, size: int) -> np.ndarray:
    """``[size, size, 3]`` uint8 of ``env``'s (a ``TaskEnv``) current state from ``camera``."""
    import mujoco

    renderer = _RENDERERS.get(env)
    if renderer is None or (renderer.height, renderer.width) != (size, size):
        if renderer is not None:
            renderer.close()
        renderer = mujoco.Renderer(env.env.model, size, size)
        _RENDERERS[env] = renderer
    renderer.update_scene(env.env.data, camera=camera)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    return np.array(renderer.render(), dtype=np.uint8)


def release(env: Any) -> None:
    """Close ``env``'s camera renderer, if it has one (before its GL context goes away)."""
    renderer = _RENDERERS.pop(env, None)
    if renderer is not None:
        renderer.close()


@atexit.register
def _release_all() -> None:
    """Renderers still open at exit close while EGL is still loaded (after it, their
    finalisers fail noisily)."""
    for env in list(_RENDERERS):
        release(env)
