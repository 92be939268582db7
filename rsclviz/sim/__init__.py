"""MuJoCo simulation: arm, scene families, scripted experts, headless rendering, generation.

Modules (one concept each):
    arm         the 7-DoF arm + parallel gripper (MJCF from primitives, actuators, home posture)
    tasks/      open_door, pick_place, reach: layouts, objects, environment state, success checks
    scenes      the 4 scene families and their variants (visual-only MJCF)
    model       composes physics / render models; the three cameras
    ik          damped-least-squares IK of the tool centre point
    experts     scripted experts (randomized pose-segment plans tracked in closed loop)
    env         TaskEnv: reset / step(7-d action) / render / success (for experts and policies)
    render      one GL context per process, an MjrContext per model
    scene_view  draws stored joint + environment states in any scene
    rollout     one episode: simulate the expert, render the stored trajectory; replay
    plan        presets, argument validation, the per-episode plan
    staging     the resumable OUT.partial/ folder
    generate    the worker pool and dataset assembly

Public API (imported lazily, so `import rsclviz.sim` does not load MuJoCo):
    TaskEnv, simulate, generate_episode, replay_episode, EpisodeSpec, generate, make_args,
    TASK_NAMES, FAMILIES, CAMERAS

Importing this package selects headless EGL rendering (`MUJOCO_GL=egl`) when no display is
present; it must happen before `mujoco` itself is imported for the first time (the renderer
also falls back to EGL by itself when there is no display).
"""

import os as _os

if not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

_EXPORTS = {
    "TaskEnv": "rsclviz.sim.env",
    "simulate": "rsclviz.sim.rollout",
    "generate_episode": "rsclviz.sim.rollout",
    "replay_episode": "rsclviz.sim.rollout",
    "EpisodeSpec": "rsclviz.sim.rollout",
    "generate": "rsclviz.sim.generate",
    "make_args": "rsclviz.sim.plan",
    "TASK_NAMES": "rsclviz.sim.tasks",
    "FAMILIES": "rsclviz.sim.scenes",
    "CAMERAS": "rsclviz.sim.model",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'rsclviz.sim' has no attribute {name!r}")


__all__ = list(_EXPORTS)
