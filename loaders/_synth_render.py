"""Ray casting and procedural shading of the synthetic forest (used by loaders/synthetic.py).

Everything here is a pure numpy function of the scene and a camera; nothing reads or writes
files. World coordinates are NED (x north, y east, z down) with the ground plane at z = 0,
so heights above the ground are negative z.

Rays are built so that their component along the camera's optical axis is exactly 1: the ray
parameter t of a hit *is* its planar z-depth, which is what keeps depth and pose exactly
consistent. Every texture is a function of the hit's world (or per-object) coordinates, never
of the pixel, so a surface point has the same colour in every frame (up to fog and the
distance-dependent fading of octaves finer than a pixel, both small between nearby frames).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from forestbench.core.conventions import C_NED2CV

#: Depth written for sky pixels (TartanAir stores ~1e4 there too).
SKY_RENDER_DEPTH_M = 1.0e4
KIND_SKY, KIND_GROUND, KIND_TRUNK, KIND_LEAF = 0, 1, 2, 3
#: Bark look per species: (name, ridge smoothstep edges (low, high), crack darkening, strength of
#: horizontal dark bands). Birch is mostly light with dark bands and marks; conifers have deep ridges.
BARK_SPECIES = (
    ("pine", (0.25, 0.75), 0.6, 0.0),
    ("spruce", (0.3, 0.8), 0.5, 0.0),
    ("birch", (0.05, 0.3), 0.9, 0.85),
)
#: Hits closer than this along a ray are ignored (the camera never gets that close to a surface).
T_MIN = 1e-3


# --------------------------------------------------------------------------------------------
# Procedural noise
# --------------------------------------------------------------------------------------------
class Noise:
    """Seeded lattice value noise (2D and 3D) and hashed cell patterns.

    Lattice period is 256 units per axis; at the coarsest frequencies used (~1/8 m) the
    pattern repeats only every ~2 km, far beyond any scene.
    """

    def __init__(self, rng: np.random.Generator):
        perm = rng.permutation(256)
        self._perm = np.concatenate([perm, perm]).astype(np.intp)
        self._vals = rng.random(256).astype(np.float32)
        self._salt = int(rng.integers(1, 2**30))

    def value2(self, p: np.ndarray) -> np.ndarray:
        """p (N, 2) -> (N,) float32 in [0, 1], C1-smooth in p."""
        fl = np.floor(p)
        f = (p - fl).astype(np.float32)
        i = fl.astype(np.int64) & 255
        u = f * f * (3.0 - 2.0 * f)
        P, V = self._perm, self._vals
        x0, y0 = i[:, 0], i[:, 1]
        x1, y1 = (x0 + 1) & 255, (y0 + 1) & 255
        a0, a1 = P[x0], P[x1]
        c00, c01 = V[P[a0 + y0]], V[P[a0 + y1]]
        c10, c11 = V[P[a1 + y0]], V[P[a1 + y1]]
        ux, uy = u[:, 0], u[:, 1]
        e0 = c00 + (c10 - c00) * ux
        e1 = c01 + (c11 - c01) * ux
        return e0 + (e1 - e0) * uy

    def value3(self, p: np.ndarray) -> np.ndarray:
        """p (N, 3) -> (N,) float32 in [0, 1], C1-smooth in p."""
        fl = np.floor(p)
        f = (p - fl).astype(np.float32)
        i = fl.astype(np.int64) & 255
        u = f * f * (3.0 - 2.0 * f)
        P, V = self._perm, self._vals
        x0, y0, z0 = i[:, 0], i[:, 1], i[:, 2]
        x1, y1, z1 = (x0 + 1) & 255, (y0 + 1) & 255, (z0 + 1) & 255
        a0, a1 = P[x0], P[x1]
        b00, b01, b10, b11 = P[a0 + y0], P[a0 + y1], P[a1 + y0], P[a1 + y1]
        ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]

        def zl(b):
            c0, c1 = V[P[b + z0]], V[P[b + z1]]
            return c0 + (c1 - c0) * uz

        e00, e01, e10, e11 = zl(b00), zl(b01), zl(b10), zl(b11)
        e0 = e00 + (e10 - e00) * ux
        e1 = e01 + (e11 - e01) * ux
        return e0 + (e1 - e0) * uy

    def fbm(self, p: np.ndarray, freqs, footprint: np.ndarray | None = None, gain: float = 0.5) -> np.ndarray:
        """Sum of octaves of value noise at spatial frequencies ``freqs`` (cycles per unit of p).

        p: (N, 2) or (N, 3); footprint: (N,) size of one pixel in units of p, or None; gain:
        amplitude ratio of successive octaves (higher is rougher). An
        octave finer than ~2 pixels fades to its mean (a cheap mip-map), which keeps far
        surfaces from sparkling between frames. Returns (N,) float32 in [0, 1], mean ~0.5; the
        sum is scaled so its spread matches one octave (std ~0.19) whatever the octave count.
        """
        fn = self.value2 if p.shape[1] == 2 else self.value3
        acc = np.zeros(len(p), np.float32)
        total = 0.0
        for o, fr in enumerate(freqs):
            w = gain**o
            total += w * w
            # A fixed, irrational-ish shift per octave decorrelates the octaves' lattices.
            if footprint is None:
                acc += w * (fn(p * fr + 17.137 * (o + 1)) - 0.5)
                continue
            fade = np.clip((0.5 - footprint * fr) * 4.0, 0.0, 1.0).astype(np.float32)
            # Fine octaves only reach near pixels: evaluate them there alone.
            sel = np.nonzero(fade > 0.0)[0]
            if len(sel) == len(p):
                acc += w * fade * (fn(p * fr + 17.137 * (o + 1)) - 0.5)
            elif len(sel):
                acc[sel] += w * fade[sel] * (fn(p[sel] * fr + 17.137 * (o + 1)) - 0.5)
        return np.clip(0.5 + acc / np.float32(np.sqrt(total)), 0.0, 1.0)

    def hash2(self, ix: np.ndarray, iy: np.ndarray, k: int) -> np.ndarray:
        """Integer cell coordinates (N,) -> (N,) float32 uniform in [0, 1), one stream per k."""
        h = (ix * 73856093) ^ (iy * 19349663) ^ (self._salt + k * 83492791)
        h = (h ^ (h >> 13)) * 1274126177
        h = h ^ (h >> 16)
        return ((h & 0xFFFFFF).astype(np.float32)) / np.float32(16777216.0)

    def cells(
        self,
        xy: np.ndarray,
        cell: float,
        density: float,
        size: tuple[float, float],
        elong: tuple[float, float],
        footprint: np.ndarray,
        salt: int,
    ):
        """Scattered elliptic blobs (leaves, twigs, stones), at most one per square cell.

        xy: (N, 2) metres; cell: cell size (m); density: probability a cell holds a blob;
        size: semi-major axis range as a fraction of the cell (<= 0.3 keeps blobs in their cell);
        elong: minor/major axis ratio range; footprint: (N,) pixel size in metres.
        Returns cover (N,) float32 in [0, 1] (soft, anti-aliased edge), pick (N,) float32 in
        [0, 1) (a per-blob random number, e.g. to choose a colour) and the normalised
        elliptic radius (N,) (0 at the centre, 1 on the edge) for shading across the blob.
        """
        n = len(xy)
        cover_all = np.zeros(n, np.float32)
        pick_all = np.zeros(n, np.float32)
        r_all = np.ones(n, np.float32)
        # Blobs fade out below ~1 px; beyond that distance there is nothing to evaluate.
        near = np.nonzero(footprint < size[1] * elong[1] * cell / 0.75)[0]
        if len(near) == 0:
            return cover_all, pick_all, r_all
        xy, footprint = xy[near], footprint[near]
        g = xy / cell
        ix = np.floor(g[:, 0]).astype(np.int64)
        iy = np.floor(g[:, 1]).astype(np.int64)
        present = self.hash2(ix, iy, salt) < density
        cxo = 0.3 + 0.4 * self.hash2(ix, iy, salt + 1)
        cyo = 0.3 + 0.4 * self.hash2(ix, iy, salt + 2)
        a = (size[0] + (size[1] - size[0]) * self.hash2(ix, iy, salt + 3)) * cell
        b = a * (elong[0] + (elong[1] - elong[0]) * self.hash2(ix, iy, salt + 4))
        ang = np.pi * self.hash2(ix, iy, salt + 5)
        pick = self.hash2(ix, iy, salt + 6)
        dx = (g[:, 0] - ix - cxo) * cell
        dy = (g[:, 1] - iy - cyo) * cell
        ca, sa = np.cos(ang), np.sin(ang)
        r = np.sqrt(((dx * ca + dy * sa) / a) ** 2 + ((-dx * sa + dy * ca) / b) ** 2)
        # Soft edge one pixel wide (in elliptic units), and fade blobs thinner than ~1.5 px.
        edge = np.maximum(footprint / b, 1e-3)
        cover = np.clip((1.0 - r) / edge, 0.0, 1.0) * np.clip(b / footprint - 0.75, 0.0, 1.0)
        cover_all[near] = np.where(present, cover, 0.0)
        pick_all[near] = pick
        r_all[near] = r
        return cover_all, pick_all, r_all


# --------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------
@dataclass
class Palette:
    """Per-sequence colours (linear RGB in [0, 1]) and lighting."""

    soil: np.ndarray  # (2, 3) dark and light soil
    moss: np.ndarray  # (3,) ground moss / grass patches
    litter: np.ndarray  # (K, 3) leaf-litter colours
    twig: np.ndarray  # (3,) twigs and stones
    bark: np.ndarray  # (S, 2, 3) dark and light bark of each species (see BARK_SPECIES)
    lichen: np.ndarray  # (3,) light spots on bark
    sky: np.ndarray  # (2, 3) horizon and zenith
    fog: np.ndarray  # (3,) colour far surfaces fade to (the horizon sky colour: no seam)
    sun: np.ndarray  # (3,) unit vector towards the sun (world NED)
    ambient: float  # light from the sky hemisphere
    sun_strength: float  # direct light scale
    tint: np.ndarray  # (3,) per-sequence white balance
    fog_dist_m: float  # distance at which fog reaches 1 - 1/e

    def __post_init__(self):
        # Colour maths runs in float32 (half the memory traffic of float64, ample precision).
        for name in ("soil", "moss", "litter", "twig", "bark", "lichen", "sky", "fog", "tint"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float32))
        self.sun = np.asarray(self.sun, dtype=np.float64)


@dataclass
class Scene:
    """The static forest: leaning trunks (capped cylinders) and foliage ellipsoids over a ground plane."""

    trunk_base: np.ndarray  # (N, 3) axis point at s = 0 (slightly below the ground)
    trunk_axis: np.ndarray  # (N, 3) unit axis, pointing up (negative z)
    trunk_len: np.ndarray  # (N,) axis length (m)
    trunk_radius: np.ndarray  # (N,) radius (m)
    trunk_tone: np.ndarray  # (N,) per-tree brightness factor
    trunk_species: np.ndarray  # (N,) int index into BARK_SPECIES / palette.bark
    ell_center: np.ndarray  # (M, 3) foliage ellipsoid centres
    ell_radii: np.ndarray  # (M, 3) semi-axes along world x, y, z
    ell_colour: np.ndarray  # (M, 3) base colour of each blob
    palette: Palette
    noise: Noise
    #: Difficulty knobs (all absent by default, see loaders/synthetic.py PRESETS): "cloud_shadow"
    #: (darkening), "cloud_velocity" (2,) and "cloud_offset" (2,) m; "haze_dist_m"; "wind_m";
    #: "ground_texture" (contrast in [0, 1]); "same_bark" (every trunk gets one bark pattern).
    extra: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Cameras and rays
# --------------------------------------------------------------------------------------------
def pixel_rays(T_c2w_ned: np.ndarray, K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """World ray directions (N, 3) through pixels uv (N, 2), with unit optical-axis component.

    The camera pose is camera-to-world in NED body axes (x forward, y right, z down), so the
    OpenCV ray (x', y', 1) is (1, x', y') in the body frame.
    """
    xn = (uv[:, 0] - K[0, 2]) / K[0, 0]
    yn = (uv[:, 1] - K[1, 2]) / K[1, 1]
    d_body = np.stack([np.ones_like(xn), xn, yn], axis=1)
    return d_body @ T_c2w_ned[:3, :3].T


def world_to_cv(T_c2w_ned: np.ndarray, X_w: np.ndarray) -> np.ndarray:
    """World points (..., 3) into OpenCV camera coordinates (x right, y down, z forward)."""
    R = T_c2w_ned[:3, :3]
    X_body = (X_w - T_c2w_ned[:3, 3]) @ R
    return X_body @ C_NED2CV.T


def _frustum_planes(K: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    """(4, 3) unit inward normals of the side planes through the camera centre (OpenCV axes)."""
    w, h = wh
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n = np.array([[fx, 0, cx + 0.5], [-fx, 0, w - 0.5 - cx], [0, fy, cy + 0.5], [0, -fy, h - 0.5 - cy]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def sphere_bboxes(Xc: np.ndarray, rad: np.ndarray, K: np.ndarray, wh: tuple[int, int]):
    """Conservative image boxes of spheres (centres Xc (..., 3) in OpenCV axes, radii (...)).

    Returns (box (..., 4) float [u0, u1, v0, v1], state (...) int8) with state 0 = outside the
    view, 1 = box valid, 2 = the sphere reaches behind the camera (use the whole image).
    """
    X, Y, Z = Xc[..., 0], Xc[..., 1], Xc[..., 2]
    planes = _frustum_planes(K, wh)
    dist = Xc @ planes.T  # (..., 4)
    outside = (dist < -rad[..., None]).any(axis=-1) | (Z < -rad)
    front = Z > rad * 1.0001 + 1e-6
    state = np.where(outside, 0, np.where(front, 1, 2)).astype(np.int8)
    with np.errstate(invalid="ignore", divide="ignore"):
        den = Z * Z - rad * rad
        sx = rad * np.sqrt(np.maximum(X * X + Z * Z - rad * rad, 0.0))
        sy = rad * np.sqrt(np.maximum(Y * Y + Z * Z - rad * rad, 0.0))
        u0 = K[0, 0] * (X * Z - sx) / den + K[0, 2]
        u1 = K[0, 0] * (X * Z + sx) / den + K[0, 2]
        v0 = K[1, 1] * (Y * Z - sy) / den + K[1, 2]
        v1 = K[1, 1] * (Y * Z + sy) / den + K[1, 2]
    box = np.stack([u0, u1, v0, v1], axis=-1)
    return box, state


def _trunk_bboxes(scene: Scene, T_c2w_ned, K, wh):
    """Per trunk image box (N, 4) and state (N,), from spheres swept along the axis (<= 1 m apart)."""
    n = len(scene.trunk_len)
    if n == 0:
        return np.zeros((0, 4)), np.zeros(0, np.int8)
    ns = int(np.ceil(scene.trunk_len.max() / 1.0)) + 1
    frac = np.linspace(0.0, 1.0, ns)
    along = frac[None, :, None] * scene.trunk_len[:, None, None]
    pts = scene.trunk_base[:, None, :] + along * scene.trunk_axis[:, None, :]
    spacing = scene.trunk_len / (ns - 1)
    rad = np.broadcast_to((scene.trunk_radius + 0.5 * spacing + 1e-3)[:, None], (n, ns))
    box, state = sphere_bboxes(world_to_cv(T_c2w_ned, pts), rad, K, wh)
    return _merge_boxes(box, state)


def _merge_boxes(box, state):
    """Union over the last-but-one axis of sphere boxes: (N, S, 4), (N, S) -> (N, 4), (N,)."""
    valid = (state == 1)[..., None]
    lo = np.where(valid, box, np.inf)
    hi = np.where(valid, box, -np.inf)
    out = np.stack([lo[..., 0].min(1), hi[..., 1].max(1), lo[..., 2].min(1), hi[..., 3].max(1)], axis=1)
    valid = valid[..., 0]
    st = np.where((state == 2).any(1), 2, np.where(valid.any(1), 1, 0)).astype(np.int8)
    return out, st


# --------------------------------------------------------------------------------------------
# Ray-primitive intersections (one primitive, many rays)
# --------------------------------------------------------------------------------------------
def ray_cylinder(
    o: np.ndarray, d: np.ndarray, base: np.ndarray, axis: np.ndarray, length: float, radius: float
) -> np.ndarray:
    """Nearest t > T_MIN where o + t d (d: (N, 3)) hits the outside of a finite cylinder, else inf."""
    w = o - base
    wa = w @ axis
    da = d @ axis
    wp = w - wa * axis
    dp = d - da[:, None] * axis
    A = np.einsum("ij,ij->i", dp, dp)
    B = 2.0 * (dp @ wp)
    C = wp @ wp - radius * radius
    disc = B * B - 4.0 * A * C
    t = np.full(len(d), np.inf)
    ok = (disc >= 0.0) & (A > 1e-12)
    tt = (-B[ok] - np.sqrt(disc[ok])) / (2.0 * A[ok])
    s = wa + tt * da[ok]
    good = (tt > T_MIN) & (s >= 0.0) & (s <= length)
    idx = np.nonzero(ok)[0][good]
    t[idx] = tt[good]
    return t


def ray_ellipsoid(o: np.ndarray, d: np.ndarray, center: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Nearest t > T_MIN where o + t d hits an axis-aligned ellipsoid from outside, else inf."""
    oc = (o - center) / radii
    dd = d / radii
    A = np.einsum("ij,ij->i", dd, dd)
    B = 2.0 * (dd @ oc)
    C = oc @ oc - 1.0
    disc = B * B - 4.0 * A * C
    t = np.full(len(d), np.inf)
    ok = disc >= 0.0
    tt = (-B[ok] - np.sqrt(disc[ok])) / (2.0 * A[ok])
    good = tt > T_MIN
    idx = np.nonzero(ok)[0][good]
    t[idx] = tt[good]
    return t


