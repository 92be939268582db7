"""Scene families and their variants: everything in a scene that only changes appearance.

A *family* fixes the dominant visual layout (mirroring the RS-CL paper's G1-G4):

  0 `wide_tabletop`      a wide table in an open room, small objects scattered around,
  1 `stove_front_right`  a kitchen counter with a cooktop to the robot's front right,
  2 `stove_front`        a cooktop with a range hood directly in front of the robot,
  3 `oven_front`         a tall oven directly in front of the robot, counters beside it.

A *variant* (any int) draws, deterministically from (family, variant), the colours and textures
of floor, walls, table and appliances, the lighting, the colours of the task's cabinet, and
0-5 distractor objects. Every element emitted here is visual-only (`contype=0 conaffinity=0`)
and lies outside `ARM_WORKSPACE`, the box the arm and the task objects move in, so a scene
never changes the physics and never blocks the arm or the cameras' view of the workspace.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.geometry import fmt

FAMILIES = ("wide_tabletop", "stove_front_right", "stove_front", "oven_front")
N_FAMILIES = len(FAMILIES)

# Arm, gripper and task objects stay inside this box (world x, y, z ranges; checked in tests).
ARM_WORKSPACE = np.array([[-0.30, 0.90], [-0.50, 0.50], [TABLE_Z, TABLE_Z + 1.0]])

_VIS = 'contype="0" conaffinity="0"'

_WOODS = [(0.55, 0.38, 0.22), (0.72, 0.55, 0.36), (0.40, 0.27, 0.17), (0.82, 0.70, 0.52), (0.30, 0.22, 0.16)]
_STONES = [(0.85, 0.85, 0.82), (0.25, 0.25, 0.27), (0.60, 0.58, 0.55), (0.92, 0.90, 0.86), (0.45, 0.40, 0.36)]
_WALLS = [(0.90, 0.88, 0.82), (0.70, 0.78, 0.85), (0.85, 0.75, 0.65), (0.60, 0.65, 0.60), (0.95, 0.95, 0.95),
          (0.55, 0.50, 0.60)]
_APPLIANCES = [(0.75, 0.76, 0.78), (0.12, 0.12, 0.13), (0.93, 0.93, 0.92), (0.55, 0.15, 0.12)]
_CABINETS = [(0.55, 0.42, 0.30), (0.85, 0.85, 0.82), (0.30, 0.40, 0.55), (0.35, 0.45, 0.35), (0.70, 0.60, 0.45)]


def family_id(name_or_id: str | int) -> int:
    """Family id from a name or a (string) id; RsclvizError if unknown."""
    s = str(name_or_id).strip()
    if s.isdigit() and int(s) < N_FAMILIES:
        return int(s)
    if s in FAMILIES:
        return FAMILIES.index(s)
    raise RsclvizError(f"unknown scene family {name_or_id!r} (choose from 0-{N_FAMILIES - 1} or "
                       f"{', '.join(FAMILIES)})")


def _rgb(c, a: float = 1.0) -> str:
    return fmt([*np.clip(c, 0, 1), a])


def _rgb3(c) -> str:
    return fmt(np.clip(c, 0, 1))


@dataclass
class SceneSpec:
    """The appearance of one (family, variant): build with `scene_spec`, emit with `scene_xml`."""

    family: int
    variant: int
    palette: dict[str, str]                 # colours for the task objects (see tasks.base)
    assets: list[str] = field(default_factory=list)
    bodies: list[str] = field(default_factory=list)
    headlight: str = ""

    @property
    def family_name(self) -> str:
        return FAMILIES[self.family]

    def xml(self) -> tuple[str, str, str]:
        """(`<asset>` content, `<worldbody>` content, `<headlight .../>` element)."""
        return "\n    ".join(self.assets), "\n    ".join(self.bodies), self.headlight


class _Builder:
    """Collects visual-only elements and checks they stay out of the arm workspace."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.assets: list[str] = []
        self.bodies: list[str] = []

    def jitter(self, c, amount: float = 0.06):
        return np.asarray(c) + self.rng.uniform(-amount, amount, 3)

    def texture(self, name: str, builtin: str, rgb1, rgb2, repeat=(1, 1), mark: str = "none",
                markrgb=(0, 0, 0), random: float = 0.0, size: int = 64, specular: float = 0.1) -> str:
        extra = f' mark="{mark}" markrgb="{_rgb3(markrgb)}"' if mark != "none" else ""
        extra += f' random="{random:.3f}"' if random > 0 else ""
        self.assets.append(f'<texture name="{name}_tex" type="2d" builtin="{builtin}" width="{size}" height="{size}" '
                           f'rgb1="{_rgb3(rgb1)}" rgb2="{_rgb3(rgb2)}"{extra}/>')
        self.assets.append(f'<material name="{name}" texture="{name}_tex" texrepeat="{fmt(repeat)}" '
                           f'texuniform="true" specular="{specular}" shininess="0.2"/>')
        return name

    def box(self, center, half, rgba: str | None = None, material: str | None = None, check: bool = True) -> None:
        self._geom("box", center, half, rgba, material, f'size="{fmt(half)}"', check)

    def cylinder(self, center, radius: float, half_h: float, rgba: str | None = None, material=None,
                 check: bool = True, axis: str = "z") -> None:
        euler = {"z": "0 0 0", "x": "0 1.5708 0", "y": "1.5708 0 0"}[axis]
        half = {"z": (radius, radius, half_h), "x": (half_h, radius, radius), "y": (radius, half_h, radius)}[axis]
        self._geom("cylinder", center, half, rgba, material, f'size="{radius:.4f} {half_h:.4f}" euler="{euler}"', check)

    def sphere(self, center, radius: float, rgba: str, check: bool = True) -> None:
        self._geom("sphere", center, (radius,) * 3, rgba, None, f'size="{radius:.4f}"', check)

    def _geom(self, kind, center, half, rgba, material, size_attr, check) -> None:
        center, half = np.asarray(center, float), np.asarray(half, float)
        if check:
            lo, hi = center - half, center + half
            inside = all(lo[i] < ARM_WORKSPACE[i, 1] - 1e-6 and hi[i] > ARM_WORKSPACE[i, 0] + 1e-6 for i in range(3))
            if inside:
                raise AssertionError(f"scene {kind} at {center} (half {half}) intrudes into the arm workspace")
        look = f'material="{material}"' if material else f'rgba="{rgba}"'
        self.bodies.append(f'<geom type="{kind}" pos="{fmt(center)}" {size_attr} {look} {_VIS} group="2"/>')


