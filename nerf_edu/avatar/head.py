"""A procedural parametric head: template mesh, expression blendshapes, rigid pose, albedo.

FLAME needs a registration to download, so the package builds its own head. Everything is a
closed-form function of the template position, so the head is deterministic from a seed and
needs no data file:

- **skin surface** — a star-shaped surface
  :math:`\\mathbf x(\\mathbf d) = r(\\mathbf d)\\,\\mathbf d`
  over the unit directions :math:`\\mathbf d` of an icosphere. :math:`r` is the smooth union
  (a :math:`p`-norm of radial functions) of a cranium ellipsoid, a jaw ellipsoid and a neck
  cylinder, plus Gaussian relief along :math:`\\mathbf d`: nose, brow ridge, cheeks, lips and the
  mouth line, chin, eye sockets and a layer of hair. It is one closed, watertight surface.
- **eyes** — two eyeball spheres sitting in the sockets; **ears** — two flattened ellipsoids.
- **expressions** — per-vertex offsets :math:`\\Delta_k` (the 16 ARKit-style names the ICT face
  model uses, so one driver sequence serves both heads):
  :math:`\\mathbf x(\\mathbf e) = \\bar{\\mathbf x} + \\sum_k e_k\\,\\Delta_k`,
  :math:`e_k \\in [0, 1]`.
- **rigid pose** — :math:`\\mathbf x' = R(\\boldsymbol\\theta)(\\mathbf x - \\mathbf c) + \\mathbf c
  + \\mathbf t`, a rotation about a pivot :math:`\\mathbf c` in the neck.
- **albedo** — per-vertex colours: skin with seeded mottling and blush, hair with strands, brows,
  lips, a dark mouth line, eye shadow, sclera, iris and pupil.

Units are **metres** (FLAME's and INSTA's unit), the face looks towards **+z**, **+y** is up and
the subject's left is **+x** (the ICT face model's convention).

>>> head = make_head(seed=0)
>>> head.vertices.shape[1], head.triangles.shape[1], len(head.expression_names)
(3, 3, 16)
>>> x = head.posed(np.eye(16)[0])          # jaw fully open, neutral pose
>>> bool(np.abs(x - head.vertices).max() > 0.01)
True
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "EXPRESSION_NAMES",
    "REGION_NAMES",
    "HeadModel",
    "euler_rotation",
    "make_head",
]

#: The 16 expression blendshapes, in the order of the ICT face model (ARKit names).
EXPRESSION_NAMES: tuple[str, ...] = (
    "jawOpen", "mouthSmile_L", "mouthSmile_R", "mouthFunnel", "mouthPucker",
    "mouthFrown_L", "mouthFrown_R", "browInnerUp_L", "browInnerUp_R", "browDown_L",
    "browDown_R", "eyeBlink_L", "eyeBlink_R", "cheekPuff_L", "cheekPuff_R", "jawLeft",
)

#: Triangle regions of the built-in head (index = value of ``triangle_region``).
REGION_NAMES: tuple[str, ...] = (
    "skin", "hair", "lips", "eyeball_left", "eyeball_right", "ear_left", "ear_right",
)

# Landmarks of the template (metres): eye centres are at x = ±EYE_X, y = EYE_Y.
EYE_X, EYE_Y = 0.032, 0.0
MOUTH_Y = -0.063
EYE_RADIUS = 0.0125


@dataclass(frozen=True)
class HeadModel:
    """A parametric head: template, blendshapes, albedo, regions.

    - ``vertices`` (V, 3) float64, metres: the neutral template.
    - ``triangles`` (F, 3) int64, counter-clockwise seen from outside (outward normals).
    - ``expression_deltas`` (K, V, 3): per-vertex offset of each blendshape at weight 1.
    - ``expression_names`` (K,): names of the blendshapes.
    - ``albedo`` (V, 3) in [0, 1]: per-vertex diffuse colour (linear RGB).
    - ``triangle_region`` (F,) int: index into ``region_names``.
    - ``pivot`` (3,): the centre of the rigid head rotation.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    expression_deltas: np.ndarray
    expression_names: tuple[str, ...]
    albedo: np.ndarray
    triangle_region: np.ndarray
    region_names: tuple[str, ...]
    pivot: np.ndarray = field(default_factory=lambda: np.array([0.0, -0.05, -0.01]))

    @property
    def n_expressions(self) -> int:
        return len(self.expression_names)

    def expressed(self, expression: np.ndarray) -> np.ndarray:
        """Template with blendshapes applied: :math:`\\bar{\\mathbf x} + \\sum_k e_k \\Delta_k`.

        ``expression`` (K,) weights (typically in [0, 1]); returns (V, 3).
        """
        e = np.asarray(expression, dtype=np.float64)
        if e.shape != (self.n_expressions,):
            raise ValueError(f"HeadModel: 'expression' must have shape ({self.n_expressions},), "
                             f"got {e.shape}; give one weight per name in expression_names")
        return self.vertices + np.tensordot(e, self.expression_deltas, axes=1)

    def posed(
        self,
        expression: np.ndarray,
        rotation: np.ndarray | None = None,
        translation: np.ndarray | None = None,
    ) -> np.ndarray:
        """Expressed template under the rigid pose
        :math:`\\mathbf x' = R(\\mathbf x - \\mathbf c) + \\mathbf c + \\mathbf t`.

        ``rotation`` (3,) Euler angles in radians (pitch about x, yaw about y, roll about z;
        see :func:`euler_rotation`) or a (3, 3) matrix; ``translation`` (3,) metres.
        """
        x = self.expressed(expression)
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        if R.shape == (3,):
            R = euler_rotation(R)
        if R.shape != (3, 3):
            raise ValueError(f"HeadModel.posed: 'rotation' must be (3,) Euler angles or a (3, 3) "
                             f"matrix, got shape {R.shape}")
        t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
        return (x - self.pivot) @ R.T + self.pivot + t