# --------------------------------------------------------------------------------------------
# Casting
# --------------------------------------------------------------------------------------------
class _Pixels:
    """Picks the rays inside an image box: a dense grid (slices) or scattered sub-pixel points."""

    def __init__(self, uv: np.ndarray, grid_wh: tuple[int, int] | None):
        self.uv = uv
        self.grid_wh = grid_wh

    def select(self, box, state) -> np.ndarray | None:
        if self.grid_wh is None:
            if state == 2:
                return np.arange(len(self.uv))
            u, v = self.uv[:, 0], self.uv[:, 1]
            sel = np.nonzero((u >= box[0] - 1) & (u <= box[1] + 1) & (v >= box[2] - 1) & (v <= box[3] + 1))[0]
            return sel if len(sel) else None
        w, h = self.grid_wh
        if state == 2:
            return np.arange(w * h)
        x0, x1 = max(int(np.floor(box[0])), 0), min(int(np.ceil(box[1])), w - 1)
        y0, y1 = max(int(np.floor(box[2])), 0), min(int(np.ceil(box[3])), h - 1)
        if x1 < x0 or y1 < y0:
            return None
        return (np.arange(y0, y1 + 1)[:, None] * w + np.arange(x0, x1 + 1)[None, :]).ravel()


def cast(scene: Scene, T_c2w_ned: np.ndarray, K: np.ndarray, wh: tuple[int, int], uv: np.ndarray, grid: bool):
    """Cast rays through pixels uv (N, 2) of a camera.

    Returns (dirs (N,3), t (N,), kind (N,) int8, idx (N,) int32). t is the planar depth of the
    nearest static hit (inf for sky). With ``grid`` the rays are the full W x H pixel grid in
    row-major order, which lets the per-object boxes be slices.
    """
    o = T_c2w_ned[:3, 3].astype(np.float64)
    d = pixel_rays(T_c2w_ned, K, uv)
    n = len(d)
    t = np.full(n, np.inf)
    kind = np.zeros(n, np.int8)
    idx = np.full(n, -1, np.int32)
    # Ground plane z = 0; the camera is above it (o_z < 0) so only downward rays hit.
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -o[2] / d[:, 2]
    hit = (d[:, 2] > 1e-12) & (tg > T_MIN)
    t[hit] = tg[hit]
    kind[hit] = KIND_GROUND
    px = _Pixels(uv, wh if grid else None)

    def update(sel, tj, k, j):
        closer = tj < t[sel]
        if closer.any():
            s = sel[closer]
            t[s] = tj[closer]
            kind[s] = k
            idx[s] = j

    boxes, states = _trunk_bboxes(scene, T_c2w_ned, K, wh)
    for j in np.nonzero(states)[0]:
        sel = px.select(boxes[j], states[j])
        if sel is not None:
            tj = ray_cylinder(
                o, d[sel], scene.trunk_base[j], scene.trunk_axis[j], scene.trunk_len[j], scene.trunk_radius[j]
            )
            update(sel, tj, KIND_TRUNK, j)
    if len(scene.ell_center):
        eb, es = sphere_bboxes(
            world_to_cv(T_c2w_ned, scene.ell_center), scene.ell_radii.max(1) * 1.0001 + 1e-3, K, wh
        )
        for j in np.nonzero(es)[0]:
            sel = px.select(eb[j], es[j])
            if sel is not None:
                tj = ray_ellipsoid(o, d[sel], scene.ell_center[j], scene.ell_radii[j])
                update(sel, tj, KIND_LEAF, j)
    return d, t, kind, idx


