"""MuJoCo simulation: arm, scene families, scripted experts, headless rendering, generation.

Importing this package selects headless EGL rendering (`MUJOCO_GL=egl`) when no display is
present; it must happen before `mujoco` itself is imported for the first time.
"""

import os as _os

if not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