def scene_spec(family: int, variant: int) -> SceneSpec:
    """The deterministic appearance of `variant` in `family`."""
    if not 0 <= family < N_FAMILIES:
        raise RsclvizError(f"unknown scene family {family} (choose from 0-{N_FAMILIES - 1})")
    rng = np.random.default_rng([int(family), int(variant) & 0xFFFFFFFF, 0x5CE7E])
    b = _Builder(rng)
    _room(b, family)
    [_wide_tabletop, _stove_front_right, _stove_front, _oven_front][family](b)
    _distractors(b, family)
    headlight, lights = _lighting(rng)
    b.bodies[:0] = lights
    cab = b.jitter(_CABINETS[rng.integers(len(_CABINETS))], 0.05)
    palette = {"cabinet": _rgb(cab), "door": _rgb(cab * 1.08 + 0.03),
               "handle": _rgb(b.jitter((0.72, 0.72, 0.75), 0.1) if rng.random() < 0.7 else (0.15, 0.15, 0.15))}
    return SceneSpec(family, int(variant), palette, b.assets, b.bodies, headlight)


def _lighting(rng: np.random.Generator) -> tuple[str, list[str]]:
    """Headlight plus a key light (random direction, intensity, warm/cool tint) and a fill light."""
    tint = np.array([1.0, 0.97, 0.9]) if rng.random() < 0.5 else np.array([0.9, 0.95, 1.0])
    key = rng.uniform(0.45, 0.8) * tint
    az, el = rng.uniform(-1.2, 1.2), rng.uniform(0.9, 1.35)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    amb = rng.uniform(0.18, 0.35)
    head = (f'<headlight ambient="{amb:.3f} {amb:.3f} {amb:.3f}" diffuse="{rng.uniform(0.15, 0.3):.3f} '
            f'{rng.uniform(0.15, 0.3):.3f} {rng.uniform(0.15, 0.3):.3f}" specular="0.05 0.05 0.05"/>')
    fill = rng.uniform(0.1, 0.25)
    lights = [
        f'<light name="key" directional="true" pos="{fmt(-2.0 * d + [0.4, 0, TABLE_Z])}" dir="{fmt(d)}" '
        f'diffuse="{_rgb3(key)}" specular="0.1 0.1 0.1" castshadow="true"/>',
        f'<light name="fill" directional="true" pos="0.4 0 3" dir="{fmt([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), -1])}" '
        f'diffuse="{fill:.3f} {fill:.3f} {fill:.3f}" specular="0 0 0" castshadow="false"/>',
    ]
    return head, lights