# --------------------------------------------------------------------------------------------
# Shading
# --------------------------------------------------------------------------------------------
def _lerp(a, b, w):
    return a + (b - a) * w[:, None]


def _smoothstep(e0, e1, x):
    x = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def shade(
    scene: Scene,
    o: np.ndarray,
    d: np.ndarray,
    t: np.ndarray,
    kind: np.ndarray,
    idx: np.ndarray,
    f_px: float,
    frame: int = 0,
) -> np.ndarray:
    """Linear RGB (N, 3) float32 of the hits returned by :func:`cast`. f_px: focal length in pixels.

    ``frame`` (the frame index) drives the time-dependent knobs of ``scene.extra`` (wind, cloud
    shadows); without them the result does not depend on it.
    """
    pal, ex = scene.palette, scene.extra
    rgb = np.zeros((len(d), 3), np.float32)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    for k, fn in ((KIND_GROUND, _shade_ground), (KIND_TRUNK, _shade_trunk), (KIND_LEAF, _shade_leaf)):
        sel = np.nonzero(kind == k)[0]
        if len(sel) == 0:
            continue
        P = o + t[sel, None] * d[sel]
        # Metres covered by one pixel at the hit, before the incidence-angle stretch.
        fp = (t[sel] * np.linalg.norm(d[sel], axis=1) / f_px).astype(np.float32)
        col = (
            fn(scene, P, dn[sel], fp, idx[sel], frame)
            if k == KIND_LEAF
            else fn(scene, P, dn[sel], fp, idx[sel])
        )
        if "cloud_shadow" in ex:
            col = col * cloud_light(scene, P, frame)[:, None]
        rng = np.linalg.norm(P - o, axis=1)
        fog = (1.0 - np.exp(-((rng / pal.fog_dist_m) ** 2))).astype(np.float32)
        if "haze_dist_m" in ex:
            # Exponential haze on top of the far fog: it also flattens contrast at mid range.
            fog = 1.0 - (1.0 - fog) * np.exp(-rng / ex["haze_dist_m"]).astype(np.float32)
        rgb[sel] = _lerp(col, pal.fog.astype(np.float32), fog)
    sel = np.nonzero(kind == KIND_SKY)[0]
    if len(sel):
        rgb[sel] = _shade_sky(scene, dn[sel])
    return np.clip(rgb * pal.tint.astype(np.float32), 0.0, 1.0)


