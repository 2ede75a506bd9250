"""Scene sampling: one orchard scene per frame, in metres, in the camera optical frame (x right, y down, z forward).

A scene is a tree row seen from the side: a canopy slab centred on a plane at the frame's distance, holding
apples (spheres), leaves (oriented elliptic discs), a trunk and branches (chains of tapered cylinders with
spherical joints), over a ground plane, in front of a background row and the sky. Every random number comes from
`numpy.random.Generator(PCG64(SeedSequence([seed, frame_index])))`, so each frame is independent of the others
(runs can resume or be split) and the same (seed, index, settings) always gives the same scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from harvestcli.core.synth.config import SynthConfig

# Apple varieties (index into VARIETIES): base colour, second colour, display-space RGB in 0..1.
VARIETIES = ("red", "bicolour", "green")
LEAF_GREENS = np.array([
    [0.26, 0.44, 0.12], [0.33, 0.52, 0.16], [0.22, 0.38, 0.11], [0.40, 0.58, 0.20],
    [0.30, 0.47, 0.19], [0.45, 0.60, 0.24], [0.19, 0.32, 0.10],
])
BARK = np.array([[0.33, 0.24, 0.17], [0.42, 0.36, 0.30], [0.30, 0.26, 0.22], [0.45, 0.40, 0.34], [0.38, 0.27, 0.18]])

CLASS_BACKGROUND, CLASS_APPLE, CLASS_BRANCH = 0, 1, 2
LEAVES_PER_M2 = {"low": 450.0, "medium": 700.0, "high": 1000.0}
FRONT_LEAVES_PER_APPLE = {"low": 0.3, "medium": 1.0, "high": 2.2}


@dataclass
class Spheres:
    """Apples and branch joints. `apple` is the apple's index (0..), -1 for joints; `cls` the semantic class."""

    center: np.ndarray  # (N, 3)
    radius: np.ndarray  # (N,)
    cls: np.ndarray  # (N,) int
    color: np.ndarray  # (N, 3) base albedo
    color2: np.ndarray  # (N, 3) second colour (blush / streaks)
    variety: np.ndarray  # (N,) int, -1 for joints
    pole: np.ndarray  # (N, 3) unit stem axis
    blush_dir: np.ndarray  # (N, 3) unit
    texture: np.ndarray  # (N, 4, 4): per-sphere noise wave vectors (3) + phase (1)
    specular: np.ndarray  # (N,) strength


@dataclass
class Discs:
    """Leaves: ellipses with centre, unit normal, unit major axis, semi-axes a >= b."""

    center: np.ndarray
    normal: np.ndarray
    axis: np.ndarray
    a: np.ndarray
    b: np.ndarray
    color: np.ndarray


@dataclass
class Cones:
    """Tapered cylinders from `start` along unit `axis` for `length`, radius r0 → r1."""

    start: np.ndarray
    axis: np.ndarray
    length: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    cls: np.ndarray
    color: np.ndarray


@dataclass
class Scene:
    spheres: Spheres
    discs: Discs
    cones: Cones
    n_apples: int
    canopy_z: float
    ground_y: float  # the ground plane y = ground_y (camera height above ground)
    row_z: float  # the background row's plane
    row_top_y: float
    canopy_top_y: float
    sun: np.ndarray  # unit vector towards the sun
    sun_strength: float
    ambient: float
    exposure: float
    white_balance: np.ndarray
    sky_top: np.ndarray
    sky_bottom: np.ndarray
    grass: np.ndarray
    row_color: np.ndarray
    extra: dict = field(default_factory=dict)