def _room(b: _Builder, family: int) -> None:
    """Floor and walls (no skybox: the walls fill every view); the kitchens (families 1-3) have
    their back wall close behind."""
    rng = b.rng
    if rng.random() < 0.5:
        c = b.jitter(_STONES[rng.integers(len(_STONES))], 0.08)
        floor = b.texture("floor", "checker", c, c * 0.75, repeat=(2, 2), mark="edge", markrgb=c * 0.5, size=128)
    else:
        c = b.jitter(_WOODS[rng.integers(len(_WOODS))], 0.08)
        floor = b.texture("floor", "flat", c, c * 0.8, repeat=(4, 4), mark="random", markrgb=c * 0.7,
                          random=0.25, size=128)
    b.bodies.append(f'<geom name="floor" type="plane" size="6 6 0.1" material="{floor}" {_VIS} group="2"/>')
    w = b.jitter(_WALLS[rng.integers(len(_WALLS))], 0.05)
    if family != 0 and rng.random() < 0.6:
        wall = b.texture("wall", "checker", w, w * 0.88, repeat=(12, 12), mark="edge", markrgb=w * 0.7, size=64)
    else:
        wall = b.texture("wall", "flat", w, w, repeat=(1, 1), mark="random", markrgb=w * 0.92, random=0.05)
    back_x = 2.6 if family == 0 else 1.45
    b.box([back_x + 0.05, 0, 1.5], [0.05, 3.0, 1.5], material=wall, check=False)
    b.box([0.6, 2.2, 1.5], [2.5, 0.05, 1.5], material=wall, check=False)
    b.box([0.6, -2.2, 1.5], [2.5, 0.05, 1.5], material=wall, check=False)