def cloud_light(scene: Scene, P: np.ndarray, frame: int) -> np.ndarray:
    """Light factor (N,) float32 in [1 - cloud_shadow, 1] of drifting cloud shadows at points P (N, 3).

    The shadow pattern lies on the ground, cast along the sun direction (so a trunk and the
    ground under the same cloud agree) and drifts by cloud_velocity per frame.
    """
    ex, sun = scene.extra, scene.palette.sun
    q = P[:, :2] - P[:, 2:3] * (sun[:2] / sun[2])
    q = q - ex["cloud_velocity"] * float(frame) + ex["cloud_offset"]
    cover = _smoothstep(0.42, 0.58, scene.noise.fbm(q * 0.05 + 600.0, (1.0, 2.0, 4.0), None))
    return (1.0 - ex["cloud_shadow"] * cover).astype(np.float32)


def _contrast(x: np.ndarray, g: float) -> np.ndarray:
    """Pull a [0, 1] texture value x towards 0.5 by the factor g (1: unchanged)."""
    return (0.5 + (x - 0.5) * np.float32(g)).astype(np.float32)


def _lambert(pal: Palette, n: np.ndarray, wrap: float = 0.0) -> np.ndarray:
    ndl = (n @ pal.sun + wrap) / (1.0 + wrap)
    return (pal.ambient + pal.sun_strength * np.clip(ndl, 0.0, None)).astype(np.float32)