def frame_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(index)])))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp_unit(n: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector perpendicular to each row of n."""
    r = rng.normal(size=n.shape)
    r = r - np.sum(r * n, axis=-1, keepdims=True) * n
    return _unit(r)


class _Builder:
    def __init__(self) -> None:
        keys = ("center", "radius", "cls", "color", "color2", "variety", "pole", "blush_dir", "texture", "specular")
        self.apples: dict[str, list] = {k: [] for k in keys}
        self.joints: dict[str, list] = {k: [] for k in keys}
        self.cone: dict[str, list] = {k: [] for k in ("start", "axis", "length", "r0", "r1", "cls", "color")}

    def add_sphere(self, *, joint: bool = False, **kw) -> None:
        target = self.joints if joint else self.apples
        for k, v in kw.items():
            target[k].append(v)

    def add_cone(self, *, p0: np.ndarray, p1: np.ndarray, r0: float, r1: float, cls: int, color: np.ndarray) -> None:
        d = p1 - p0
        length = float(np.linalg.norm(d))
        if length < 1e-4:
            return
        for k, v in (("start", p0), ("axis", d / length), ("length", length), ("r0", r0), ("r1", r1), ("cls", cls),
                     ("color", color)):
            self.cone[k].append(v)

    def add_joint(self, p: np.ndarray, r: float, color: np.ndarray) -> None:
        self.add_sphere(joint=True, center=p, radius=r, cls=CLASS_BRANCH, color=color, color2=color, variety=-1,
                        pole=np.array([0.0, -1.0, 0.0]), blush_dir=np.array([0.0, -1.0, 0.0]),
                        texture=np.zeros((4, 4)), specular=0.0)


def _branch_polyline(rng: np.random.Generator, *, start: np.ndarray, direction: np.ndarray, length: float,
                     seg: float, wiggle: float, droop: float) -> np.ndarray:
    n = max(2, int(np.ceil(length / seg)) + 1)
    pts = [start]
    d = _unit(direction)
    for _ in range(n - 1):
        d = _unit(d + rng.normal(scale=wiggle, size=3) + np.array([0.0, droop, 0.0]))
        pts.append(pts[-1] + d * (length / (n - 1)))
    return np.array(pts)


def sample_scene(config: SynthConfig, index: int) -> Scene:
    """The scene of frame `index`, from (config.seed, index) alone."""
    rng = frame_rng(config.seed, index)
    intr = config.intrinsics
    d = float(rng.uniform(*config.distance_m))
    half_w = d * (intr.width / 2.0) / intr.fx
    half_h = d * (intr.height / 2.0) / intr.fy
    ground_y = float(rng.uniform(0.7, 1.5))  # camera height above the ground
    canopy_top_y = ground_y - float(rng.uniform(1.9, 3.0))
    canopy_bottom_y = ground_y - float(rng.uniform(0.4, 0.7))
    margin = 1.25
    xlo, xhi = -half_w * margin - 0.1, half_w * margin + 0.1
    ylo, yhi = max(-half_h * margin - 0.1, canopy_top_y), min(half_h * margin + 0.1, canopy_bottom_y)
    if yhi - ylo < 0.1:
        ylo, yhi = -half_h, half_h
    area = (xhi - xlo) * (yhi - ylo)
    b = _Builder()

    # -- trunk and branches ------------------------------------------------------------------------------------
    branch_points: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (points, radii, axis dirs) per branch
    bark = BARK[rng.integers(len(BARK))] * rng.uniform(0.85, 1.15)

    def add_chain(pts: np.ndarray, r_start: float, r_end: float, color: np.ndarray, keep: bool) -> None:
        radii = np.linspace(r_start, r_end, len(pts))
        for i in range(len(pts) - 1):
            b.add_cone(p0=pts[i], p1=pts[i + 1], r0=float(radii[i]), r1=float(radii[i + 1]), cls=CLASS_BRANCH,
                       color=color)
        for i in range(1, len(pts)):
            b.add_joint(pts[i], float(radii[i]), color)
        if keep:
            dirs = _unit(np.diff(pts, axis=0))
            branch_points.append((pts[:-1] + 0.5 * np.diff(pts, axis=0), 0.5 * (radii[:-1] + radii[1:]), dirs))

    trunk_x = None
    if rng.random() < 0.8:
        trunk_x = float(rng.uniform(-half_w * 0.9, half_w * 0.9))
        tz = d + float(rng.uniform(0.04, 0.15))
        top = canopy_top_y - 0.2
        pts = _branch_polyline(rng, start=np.array([trunk_x, ground_y, tz]), direction=np.array([0.0, -1.0, 0.0]),
                               length=ground_y - top, seg=0.15, wiggle=0.03, droop=0.0)
        add_chain(pts, float(rng.uniform(0.035, 0.06)), float(rng.uniform(0.012, 0.02)), bark, keep=False)
        # a grey support pole beside some trunks (spindle orchards)
        if rng.random() < 0.35:
            px = trunk_x + float(rng.choice([-1, 1]) * rng.uniform(0.06, 0.12))
            pole = np.array([[px, ground_y, tz + 0.03], [px, canopy_top_y - 0.3, tz + 0.03]])
            grey = np.array([0.55, 0.53, 0.50]) * rng.uniform(0.8, 1.1)
            add_chain(pole, 0.012, 0.012, grey, keep=False)
    n_branches = int(np.clip(rng.poisson(2.5 + 3.0 * area), 2, 14))
    for _ in range(n_branches):
        side = float(rng.choice([-1.0, 1.0]))
        if trunk_x is not None and rng.random() < 0.7:
            start = np.array([trunk_x, rng.uniform(ylo, yhi), d + rng.uniform(0.0, 0.12)])
        else:
            start = np.array([-side * (half_w * margin + 0.1), rng.uniform(ylo, yhi), d + rng.uniform(-0.05, 0.15)])
        direction = np.array([side, rng.uniform(-0.45, 0.25), rng.uniform(-0.35, 0.2)])
        length = float(rng.uniform(0.35, 1.2)) * max(1.0, 1.2 * half_w)
        pts = _branch_polyline(rng, start=start, direction=direction, length=length, seg=0.07, wiggle=0.12,
                               droop=0.05)
        r0 = float(rng.uniform(0.008, 0.022))
        add_chain(pts, r0, 0.003, bark * rng.uniform(0.9, 1.1), keep=True)
        # twigs
        for _ in range(int(rng.integers(0, 4))):
            j = int(rng.integers(1, len(pts) - 1))
            tw = _branch_polyline(rng, start=pts[j], direction=_unit(rng.normal(size=3) + np.array([0, -0.3, -0.2])),
                                  length=float(rng.uniform(0.08, 0.25)), seg=0.05, wiggle=0.2, droop=0.02)
            add_chain(tw, max(0.003, r0 * 0.4), 0.0018, bark * rng.uniform(0.9, 1.2), keep=True)

    # -- apples ---------------------------------------------------------------------------------------------------
    weights = np.array([0.45, 0.35, 0.20])
    main_variety = int(rng.choice(3, p=weights))
    density = float(rng.uniform(18.0, 55.0))
    n_target = int(np.clip(rng.poisson(density * area), 2, 90))
    centers: list[np.ndarray] = []
    radii: list[float] = []

    placed_c = np.zeros((n_target + 1, 3))
    placed_r = np.zeros(n_target + 1)

    def fits(c: np.ndarray, r: float) -> bool:
        n = len(centers)
        if n == 0:
            return True
        return bool(np.all(np.linalg.norm(placed_c[:n] - c, axis=1) >= placed_r[:n] + r + 0.002))

    def place(c: np.ndarray, r: float) -> None:
        placed_c[len(centers)] = c
        placed_r[len(centers)] = r
        centers.append(c)
        radii.append(r)

    tries = 0
    while len(centers) < n_target and tries < n_target * 20:
        tries += 1
        r = float(rng.uniform(0.035, 0.050))
        if branch_points and rng.random() < 0.45:
            pts, rads, dirs = branch_points[int(rng.integers(len(branch_points)))]
            j = int(rng.integers(len(pts)))
            w = dirs[j]
            down = np.array([0.0, 1.0, 0.0]) + rng.normal(scale=0.5, size=3)
            off = down - np.dot(down, w) * w
            if np.linalg.norm(off) < 1e-3:
                continue
            c = pts[j] + _unit(off) * (rads[j] + r + 1e-4)  # touching the branch
        else:
            c = np.array([rng.uniform(xlo, xhi), rng.uniform(ylo, yhi), d + rng.uniform(-0.12, 0.12)])
        if c[2] - r < 0.12 or not fits(c, r):
            continue
        place(c, r)
    if not centers or (d < 0.6 and rng.random() < 0.7):  # a fruit near the middle of close-up views
        r = float(rng.uniform(0.035, 0.05))
        c = np.array([rng.uniform(-0.4, 0.4) * half_w, rng.uniform(-0.4, 0.4) * half_h, d - rng.uniform(0.0, 0.08)])
        if len(centers) <= n_target and fits(c, r):
            place(c, r)
    n_apples = len(centers)
    for c, r in zip(centers, radii):
        variety = main_variety if rng.random() < 0.8 else int(rng.choice(3, p=weights))
        if variety == 0:
            base = np.array([0.62, 0.07, 0.08]) * rng.uniform(0.75, 1.15) + rng.normal(scale=0.02, size=3)
            second = np.array([0.82, 0.45, 0.20]) * rng.uniform(0.8, 1.1)
        elif variety == 1:
            base = np.array([0.80, 0.72, 0.30]) * rng.uniform(0.85, 1.1) + rng.normal(scale=0.02, size=3)
            second = np.array([0.70, 0.10, 0.08]) * rng.uniform(0.8, 1.15)
        else:
            base = np.array([0.62, 0.76, 0.28]) * rng.uniform(0.85, 1.12) + rng.normal(scale=0.02, size=3)
            second = np.array([0.80, 0.78, 0.35]) * rng.uniform(0.9, 1.1)
        pole = _unit(np.array([0.0, -1.0, 0.0]) + rng.normal(scale=0.35, size=3))
        tex = np.zeros((4, 4))
        tex[:, :3] = rng.normal(size=(4, 3)) * np.array([[3.0], [6.0], [14.0], [28.0]])
        tex[:, 3] = rng.uniform(0, 2 * np.pi, size=4)
        b.add_sphere(center=c, radius=r, cls=CLASS_APPLE, color=np.clip(base, 0.02, 1), color2=np.clip(second, 0, 1),
                     variety=variety, pole=pole, blush_dir=_unit(rng.normal(size=3) + np.array([0, -0.5, -0.8])),
                     texture=tex, specular=float(rng.uniform(0.15, 0.45)))
    # stems: thin cones from the stem cavity upwards (background class: neither apple nor branch)
    for c, r, pole in zip(centers, radii, b.apples["pole"]):
        stem_color = np.array([0.35, 0.30, 0.15]) * rng.uniform(0.8, 1.2)
        b.add_cone(p0=c + pole * r * 0.8, p1=c + pole * (r + rng.uniform(0.012, 0.025)),
                   r0=float(rng.uniform(0.0015, 0.0025)), r1=0.0013, cls=CLASS_BACKGROUND, color=stem_color)

    # -- leaves ---------------------------------------------------------------------------------------------------
    level = config.occlusion
    n_leaves = int(np.clip(rng.poisson(LEAVES_PER_M2[level] * area), 20, 6000))
    # clumpy density: accept positions by a low-frequency field so the canopy has gaps
    kx, ky = rng.normal(scale=6.0, size=2), rng.normal(scale=6.0, size=2)
    ph = rng.uniform(0, 2 * np.pi, size=2)
    n_cand = n_leaves * 3
    cand = np.column_stack([rng.uniform(xlo, xhi, n_cand), rng.uniform(ylo - 0.05, yhi + 0.05, n_cand),
                            d + rng.normal(scale=0.09, size=n_cand)])
    field_v = 0.5 + 0.25 * (np.sin(cand[:, 0] * kx[0] + cand[:, 1] * ky[0] + ph[0])
                            + np.sin(cand[:, 0] * kx[1] + cand[:, 1] * ky[1] + ph[1]))
    keep = rng.random(n_cand) < field_v
    free = cand[keep][: int(n_leaves * 0.5)]
    along = []
    if branch_points:
        allp = np.concatenate([p for p, _, _ in branch_points])
        idx = rng.integers(len(allp), size=int(n_leaves * 0.5))
        along = allp[idx] + rng.normal(scale=0.05, size=(len(idx), 3))
    front = []
    for c, r in zip(centers, radii):
        k = rng.poisson(FRONT_LEAVES_PER_APPLE[level])
        for _ in range(k):
            off = rng.normal(scale=0.6 * r, size=2)
            z = c[2] - r - rng.uniform(0.005, 0.05)
            front.append(np.array([(c[0] + off[0]) * z / c[2], (c[1] + off[1]) * z / c[2], z]))
    parts = [free] + ([along] if len(along) else []) + ([np.array(front)] if front else [])
    lc = np.concatenate(parts, axis=0)
    lc = lc[lc[:, 2] > 0.1]
    m = len(lc)
    normal = _unit(rng.normal(size=(m, 3)) + np.array([0.0, -0.6, -0.9]))
    axis = _perp_unit(normal, rng)
    a = rng.uniform(0.028, 0.048, size=m)
    bb = a * rng.uniform(0.38, 0.55, size=m)
    greens = LEAF_GREENS[rng.integers(len(LEAF_GREENS), size=m)] * rng.uniform(0.8, 1.2, size=(m, 1))
    greens += rng.normal(scale=0.015, size=(m, 3))
    discs = Discs(center=lc, normal=normal, axis=axis, a=a, b=bb, color=np.clip(greens, 0.02, 1.0))

    # -- light and background -------------------------------------------------------------------------------------
    sun = _unit(np.array([rng.uniform(-1, 1), rng.uniform(-1.6, -0.4), rng.uniform(-1.0, 0.6)]))
    sph = {k: b.apples[k] + b.joints[k] for k in b.apples}  # apples first: sphere i < n_apples is apple i
    spheres = Spheres(
        center=np.array(sph["center"], dtype=float).reshape(-1, 3), radius=np.array(sph["radius"], dtype=float),
        cls=np.array(sph["cls"], dtype=np.int32), color=np.array(sph["color"], dtype=float).reshape(-1, 3),
        color2=np.array(sph["color2"], dtype=float).reshape(-1, 3), variety=np.array(sph["variety"], dtype=np.int32),
        pole=np.array(sph["pole"], dtype=float).reshape(-1, 3),
        blush_dir=np.array(sph["blush_dir"], dtype=float).reshape(-1, 3),
        texture=np.array(sph["texture"], dtype=float).reshape(-1, 4, 4), specular=np.array(sph["specular"], dtype=float),
    )
    cn = b.cone
    cones = Cones(
        start=np.array(cn["start"], dtype=float).reshape(-1, 3), axis=np.array(cn["axis"], dtype=float).reshape(-1, 3),
        length=np.array(cn["length"], dtype=float), r0=np.array(cn["r0"], dtype=float),
        r1=np.array(cn["r1"], dtype=float), cls=np.array(cn["cls"], dtype=np.int32),
        color=np.array(cn["color"], dtype=float).reshape(-1, 3),
    )
    scene = Scene(
        spheres=spheres, discs=discs, cones=cones, n_apples=n_apples, canopy_z=d, ground_y=ground_y,
        row_z=d + float(rng.uniform(2.6, 3.8)), row_top_y=ground_y - float(rng.uniform(2.2, 3.2)),
        canopy_top_y=canopy_top_y, sun=sun, sun_strength=float(rng.uniform(0.8, 1.15)),
        ambient=float(rng.uniform(0.45, 0.65)), exposure=float(rng.uniform(0.9, 1.35)),
        white_balance=rng.uniform(0.94, 1.06, size=3),
        sky_top=np.array([0.30, 0.55, 0.92]) * rng.uniform(0.85, 1.05),
        sky_bottom=np.array([0.70, 0.82, 0.95]) * rng.uniform(0.9, 1.05),
        grass=np.array([0.30, 0.42, 0.16]) * rng.uniform(0.8, 1.2),
        row_color=np.array([0.30, 0.44, 0.18]) * rng.uniform(0.8, 1.2),
        extra={"noise_seed": int(rng.integers(2**31)), "fx": intr.fx, "main_variety": main_variety},
    )
    if config.look == "bright":
        brighten(scene, np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(config.seed), int(index), 7]))))
    return scene


LIGHT_LEAF = np.array([0.56, 0.66, 0.36])
PINK_RED = np.array([0.80, 0.26, 0.36])
PALE_GREEN = np.array([0.74, 0.84, 0.46])


def brighten(scene: Scene, rng: np.random.Generator) -> None:
    """The "bright" look, applied to a sampled scene from its own random stream (the default scene's draws are
    unchanged): towards the real orchard tiles, which are high-key photos looking into sparse, sunlit canopies
    against the sky, with pink-red or pale green fruit, light yellow-green leaves and light bark.

    - sparser canopy: a random 65-95 % of the leaves kept; in 60 % of the frames the background row is low (its
      top 0.8-1.6 m above the ground) and hazy, so the sky shows behind the canopy;
    - light: exposure x1.05-1.3, ambient +0.08-0.2;
    - colours: leaves blended 20-60 % towards a light yellow-green, red fruit 30-80 % towards pink-red, green fruit
      30-70 % towards pale green, bark x1.2-1.5.
    """
    D, S, C = scene.discs, scene.spheres, scene.cones
    keep = rng.random(len(D.a)) < rng.uniform(0.65, 0.95)
    scene.discs = Discs(center=D.center[keep], normal=D.normal[keep], axis=D.axis[keep], a=D.a[keep], b=D.b[keep],
                        color=D.color[keep])
    w = rng.uniform(0.2, 0.6, size=(int(keep.sum()), 1))
    scene.discs.color = np.clip(scene.discs.color * (1 - w) + LIGHT_LEAF * w, 0.02, 1.0)
    if rng.random() < 0.6:  # a low, hazy background row: the sky above it, behind the canopy
        scene.row_top_y = scene.ground_y - float(rng.uniform(0.8, 1.6))
        scene.row_color = scene.row_color * 0.6 + np.array([0.62, 0.72, 0.58]) * 0.4
    scene.exposure *= float(rng.uniform(1.05, 1.3))
    scene.ambient += float(rng.uniform(0.08, 0.2))
    na = scene.n_apples
    var = S.variety[:na]
    t = rng.uniform(0.3, 0.8, size=(na, 1))
    red = var == 0
    S.color[:na][red] = S.color[:na][red] * (1 - t[red]) + PINK_RED * t[red]
    S.color2[:na][var == 1] = S.color2[:na][var == 1] * (1 - t[var == 1]) + PINK_RED * t[var == 1]
    g = var == 2
    tg = np.clip(t[g] - 0.1, 0.0, 1.0)
    S.color[:na][g] = S.color[:na][g] * (1 - tg) + PALE_GREEN * tg
    f = float(rng.uniform(1.2, 1.5))  # the same for cones and their joints: no seams
    bark = C.cls == CLASS_BRANCH
    C.color[bark] = np.clip(C.color[bark] * f, 0.0, 1.0)
    S.color[na:] = np.clip(S.color[na:] * f, 0.0, 1.0)