def _table(b: _Builder, x_range, y_range, kitchen: bool) -> None:
    """Table or counter top (top face at TABLE_Z) with legs or a cabinet front below."""
    rng = b.rng
    if kitchen:
        c = b.jitter(_STONES[rng.integers(len(_STONES))], 0.06)
        mat = b.texture(f"top{len(b.assets)}", "flat", c, c, repeat=(3, 3), mark="random", markrgb=c * 0.7,
                        random=0.3, size=128)
    else:
        c = b.jitter(_WOODS[rng.integers(len(_WOODS))], 0.06)
        mat = b.texture(f"top{len(b.assets)}", "gradient", c, c * 0.8, repeat=(1, 1), size=64)
    (x0, x1), (y0, y1) = x_range, y_range
    cx, cy, hx, hy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    b.box([cx, cy, TABLE_Z - 0.02], [hx, hy, 0.02], material=mat, check=False)
    if kitchen:
        front = b.jitter(_CABINETS[rng.integers(len(_CABINETS))], 0.06)
        b.box([cx, cy, (TABLE_Z - 0.04) / 2 + 0.08], [hx - 0.03, hy - 0.03, (TABLE_Z - 0.04) / 2 - 0.08],
              rgba=_rgb(front), check=False)
        b.box([cx, cy, 0.04], [hx - 0.06, hy - 0.06, 0.04], rgba=_rgb(front * 0.4), check=False)
    else:
        leg = _rgb(c * 0.7)
        for sx in (x0 + 0.06, x1 - 0.06):
            for sy in (y0 + 0.06, y1 - 0.06):
                b.box([sx, sy, (TABLE_Z - 0.04) / 2], [0.03, 0.03, (TABLE_Z - 0.04) / 2], rgba=leg, check=False)


def _cooktop(b: _Builder, cx: float, cy: float, hx: float, hy: float) -> None:
    """A cooktop on the counter: dark glass or steel plate, four burners, knobs on the front edge."""
    rng = b.rng
    plate = (0.06, 0.06, 0.07) if rng.random() < 0.6 else b.jitter((0.7, 0.7, 0.72), 0.05)
    b.box([cx, cy, TABLE_Z + 0.012], [hx, hy, 0.012], rgba=_rgb(plate))
    ring = _rgb((0.8, 0.25, 0.1)) if rng.random() < 0.3 else _rgb((0.25, 0.25, 0.27))
    for dx in (-0.5, 0.5):
        for dy in (-0.5, 0.5):
            r = 0.055 if dx * dy > 0 else 0.07
            b.cylinder([cx + dx * hx, cy + dy * hy, TABLE_Z + 0.026], r, 0.002, rgba=ring)
    for k in range(4):
        b.cylinder([cx - hx + 0.02, cy - hy + (k + 0.5) * 2 * hy / 4, TABLE_Z + 0.035], 0.014, 0.012,
                   rgba=_rgb((0.15, 0.15, 0.15)))


def _wide_tabletop(b: _Builder) -> None:
    _table(b, (-0.30, 1.25), (-1.05, 1.05), kitchen=False)


def _stove_front_right(b: _Builder) -> None:
    _table(b, (-0.30, 1.15), (-1.15, 0.85), kitchen=True)
    _cooktop(b, 0.78, -0.82, 0.25, 0.28)
    _backsplash_and_upper_cabinets(b, y_range=(-1.15, 0.85))


def _stove_front(b: _Builder) -> None:
    _table(b, (-0.30, 1.40), (-1.0, 1.0), kitchen=True)
    _cooktop(b, 1.13, 0.0, 0.2, 0.34)
    hood = _rgb(b.jitter(_APPLIANCES[b.rng.integers(len(_APPLIANCES))], 0.04))
    b.box([1.2, 0.0, TABLE_Z + 0.78], [0.2, 0.42, 0.07], rgba=hood)
    b.box([1.33, 0.0, TABLE_Z + 1.1], [0.08, 0.14, 0.26], rgba=hood)
    _backsplash_and_upper_cabinets(b, y_range=(-1.0, 1.0), skip=(-0.45, 0.45))