def _shade_ground(scene: Scene, P, dn, fp, idx):
    pal, nz = scene.palette, scene.noise
    xy = P[:, :2]
    # Grazing rays stretch the footprint along the ground.
    fp = fp / np.maximum(np.abs(dn[:, 2]), 0.12).astype(np.float32)
    base = nz.fbm(xy, (0.35, 1.1, 3.3, 9.0, 23.0, 55.0), fp, gain=0.75)
    g = scene.extra.get("ground_texture", 1.0)
    if g != 1.0:
        base = _contrast(base, g)
    col = _lerp(np.broadcast_to(pal.soil[0], (len(P), 3)), pal.soil[1], base)
    patches = _smoothstep(0.66, 0.74, nz.fbm(xy + 311.0, (0.12, 0.4, 1.3, 4.0), fp, gain=0.6))
    if g != 1.0:
        patches = patches * np.float32(g)
    # Moss and grass get their own fine, high-contrast texture (tufts), only where there is moss.
    tufts = np.full(len(P), 0.5, np.float32)
    mossy = np.nonzero(patches > 0.0)[0]
    if len(mossy):
        tufts[mossy] = nz.fbm(xy[mossy] + 53.0, (6.0, 15.0, 37.0, 80.0), fp[mossy], gain=0.85)
    if g != 1.0:
        tufts = _contrast(tufts, g)
    col = _lerp(col, pal.moss * (0.2 + 1.6 * tufts[:, None]) * (0.6 + 0.8 * base[:, None]), patches * 0.85)
    for salt, cell, dens, size, elong, colour in (
        (10, 0.42, 0.7, (0.18, 0.3), (0.35, 0.8), None),  # leaves
        (20, 0.23, 0.6, (0.15, 0.3), (0.4, 0.9), None),  # small leaves / needle clumps
        (50, 0.12, 0.5, (0.15, 0.3), (0.3, 0.7), None),  # fine debris
        (30, 0.9, 0.22, (0.22, 0.3), (0.05, 0.12), "twig"),  # twigs
        (40, 0.16, 0.18, (0.15, 0.28), (0.7, 1.0), "stone"),
    ):
        cover, pick, r = nz.cells(xy, cell, dens, size, elong, fp, salt)
        if colour is None:
            k = np.minimum((pick * len(pal.litter)).astype(np.int64), len(pal.litter) - 1)
            c = pal.litter[k] * (0.75 + 0.5 * pick[:, None])
        elif colour == "twig":
            c = np.broadcast_to(pal.twig * 0.6, (len(P), 3)) * (0.8 + 0.4 * pick[:, None])
        else:
            c = np.broadcast_to(pal.twig * 1.5, (len(P), 3)) * (0.7 + 0.5 * pick[:, None])
        # A darker rim makes each blob a strong, localisable corner for detectors.
        c = c * (1.0 - 0.35 * (r[:, None] ** 4))
        if g != 1.0:
            cover = cover * np.float32(g)
        col = _lerp(col, c, cover * (1.0 - 0.3 * patches))
    grain = nz.fbm(xy + 7.0, (40.0, 90.0), fp, gain=0.8)
    if g != 1.0:
        grain = _contrast(grain, g)
    col = col * (0.7 + 0.6 * grain)[:, None]
    # Dappled light under the canopy, fixed on the ground like the shadows it imitates.
    dapple = 0.62 + 0.55 * _smoothstep(0.3, 0.7, nz.fbm(xy * 0.8 + 97.0, (0.25, 0.7), None))
    if g != 1.0:
        dapple = 0.895 + (dapple - 0.895) * np.float32(g)  # around its mean
    n = np.broadcast_to(np.array([0.0, 0.0, -1.0]), P.shape)
    return col * (_lambert(pal, n) * dapple)[:, None]


