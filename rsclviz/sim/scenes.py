"""Scene families and their variants: everything in a scene that only changes appearance.

A *family* fixes the dominant visual layout (mirroring the RS-CL paper's G1-G4):

  0 `wide_tabletop`      a wide table in an open room, small objects scattered around,
  1 `stove_front_right`  a kitchen counter with a cooktop to the robot's front right,
  2 `stove_front`        a cooktop with a range hood directly in front of the robot,
  3 `oven_front`         a tall oven directly in front of the robot, counters beside it.

Each family also has its own look where the cameras actually look (see `_STYLES`): the material
and colour of the table / counter top (most of both shoulder views and all of the wrist view),
the walls along the top of the shoulder views, appliances and shelves at the views' edges, the
task cabinet's colours and the light's tint:

  0 honey-oak plank table, cream plaster walls, bookshelves on the far wall, warm light;
  1 blue ceramic-tile counter, white tiled walls, navy upper cabinets, a steel fridge, cool light;
  2 white marble counter, dark green walls, black glass cooktop and hood, neutral light;
  3 black speckled granite counter, terracotta brick walls, a stainless oven, warm dim light.

A *variant* (any int) only perturbs its family's look, deterministically from (family, variant):
every family colour moves by up to +-`VARIANT_JITTER` per channel, the top and walls get a
brightness factor in `VARIANT_SHADE` and a pattern scale in `VARIANT_CELL`, the key light moves
and changes intensity, and 0-5 distractor objects are placed. Variants of one family look more
alike than any two families (checked in tests). Every element emitted here is visual-only
(`contype=0 conaffinity=0`) and lies outside `ARM_WORKSPACE`, the box the arm and the task
objects move in, so a scene never changes the physics and never blocks the arm or the cameras'
view of the workspace.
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

# Each family has its own look in the parts of the views that the cameras actually see: the
# table / counter top (most of both shoulder views and all of the wrist view), the wall and
# appliances along the top of the shoulder views, the task's cabinet, and the lighting's tint.
# Variants only jitter these colours slightly (VARIANT_JITTER), move the light a little and
# place 0-5 small distractors, so a family's variants look alike and the families do not.
#   top: counter/table top colour, its texture kind, and the size of one pattern cell (m)
#   wall: wall colour and texture kind; trim: a second wall colour (tiles, brick mortar, ...)
#   cabinet/door/handle: the open_door task's cabinet; upper: upper cabinets / shelf colour
#   appliance: cooktop plate, hood and oven body; tint: light colour; ambient: headlight ambient
_STYLES = (
    dict(  # 0 wide_tabletop: honey-oak plank table in a warm cream room, open shelving far back
        top=(0.76, 0.52, 0.28), top_kind="planks", top_cell=(0.9, 0.10),
        wall=(0.93, 0.86, 0.68), wall_kind="plaster", trim=(0.55, 0.36, 0.20),
        floor=(0.45, 0.30, 0.18), upper=(0.50, 0.32, 0.18), appliance=(0.30, 0.22, 0.16),
        cabinet=(0.62, 0.44, 0.26), door=(0.70, 0.52, 0.32), handle=(0.20, 0.18, 0.16),
        tint=(1.0, 0.90, 0.74), ambient=0.30),
    dict(  # 1 stove_front_right: blue ceramic-tile counter, white tiled walls, navy cabinets, steel cooktop
        top=(0.22, 0.40, 0.72), top_kind="tiles", top_cell=(0.10, 0.10), grout=(0.80, 0.85, 0.92),
        wall=(0.93, 0.95, 0.97), wall_kind="tiles", trim=(0.62, 0.70, 0.80),
        floor=(0.30, 0.32, 0.36), upper=(0.12, 0.18, 0.34), appliance=(0.72, 0.74, 0.78),
        cabinet=(0.90, 0.90, 0.88), door=(0.96, 0.96, 0.94), handle=(0.15, 0.20, 0.35),
        tint=(0.85, 0.92, 1.0), ambient=0.30),
    dict(  # 2 stove_front: white marble counter, dark green walls, black glass cooktop, black hood
        top=(0.90, 0.89, 0.86), top_kind="marble", top_cell=(0.5, 0.5), vein=(0.55, 0.55, 0.58),
        wall=(0.16, 0.36, 0.26), wall_kind="plaster", trim=(0.10, 0.25, 0.18),
        floor=(0.20, 0.20, 0.20), upper=(0.85, 0.84, 0.80), appliance=(0.07, 0.07, 0.08),
        cabinet=(0.35, 0.50, 0.40), door=(0.42, 0.58, 0.47), handle=(0.85, 0.72, 0.35),
        tint=(1.0, 1.0, 1.0), ambient=0.28),
    dict(  # 3 oven_front: black speckled granite counter, terracotta brick walls, stainless oven
        top=(0.12, 0.12, 0.13), top_kind="granite", top_cell=(0.4, 0.4), fleck=(0.62, 0.60, 0.56),
        wall=(0.68, 0.34, 0.22), wall_kind="brick", trim=(0.86, 0.80, 0.70),
        floor=(0.55, 0.50, 0.42), upper=(0.36, 0.22, 0.14), appliance=(0.78, 0.78, 0.80),
        cabinet=(0.55, 0.20, 0.30), door=(0.64, 0.26, 0.36), handle=(0.85, 0.85, 0.88),
        tint=(1.0, 0.86, 0.70), ambient=0.26),
)
VARIANT_JITTER = 0.07  # +- per RGB channel: how far a variant moves a family colour
VARIANT_SHADE = (0.85, 1.15)  # a variant's brightness factor of the top and wall colours
VARIANT_CELL = (0.75, 1.35) # a variant's scale of the top's and wall's pattern cells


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

    def __init__(self, rng: np.random.Generator, style: dict):
        self.rng = rng
        self.style = style
        self.shade = rng.uniform(*VARIANT_SHADE)
        self.cell = rng.uniform(*VARIANT_CELL)
        self.assets: list[str] = []
        self.bodies: list[str] = []

    def jitter(self, c, amount: float = VARIANT_JITTER):
        return np.asarray(c) + self.rng.uniform(-amount, amount, 3)

    def col(self, key_or_rgb, amount: float = VARIANT_JITTER):
        """A family colour (a `_STYLES` key or an RGB) moved by the variant's small jitter."""
        c = self.style[key_or_rgb] if isinstance(key_or_rgb, str) else key_or_rgb
        return np.clip(self.jitter(c, amount), 0, 1)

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
    b = _Builder(rng, _STYLES[family])
    _room(b, family)
    [_wide_tabletop, _stove_front_right, _stove_front, _oven_front][family](b)
    _distractors(b, family)
    headlight, lights = _lighting(b)
    b.bodies[:0] = lights
    cab = b.col("cabinet")
    palette = {"cabinet": _rgb(cab), "door": _rgb(b.col("door")), "handle": _rgb(b.col("handle"))}
    return SceneSpec(family, int(variant), palette, b.assets, b.bodies, headlight)