def _oven_front(b: _Builder) -> None:
    _table(b, (-0.30, 0.96), (-1.0, 1.0), kitchen=True)
    rng = b.rng
    body = b.jitter(_APPLIANCES[rng.integers(len(_APPLIANCES))], 0.04)
    top = TABLE_Z + 0.62
    b.box([1.2, 0.0, top / 2], [0.24, 0.40, top / 2], rgba=_rgb(body))
    b.box([0.952, 0.0, TABLE_Z + 0.2], [0.008, 0.3, 0.17], rgba=_rgb((0.05, 0.05, 0.07)))   # window
    b.cylinder([0.93, 0.0, TABLE_Z + 0.42], 0.012, 0.28, rgba=_rgb((0.8, 0.8, 0.82)), axis="y")  # handle
    b.box([0.952, 0.0, TABLE_Z + 0.54], [0.008, 0.36, 0.05], rgba=_rgb(body * 0.6))     # panel
    for k in range(5):
        b.cylinder([0.935, -0.28 + k * 0.14, TABLE_Z + 0.54], 0.018, 0.01, rgba=_rgb((0.2, 0.2, 0.2)), axis="x")
    b.box([0.952, 0.0, TABLE_Z - 0.3], [0.008, 0.36, 0.2], rgba=_rgb(body * 0.8))       # lower drawer
    _table(b, (0.96, 1.4), (0.42, 1.0), kitchen=True)
    _table(b, (0.96, 1.4), (-1.0, -0.42), kitchen=True)


def _backsplash_and_upper_cabinets(b: _Builder, y_range, skip=None) -> None:
    rng = b.rng
    c = b.jitter(_CABINETS[rng.integers(len(_CABINETS))], 0.06)
    y0, y1 = y_range
    segments = [(y0, y1)] if skip is None else [(y0, skip[0]), (skip[1], y1)]
    for a, z in segments:
        b.box([1.25, (a + z) / 2, TABLE_Z + 0.95], [0.17, (z - a) / 2 - 0.01, 0.22], rgba=_rgb(c))
        for k in range(max(1, int(round((z - a) / 0.45)))):
            w = (z - a) / max(1, int(round((z - a) / 0.45)))
            b.box([1.075, a + (k + 0.5) * w, TABLE_Z + 0.80], [0.006, 0.01, 0.05], rgba=_rgb((0.7, 0.7, 0.7)))


def _distractors(b: _Builder, family: int) -> None:
    """0-5 small props (cups, boxes, fruit, bottles) in free areas of the table, outside the workspace."""
    rng = b.rng
    zones = {  # (x range, y range) of the prop's centre; footprints stay outside ARM_WORKSPACE
        0: [((1.0, 1.15), (-0.9, 0.9)), ((0.2, 0.85), (0.62, 0.95)), ((0.2, 0.85), (-0.95, -0.62))],
        1: [((0.98, 1.05), (-0.45, 0.75)), ((0.2, 0.85), (0.62, 0.78))],
        2: [((0.2, 0.85), (0.62, 0.9)), ((0.2, 0.85), (-0.9, -0.62)), ((0.98, 1.3), (0.5, 0.9))],
        3: [((0.2, 0.8), (0.62, 0.9)), ((0.2, 0.8), (-0.9, -0.62)), ((1.0, 1.3), (0.5, 0.9))],
    }[family]
    for _ in range(int(rng.integers(0, 6))):
        (x0, x1), (y0, y1) = zones[rng.integers(len(zones))]
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        rgba = _rgb(rng.uniform(0.05, 0.95, 3))
        kind = rng.integers(4)
        if kind == 0:    # cup / can
            r, h = rng.uniform(0.03, 0.045), rng.uniform(0.04, 0.07)
            b.cylinder([x, y, TABLE_Z + h], r, h, rgba=rgba)
        elif kind == 1:  # box
            half = rng.uniform(0.025, 0.07, 3)
            b.box([x, y, TABLE_Z + half[2]], half, rgba=rgba)
        elif kind == 2:  # fruit / ball
            r = rng.uniform(0.03, 0.05)
            b.sphere([x, y, TABLE_Z + r], r, rgba=rgba)
        else:            # bottle
            r, h = rng.uniform(0.025, 0.035), rng.uniform(0.08, 0.12)
            b.cylinder([x, y, TABLE_Z + h], r, h, rgba=rgba)
            b.cylinder([x, y, TABLE_Z + 2 * h + 0.03], r * 0.4, 0.03, rgba=rgba)