def _shade_trunk(scene: Scene, P, dn, fp, idx):
    pal, nz = scene.palette, scene.noise
    base = scene.trunk_base[idx]
    a = scene.trunk_axis[idx]
    r = scene.trunk_radius[idx]
    w = P - base
    s = np.einsum("ij,ij->i", w, a)
    radial = w - s[:, None] * a
    n = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    # A per-trunk basis across the axis gives bark coordinates fixed to the tree.
    e1 = np.cross(a, np.array([1.0, 0.0, 0.0]))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(a, e1)
    cx = np.einsum("ij,ij->i", n, e1) * r
    cy = np.einsum("ij,ij->i", n, e2) * r
    # A per-tree texture offset, unless every tree is to look the same (repetitive trunks).
    off = (0.0 * idx if scene.extra.get("same_bark") else idx).astype(np.float64)[:, None] * np.array(
        [13.7, 7.1, 29.3]
    )
    inc = np.maximum(np.abs(np.einsum("ij,ij->i", n, dn)), 0.15).astype(np.float32)
    fpe = fp / inc
    # Ridges: fine across the trunk, stretched along it.
    q = np.stack([cx * 14.0, cy * 14.0, s * 1.4], axis=1) + off
    ridges = nz.fbm(q, (1.0, 2.0, 4.0, 8.0), fpe * 14.0, gain=0.7)
    sp = scene.trunk_species[idx]
    edges = np.array([b[1] for b in BARK_SPECIES], np.float32)[sp]
    crack_k = np.array([b[2] for b in BARK_SPECIES], np.float32)[sp]
    band_k = np.array([b[3] for b in BARK_SPECIES], np.float32)[sp]
    col = _lerp(pal.bark[sp, 0], pal.bark[sp, 1], _smoothstep(edges[:, 0], edges[:, 1], ridges))
    cracks = nz.fbm(
        np.stack([cx * 30.0, cy * 30.0, s * 3.0], axis=1) + off + 50.0, (1.0, 2.0, 4.0), fpe * 30.0
    )
    col = col * (1.0 - crack_k * _smoothstep(0.6, 0.75, cracks))[:, None]
    if band_k.any():
        # Lenticel-like bands: short across the axis, thin along it.
        bands = nz.fbm(np.stack([cx * 4.0, cy * 4.0, s * 16.0], axis=1) + off + 90.0, (1.0, 2.0), fpe * 16.0)
        col = col * (1.0 - band_k * _smoothstep(0.62, 0.7, bands))[:, None]
    q3 = np.stack([cx, cy, s], axis=1) + off
    spots = nz.fbm(q3 * 9.0 + 5.0, (1.0, 2.0, 4.0), fpe * 9.0, gain=0.6)
    col = _lerp(col, pal.lichen, 0.8 * _smoothstep(0.74, 0.8, spots))
    moss = nz.fbm(q3 * 1.3 + 11.0, (1.0, 2.0, 4.0), fpe * 1.3) * np.exp(-np.maximum(s - 0.3, 0.0) / 2.5)
    col = _lerp(col, pal.moss, 0.9 * _smoothstep(0.5, 0.6, moss))
    col = col * scene.trunk_tone[idx][:, None]
    # Contact shadow where the trunk meets the ground (s starts below ground level).
    height = -P[:, 2]
    ao = 0.55 + 0.45 * np.clip(height / 0.6, 0.0, 1.0)
    return col * (_lambert(pal, n) * ao)[:, None]