def _lighting(b: _Builder) -> tuple[str, list[str]]:
    """Headlight plus a key light (the family's tint; the variant moves it a little and changes
    its intensity by up to +-12%) and a fill light."""
    rng, st = b.rng, b.style
    tint = np.asarray(st["tint"])
    key = rng.uniform(0.45, 0.80) * tint
    az, el = rng.uniform(-0.9, 0.9), rng.uniform(0.95, 1.3)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    amb = st["ambient"] * rng.uniform(0.8, 1.2) * tint
    dif = rng.uniform(0.2, 0.26) * tint
    head = (f'<headlight ambient="{_rgb3(amb)}" diffuse="{_rgb3(dif)}" specular="0.05 0.05 0.05"/>')
    fill = rng.uniform(0.15, 0.2)
    lights = [
        f'<light name="key" directional="true" pos="{fmt(-2.0 * d + [0.4, 0, TABLE_Z])}" dir="{fmt(d)}" '
        f'diffuse="{_rgb3(key)}" specular="0.1 0.1 0.1" castshadow="true"/>',
        f'<light name="fill" directional="true" pos="0.4 0 3" dir="{fmt([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), -1])}" '
        f'diffuse="{_rgb3(fill * tint)}" specular="0 0 0" castshadow="false"/>',
    ]
    return head, lights