def euler_rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation :math:`R = R_z(\\gamma)\\,R_y(\\beta)\\,R_x(\\alpha)` from ``angles`` = (α, β, γ)
    in radians: pitch (nod, about x), yaw (turn, about y), roll (tilt, about z).

    >>> R = euler_rotation([0.0, np.pi / 2, 0.0])
    >>> np.round(R @ [0.0, 0.0, 1.0], 12)    # yaw by 90°: +z turns to +x
    array([1., 0., 0.])
    """
    a, b, c = np.asarray(angles, dtype=np.float64)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


# --------------------------------------------------------------------------------------------
# Shape: radial functions of the skin surface
# --------------------------------------------------------------------------------------------


def _ellipsoid_radius(d: np.ndarray, centre, axes) -> np.ndarray:
    """Far root t of |(t d − c)/a| = 1 for unit directions d (0 where the ray misses)."""
    c, a = np.asarray(centre, float), np.asarray(axes, float)
    A = ((d / a) ** 2).sum(-1)
    B = (d * c / a**2).sum(-1)
    C = ((c / a) ** 2).sum() - 1.0
    disc = B**2 - A * C
    return np.where(disc > 0, (B + np.sqrt(np.maximum(disc, 0))) / A, 0.0)


def _neck_radius(d: np.ndarray, radius: float, length: float) -> np.ndarray:
    """Radial function of a vertical cylinder (axis = −y from the origin, capped at −length)."""
    rho = np.hypot(d[:, 0], d[:, 2])
    down = -d[:, 1]
    side = radius / np.maximum(rho, 1e-12)
    cap = length / np.maximum(down, 1e-12)
    return np.where(down > 0, np.minimum(side, cap), 0.0)


def _gauss(x, y, x0, y0, sx, sy):
    return np.exp(-0.5 * (((x - x0) / sx) ** 2 + ((y - y0) / sy) ** 2))


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _sigmoid(x):
    return 0.5 * (1 + np.tanh(0.5 * x))


def _hair_line(p: np.ndarray) -> np.ndarray:
    """Signed height above the hair line (> 0: hair), metres, on template positions p (N, 3).

    The line sits at the top of the forehead in front (with temple recesses at |x| ≈ 4.5 cm),
    drops towards the nape behind, and comes down as sideburns in front of the ears."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    line = 0.058 - 0.010 * np.exp(-0.5 * ((np.abs(x) - 0.045) / 0.012) ** 2)
    line = line - 0.11 * _smoothstep(0.0, -0.06, z)
    line = line - 0.05 * _smoothstep(0.055, 0.072, np.abs(x)) * _smoothstep(0.04, 0.0, z)
    return y - line