def _shade_leaf(scene: Scene, P, dn, fp, idx, frame: int = 0):
    pal, nz = scene.palette, scene.noise
    c = scene.ell_center[idx]
    rr = scene.ell_radii[idx]
    n = (P - c) / (rr * rr)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    inc = np.maximum(np.abs(np.einsum("ij,ij->i", n, dn)), 0.2).astype(np.float32)
    fpe = fp / inc
    Pt = _wind(scene, P, frame) if "wind_m" in scene.extra else P
    clumps = nz.fbm(Pt * 1.6 + 3.0, (1.0, 2.0, 4.0, 8.0), fpe * 1.6, gain=0.65)
    leaves = nz.fbm(Pt * 10.0 + 71.0, (1.0, 2.0, 4.0), fpe * 10.0, gain=0.75)
    v = 0.5 * clumps + 0.5 * leaves
    col = scene.ell_colour[idx] * (0.2 + 1.6 * v)[:, None]
    # Small dark gaps between leaves, fewer large ones between clumps; a few sunlit leaf tips.
    holes = 0.5 * _smoothstep(0.3, 0.22, clumps) + _smoothstep(0.38, 0.28, leaves)
    col = col * (1.0 + 0.5 * _smoothstep(0.66, 0.74, leaves))[:, None]
    col = col * (1.0 - 0.85 * np.clip(holes, 0.0, 1.0))[:, None]
    # Wrapped diffuse: light scatters through foliage, so the shadow side is not black.
    return col * _lambert(pal, n, wrap=0.6)[:, None]