def _surface(b: _Builder, name: str, kind: str, c, cell, *, mark_rgb=None) -> str:
    """A material of one of the family texture kinds; `cell` = (u, v) size of one pattern cell (m)."""
    c = np.asarray(c)
    rep = (1.0 / cell[0], 1.0 / cell[1])
    if kind == "planks":   # staggered boards: a stretched checker of two shades, dark seams
        return b.texture(name, "checker", c, c * 0.84, repeat=(rep[0] / 2, rep[1] / 2), mark="edge",
                         markrgb=c * 0.5, size=16)
    if kind == "tiles":    # square tiles with light grout
        return b.texture(name, "flat", c, c, repeat=rep, mark="edge", markrgb=mark_rgb, size=16)
    if kind == "brick":    # bricks with mortar lines
        return b.texture(name, "flat", c, c, repeat=rep, mark="edge", markrgb=mark_rgb, size=12)
    if kind == "marble":   # light stone with grey flecks
        return b.texture(name, "flat", c, c, repeat=rep, mark="random", markrgb=mark_rgb, random=0.06,
                         size=64)
    if kind == "granite":  # dark stone with light speckles
        return b.texture(name, "flat", c, c, repeat=rep, mark="random", markrgb=mark_rgb, random=0.07,
                         size=64, specular=0.3)
    if kind == "plaster":  # a nearly flat painted wall
        return b.texture(name, "flat", c, c, repeat=rep, mark="random", markrgb=c * 0.93, random=0.04,
                         size=32)
    raise ValueError(kind)


def _room(b: _Builder, family: int) -> None:
    """Floor and walls in the family's colours and textures (no skybox: the walls fill every
    view); the kitchens (families 1-3) have their back wall close behind."""
    st = b.style
    f = b.col("floor")
    floor = b.texture("floor", "checker", f, f * 0.8, repeat=(1.5, 1.5), mark="edge", markrgb=f * 0.6, size=32)
    b.bodies.append(f'<geom name="floor" type="plane" size="6 6 0.1" material="{floor}" {_VIS} group="2"/>')
    cell = {"tiles": (0.15, 0.075), "brick": (0.22, 0.07)}.get(st["wall_kind"], (0.5, 0.5))
    wall = _surface(b, "wall", st["wall_kind"], b.col("wall") * b.shade, np.multiply(cell, b.cell),
                    mark_rgb=b.col("trim"))
    back_x = 2.6 if family == 0 else 1.45
    b.box([back_x + 0.05, 0, 1.5], [0.05, 3.0, 1.5], material=wall, check=False)
    b.box([0.6, 2.2, 1.5], [2.5, 0.05, 1.5], material=wall, check=False)
    b.box([0.6, -2.2, 1.5], [2.5, 0.05, 1.5], material=wall, check=False)


def _table(b: _Builder, x_range, y_range, kitchen: bool) -> None:
    """Table or counter top (top face at TABLE_Z, the family's material) with legs or a cabinet
    front below."""
    st = b.style
    c = np.clip(b.col("top") * b.shade, 0, 1)
    mark = st.get("grout", st.get("vein", st.get("fleck")))
    mat = _surface(b, f"top{len(b.assets)}", st["top_kind"], c, np.multiply(st["top_cell"], b.cell),
                   mark_rgb=None if mark is None else b.col(mark))
    (x0, x1), (y0, y1) = x_range, y_range
    cx, cy, hx, hy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    b.box([cx, cy, TABLE_Z - 0.02], [hx, hy, 0.02], material=mat, check=False)
    if kitchen:
        front = b.col("upper")
        b.box([cx, cy, (TABLE_Z - 0.04) / 2 + 0.08], [hx - 0.03, hy - 0.03, (TABLE_Z - 0.04) / 2 - 0.08],
              rgba=_rgb(front), check=False)
        b.box([cx, cy, 0.04], [hx - 0.06, hy - 0.06, 0.04], rgba=_rgb(front * 0.4), check=False)
    else:
        leg = _rgb(c * 0.7)
        for sx in (x0 + 0.06, x1 - 0.06):
            for sy in (y0 + 0.06, y1 - 0.06):
                b.box([sx, sy, (TABLE_Z - 0.04) / 2], [0.03, 0.03, (TABLE_Z - 0.04) / 2], rgba=leg, check=False)


def _cooktop(b: _Builder, cx: float, cy: float, hx: float, hy: float, ring) -> None:
    """A cooktop on the counter in the family's appliance colour: four burners, knobs on the front edge."""
    b.box([cx, cy, TABLE_Z + 0.012], [hx, hy, 0.012], rgba=_rgb(b.col("appliance")))
    for dx in (-0.5, 0.5):
        for dy in (-0.5, 0.5):
            r = 0.055 if dx * dy > 0 else 0.07
            b.cylinder([cx + dx * hx, cy + dy * hy, TABLE_Z + 0.026], r, 0.002, rgba=_rgb(b.jitter(ring, 0.02)))
    for k in range(4):
        b.cylinder([cx - hx + 0.02, cy - hy + (k + 0.5) * 2 * hy / 4, TABLE_Z + 0.035], 0.014, 0.012,
                   rgba=_rgb((0.15, 0.15, 0.15)))