def _skin_surface(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base radius (before relief) and the relief along d, for unit directions d (V, 3)."""
    p = 10.0
    r_cranium = _ellipsoid_radius(d, (0, 0.005, -0.005), (0.074, 0.098, 0.094))
    r_jaw = _ellipsoid_radius(d, (0, -0.052, 0.018), (0.056, 0.06, 0.07))
    r_neck = _neck_radius(d, 0.052, 0.24)
    r = (r_cranium**p + r_jaw**p + r_neck**p) ** (1 / p)
    q = r[:, None] * d
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    ax = np.abs(x)
    front = _smoothstep(0.02, 0.06, z)
    relief = np.zeros_like(r)
    # Nose: a ridge from the bridge (y ≈ 0.01) to the tip (y ≈ −0.032), nostril wings below.
    along = _smoothstep(0.012, -0.030, y) * (1 - _smoothstep(-0.033, -0.042, y))
    width = 0.0045 + 0.0045 * _smoothstep(0.0, -0.035, y)
    relief += 0.024 * along * np.exp(-0.5 * (x / width) ** 2)
    relief += 0.007 * _gauss(ax, y, 0.011, -0.037, 0.005, 0.004)
    # Brow ridge, cheeks, chin.
    relief += 0.005 * _gauss(ax, y, 0.030, 0.025, 0.022, 0.007)
    relief += 0.006 * _gauss(ax, y, 0.045, -0.030, 0.014, 0.016)
    relief += 0.008 * _gauss(x, y, 0, -0.095, 0.016, 0.010)
    # Lips and the mouth line.
    lip_w = np.exp(-0.5 * (x / 0.019) ** 4)
    relief += 0.006 * lip_w * _gauss(0, y, 0, -0.0555, 1, 0.0045)
    relief += 0.0065 * lip_w * _gauss(0, y, 0, -0.0715, 1, 0.0050)
    relief -= 0.003 * lip_w * _gauss(0, y, 0, MOUTH_Y, 1, 0.0016)
    # Eye sockets (almond-shaped) that the eyeballs sit in.
    relief -= _socket_depth(x, y)
    relief *= front
    # A layer of hair on the cranium.
    relief += 0.007 * _sigmoid(_hair_line(q) / 0.004) * (1 - _smoothstep(0.02, 0.07, z))
    relief += 0.004 * _sigmoid(_hair_line(q) / 0.004) * _smoothstep(0.02, 0.07, z) * 0.5
    return r, relief


SOCKET_DEPTH = 0.010


def _socket_depth(x, y):
    return SOCKET_DEPTH * _gauss(np.abs(x), y, EYE_X, EYE_Y, 0.0135, 0.0068)


# --------------------------------------------------------------------------------------------
# Expressions: smooth offset fields on the template
# --------------------------------------------------------------------------------------------


def _jaw_weight(p: np.ndarray) -> np.ndarray:
    """How much of the jaw's motion each vertex follows (0 above the mouth, 1 on the chin)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    # Sharp split at the mouth line between the lips, soft across the cheeks.
    soft = 0.0025 + 0.016 * _smoothstep(0.018, 0.034, np.abs(x))
    w = _sigmoid((MOUTH_Y - y) / soft)
    w *= _smoothstep(-0.045, 0.0, z)  # the back of the head stays
    w *= np.exp(-0.5 * (np.maximum(0.0, -0.105 - y) / 0.012) ** 2)  # fades into the throat
    w *= 1 - _smoothstep(0.055, 0.075, np.abs(x))
    return w


def _rotation_offset(p, w, pivot, angle):
    """Offset of rotating points p about the x axis through pivot by angle·w."""
    a = angle * w
    q = p - pivot
    y = q[:, 1] * np.cos(a) - q[:, 2] * np.sin(a)
    z = q[:, 1] * np.sin(a) + q[:, 2] * np.cos(a)
    out = np.zeros_like(p)
    out[:, 1] = y - q[:, 1]
    out[:, 2] = z - q[:, 2]
    return out


def _expression_deltas(p: np.ndarray, on_skin: np.ndarray) -> np.ndarray:
    """(16, V, 3) offsets for the names in EXPRESSION_NAMES, from template positions p (V, 3)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    front = _smoothstep(0.02, 0.06, z) * on_skin
    deltas = np.zeros((len(EXPRESSION_NAMES), *p.shape))
    k = {name: i for i, name in enumerate(EXPRESSION_NAMES)}
    jaw = _jaw_weight(p) * on_skin
    deltas[k["jawOpen"]] = _rotation_offset(p, jaw, np.array([0.0, -0.02, -0.015]), 0.26)
    deltas[k["jawLeft"], :, 0] = 0.008 * jaw
    lips = np.exp(-0.5 * (x / 0.022) ** 4) * _gauss(0, y, 0, MOUTH_Y, 1, 0.012) * front
    deltas[k["mouthPucker"], :, 0] = -0.4 * x * lips
    deltas[k["mouthPucker"], :, 2] = 0.008 * lips
    deltas[k["mouthFunnel"], :, 2] = 0.005 * lips
    deltas[k["mouthFunnel"], :, 1] = 0.004 * np.tanh((y - MOUTH_Y) / 0.004) * lips
    deltas[k["mouthFunnel"], :, 0] = -0.15 * x * lips
    for side, sign in (("L", 1.0), ("R", -1.0)):
        corner = _gauss(x, y, sign * 0.024, MOUTH_Y, 0.010, 0.010) * front
        cheek = _gauss(x, y, sign * 0.040, -0.035, 0.013, 0.013) * front
        deltas[k[f"mouthSmile_{side}"]] = (
            corner[:, None] * [sign * 0.005, 0.006, -0.002] + cheek[:, None] * [0, 0.003, 0.002]
        )
        deltas[k[f"mouthFrown_{side}"]] = corner[:, None] * [sign * 0.002, -0.005, 0.0]
        inner = _gauss(x, y, sign * 0.016, 0.030, 0.011, 0.010) * front
        deltas[k[f"browInnerUp_{side}"]] = inner[:, None] * [0, 0.006, 0.001]
        brow = _gauss(x, y, sign * 0.030, 0.028, 0.016, 0.009) * front
        deltas[k[f"browDown_{side}"]] = brow[:, None] * [-sign * 0.002, -0.005, 0.001]
        puff = _gauss(x, y, sign * 0.040, -0.052, 0.015, 0.014) * front
        normal_xz = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-12)
        deltas[k[f"cheekPuff_{side}"]] = 0.009 * puff[:, None] * normal_xz
        # Blink: the lid skin rises over the eyeball (radially out of the socket).
        eye = _gauss(x, y, sign * EYE_X, EYE_Y, 0.0135, 0.0068) * front
        deltas[k[f"eyeBlink_{side}"]] = (SOCKET_DEPTH + 0.006) * eye[:, None] * normal_xz
    return deltas


# --------------------------------------------------------------------------------------------
# Albedo
# --------------------------------------------------------------------------------------------


def wave_noise(p: np.ndarray, rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    """Smooth seeded noise with unit variance: a sum of n random plane waves of wavelength
    about ``scale`` metres."""
    omega = rng.normal(size=(n, 3)) * (2 * np.pi / scale)
    phase = rng.uniform(0, 2 * np.pi, size=n)
    return np.sqrt(2.0 / n) * np.cos(p @ omega.T + phase).sum(-1)


def _skin_albedo(p: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex colour of the skin surface and a lips flag."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    ax = np.abs(x)
    tone = rng.uniform(0.75, 1.0)
    skin = np.array([0.86, 0.63, 0.50]) * tone
    c = np.tile(skin, (len(p), 1))
    c *= (1 + 0.06 * wave_noise(p, rng, 48, 0.02) + 0.03 * wave_noise(p, rng, 48, 0.006))[:, None]
    front = _smoothstep(0.02, 0.06, z)
    blush = 0.35 * _gauss(ax, y, 0.045, -0.035, 0.012, 0.012) * front
    c = c * (1 - blush[:, None]) + blush[:, None] * np.array([0.85, 0.42, 0.40]) * tone
    shadow = 0.35 * _gauss(ax, y, EYE_X, EYE_Y + 0.004, 0.016, 0.009) * front
    c = c * (1 - shadow[:, None]) + shadow[:, None] * np.array([0.45, 0.30, 0.30]) * tone
    # Lips and the dark mouth line between them.
    lip_shape = np.exp(-0.5 * (x / 0.020) ** 4)
    lips = lip_shape * (np.abs(y - MOUTH_Y) < 0.0115) * front
    nostril = _gauss(ax, y, 0.0085, -0.039, 0.0025, 0.0018) * front
    c = c * (1 - 0.7 * nostril[:, None])
    lip_colour = np.array([0.70, 0.25, 0.28]) * (1 + 0.05 * wave_noise(p, rng, 16, 0.004))[:, None]
    c = np.where(lips[:, None] > 0.5, lip_colour, c)
    mouth = lip_shape * (np.abs(y - MOUTH_Y) < 0.0036) * front
    c = np.where(mouth[:, None] > 0.5, np.array([0.22, 0.05, 0.06]), c)
    # Eyebrows: dark arcs above the eyes.
    arc = 0.028 + 0.005 * (1 - ((ax - 0.033) / 0.02) ** 2)
    brow = (np.abs(y - arc) < 0.0035) & (ax > 0.013) & (ax < 0.052) & (z > 0.03)
    hair_colour = np.array([0.20, 0.12, 0.07]) * rng.uniform(0.6, 1.4)
    c = np.where(brow[:, None], hair_colour * 0.9, c)
    # Hair with strands (noise stretched along y).
    stretched = p * np.array([1.0, 0.15, 1.0])
    strands = 1 + 0.25 * wave_noise(stretched, rng, 64, 0.004)
    hair = _sigmoid(_hair_line(p) / 0.0015)
    c = c * (1 - hair[:, None]) + hair[:, None] * hair_colour * strands[:, None]
    return np.clip(c, 0, 1), (lips > 0.5) & (hair < 0.5)


def _eye_albedo(local: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sclera, iris and pupil on a unit eyeball (local directions, gaze = +z)."""
    angle = np.arccos(np.clip(local[:, 2], -1, 1))
    iris_colour = rng.choice(np.array([[0.25, 0.40, 0.65], [0.35, 0.22, 0.10],
                                       [0.30, 0.45, 0.25]]))
    c = np.tile([0.93, 0.91, 0.88], (len(local), 1))
    ring = 1 + 0.35 * np.cos(14 * np.arctan2(local[:, 1], local[:, 0]))
    c = np.where((angle < 0.46)[:, None], iris_colour * ring[:, None] * 0.9, c)
    c = np.where((angle < 0.19)[:, None], np.array([0.03, 0.03, 0.03]), c)
    return np.clip(c, 0, 1)


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices, dtype=np.float64), np.asarray(sphere.faces, dtype=np.int64)