def _wind(scene: Scene, P: np.ndarray, frame: int) -> np.ndarray:
    """Foliage texture coordinates (N, 3) swayed by wind: the leaves move, the ellipsoid (and depth) do not.

    Each part of a crown sways horizontally by up to wind_m with its own phase (a smooth
    function of position, so neighbouring leaves move together).
    """
    amp, nz = scene.extra["wind_m"], scene.noise
    ph = 2.0 * np.pi * nz.value3(P * 0.7 + 900.0)
    t = float(frame)
    sway = np.stack([np.sin(1.3 * t + ph), np.cos(1.1 * t + 1.7 * ph), np.zeros_like(ph)], axis=1)
    return P + amp * sway


def _shade_sky(scene: Scene, dn):
    pal, nz = scene.palette, scene.noise
    up = np.clip(-dn[:, 2], 0.0, 1.0)
    col = _lerp(np.broadcast_to(pal.sky[0], (len(dn), 3)), pal.sky[1], (up**0.6).astype(np.float32))
    # Clouds depend on the direction only (they are at infinity, like the 1e4 m sky depth).
    q = dn[:, :2] / (up[:, None] + 0.15)
    clouds = _smoothstep(0.5, 0.85, nz.fbm(q * 1.5 + 400.0, (1.0, 2.0, 4.0), None))
    # Clouds thin out towards the horizon, where the far forest fades into the same haze.
    clouds = clouds * _smoothstep(0.05, 0.35, up)
    col = _lerp(col, np.array([0.95, 0.95, 0.97], np.float32), 0.8 * clouds)
    glow = np.clip(dn @ pal.sun, 0.0, 1.0) ** 48
    return (col + 0.6 * glow[:, None]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Whole images
# --------------------------------------------------------------------------------------------
def pixel_grid(wh: tuple[int, int]) -> np.ndarray:
    """(H*W, 2) float64 pixel centres (u, v), row-major, origin at the centre of the top-left pixel."""
    w, h = wh
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def render_static(scene: Scene, T_c2w_ned: np.ndarray, K: np.ndarray, wh: tuple[int, int], frame: int = 0):
    """Render the static scene: linear RGB (H, W, 3) float32 and planar depth (H, W) float32 (sky 1e4).

    ``frame`` only matters with time-dependent knobs (wind, cloud shadows), see :func:`shade`.
    """
    w, h = wh
    uv = pixel_grid(wh)
    d, t, kind, idx = cast(scene, T_c2w_ned, K, wh, uv, grid=True)
    rgb = shade(scene, T_c2w_ned[:3, 3], d, t, kind, idx, float(K[0, 0]), frame)
    depth = np.where(np.isfinite(t), t, SKY_RENDER_DEPTH_M).astype(np.float32)
    return rgb.reshape(h, w, 3), depth.reshape(h, w)


def depth_at(
    scene: Scene, T_c2w_ned: np.ndarray, K: np.ndarray, wh: tuple[int, int], uv: np.ndarray
) -> np.ndarray:
    """Exact planar depth (N,) float64 of the static scene along rays through sub-pixel points uv (N, 2).

    inf where the ray sees the sky. Used to check consistency at non-integer reprojections.
    """
    _, t, _, _ = cast(scene, T_c2w_ned, K, wh, np.asarray(uv, np.float64), grid=False)
    return t