def _wide_tabletop(b: _Builder) -> None:
    _table(b, (-0.30, 1.25), (-1.05, 1.05), kitchen=False)
    # open shelving and a window on the far wall (2.6 m): the top of both shoulder views
    shelf = b.col("upper")
    for z in (1.05, 1.45, 1.85):
        b.box([2.45, 0.0, z], [0.12, 1.3, 0.02], rgba=_rgb(shelf))
    for y in (-1.3, 0.0, 1.3):
        b.box([2.45, y, 1.45], [0.12, 0.02, 0.42], rgba=_rgb(shelf))
    for z in (1.07, 1.47):   # books: a few fixed colour bands with a little per-variant jitter
        y = -1.25
        for k in range(18):
            w = 0.04 + 0.03 * ((k * 7) % 3) / 2
            col = ((0.55, 0.15, 0.12), (0.15, 0.30, 0.50), (0.80, 0.70, 0.45), (0.20, 0.40, 0.25))[k % 4]
            b.box([2.45, y + w / 2, z + 0.13], [0.09, w / 2 - 0.004, 0.13], rgba=_rgb(b.jitter(col, 0.03)))
            y += w + (0.0 if k % 6 else 0.12)
            if y > 1.2:
                break


def _stove_front_right(b: _Builder) -> None:
    _table(b, (-0.30, 1.15), (-1.15, 0.85), kitchen=True)
    _cooktop(b, 0.78, -0.82, 0.25, 0.28, ring=(0.30, 0.30, 0.32))
    _backsplash_and_upper_cabinets(b, y_range=(-1.15, 0.85))
    # a steel fridge at the left end of the counter
    b.box([0.9, 1.25, 1.0], [0.35, 0.35, 1.0], rgba=_rgb(b.col("appliance")))
    b.box([0.54, 1.0, 1.2], [0.012, 0.012, 0.3], rgba=_rgb((0.2, 0.2, 0.22)))


def _stove_front(b: _Builder) -> None:
    _table(b, (-0.30, 1.40), (-1.0, 1.0), kitchen=True)
    _cooktop(b, 1.13, 0.0, 0.2, 0.34, ring=(0.80, 0.25, 0.10))
    hood = _rgb(b.col("appliance"))
    b.box([1.2, 0.0, TABLE_Z + 0.78], [0.2, 0.42, 0.07], rgba=hood)
    b.box([1.33, 0.0, TABLE_Z + 1.1], [0.08, 0.14, 0.26], rgba=hood)
    _backsplash_and_upper_cabinets(b, y_range=(-1.0, 1.0), skip=(-0.45, 0.45))


def _oven_front(b: _Builder) -> None:
    _table(b, (-0.30, 0.96), (-1.0, 1.0), kitchen=True)
    body = b.col("appliance")
    top = TABLE_Z + 0.62
    b.box([1.2, 0.0, top / 2], [0.24, 0.40, top / 2], rgba=_rgb(body))
    b.box([0.952, 0.0, TABLE_Z + 0.2], [0.008, 0.3, 0.17], rgba=_rgb((0.05, 0.05, 0.07)))   # window
    b.cylinder([0.93, 0.0, TABLE_Z + 0.42], 0.012, 0.28, rgba=_rgb((0.2, 0.2, 0.22)), axis="y")  # handle
    b.box([0.952, 0.0, TABLE_Z + 0.54], [0.008, 0.36, 0.05], rgba=_rgb(body * 0.6))     # panel
    for k in range(5):
        b.cylinder([0.935, -0.28 + k * 0.14, TABLE_Z + 0.54], 0.018, 0.01, rgba=_rgb((0.2, 0.2, 0.2)), axis="x")
    b.box([0.952, 0.0, TABLE_Z - 0.3], [0.008, 0.36, 0.2], rgba=_rgb(body * 0.8))       # lower drawer
    _table(b, (0.96, 1.4), (0.42, 1.0), kitchen=True)
    _table(b, (0.96, 1.4), (-1.0, -0.42), kitchen=True)
    _backsplash_and_upper_cabinets(b, y_range=(-1.0, 1.0), skip=(-0.45, 0.45))


def _backsplash_and_upper_cabinets(b: _Builder, y_range, skip=None) -> None:
    c = b.col("upper")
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
        c = rng.uniform(0.05, 0.95, 3)
        rgba = _rgb(0.5 * c + 0.5 * c.mean())   # half-saturated: never a task marker's pure hue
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