def make_head(seed: int = 0, *, subdivisions: int = 5, eye_subdivisions: int = 3) -> HeadModel:
    """Build the procedural head (deterministic from ``seed``: skin tone, hair and iris colour,
    mottling; the shape is fixed).

    ``subdivisions`` of the skin icosphere (5: 20 480 triangles, vertex spacing ≈ 3.5 mm);
    ``eye_subdivisions`` of each eyeball (3: 1 280 triangles). The result has
    ≈ 23.7 k triangles with the two ears.

    >>> head = make_head(seed=1, subdivisions=3, eye_subdivisions=1)
    >>> head.triangles.shape, head.expression_deltas.shape[:2]
    ((2080, 3), (16, 1050))
    """
    rng = np.random.default_rng(seed)
    d, faces = _icosphere(subdivisions)
    r, relief = _skin_surface(d)
    skin_v = (r + relief)[:, None] * d
    template_base = r[:, None] * d  # positions without relief: the albedo's coordinates
    skin_albedo, lips = _skin_albedo(template_base, rng)
    skin_region = np.zeros(len(faces), dtype=np.int16)
    hair_v = _sigmoid(_hair_line(template_base) / 0.0015) > 0.5
    skin_region[hair_v[faces].sum(1) >= 2] = REGION_NAMES.index("hair")
    skin_region[lips[faces].sum(1) >= 2] = REGION_NAMES.index("lips")

    parts_v, parts_f, parts_c, parts_r, parts_skin = [skin_v], [faces], [skin_albedo], [
        skin_region], [np.ones(len(skin_v))]
    offset = len(skin_v)
    # Eyeballs: in the sockets, their front 2 mm in front of the undented skin.
    ed, ef = _icosphere(eye_subdivisions)
    for name, sign in (("eyeball_left", 1.0), ("eyeball_right", -1.0)):
        direction = np.array([[sign * EYE_X, EYE_Y, 0.09]])
        direction /= np.linalg.norm(direction)
        r0, rel0 = _skin_surface(direction)
        front_z = (r0 + rel0 + SOCKET_DEPTH)[0] * direction[0, 2]
        centre = np.array([sign * EYE_X, EYE_Y, front_z - EYE_RADIUS + 0.002])
        gaze = np.array([0.0, 0.0, 1.0])
        parts_v.append(centre + EYE_RADIUS * ed)
        parts_f.append(ef + offset)
        parts_c.append(_eye_albedo(ed @ np.eye(3) if gaze[2] == 1 else ed, rng))
        parts_r.append(np.full(len(ef), REGION_NAMES.index(name), dtype=np.int16))
        parts_skin.append(np.zeros(len(ed)))
        offset += len(ed)
    # Ears: flattened ellipsoids with a darker bowl on the outer side.
    ead, eaf = _icosphere(2)
    for name, sign in (("ear_left", 1.0), ("ear_right", -1.0)):
        local = ead * np.array([0.007, 0.030, 0.017])
        tilt = euler_rotation([0.0, -sign * 0.35, sign * 0.12])
        centre = np.array([sign * 0.073, -0.008, -0.012])
        parts_v.append(centre + local @ tilt.T)
        parts_f.append(eaf + offset)
        bowl = (sign * ead[:, 0] > 0.3) * np.exp(-0.5 * (ead[:, 1] / 0.6) ** 2)
        colour = np.array([0.84, 0.58, 0.48]) * (1 - 0.35 * bowl)[:, None]
        parts_c.append(colour * skin_albedo[:, :].mean(0) / np.array([0.84, 0.61, 0.49]))
        parts_r.append(np.full(len(eaf), REGION_NAMES.index(name), dtype=np.int16))
        parts_skin.append(np.zeros(len(ead)))
        offset += len(ead)

    vertices = np.concatenate(parts_v)
    on_skin = np.concatenate(parts_skin)
    base = vertices.copy()
    base[: len(skin_v)] = template_base
    deltas = _expression_deltas(base, on_skin)
    return HeadModel(
        vertices=vertices,
        triangles=np.concatenate(parts_f).astype(np.int64),
        expression_deltas=deltas,
        expression_names=EXPRESSION_NAMES,
        albedo=np.clip(np.concatenate(parts_c), 0, 1),
        triangle_region=np.concatenate(parts_r),
        region_names=REGION_NAMES,
    )
