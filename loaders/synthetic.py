"""Synthetic forest generator: procedurally rendered trajectories in the TartanAir v1 layout.

``generate(out_root, sequences=1, frames=30, seed=0, ...)`` writes, per sequence::

    OUT/ENV/Easy/P000/            (Hard/ with dynamic=True)
        image_left/000000_left.png        RGB, 8 bit
        depth_left/000000_left_depth.npy  float32 (H, W) planar z-depth, metres; sky 1e4
        pose_left.txt                     tx ty tz qx qy qz qw, camera-to-world, NED
        image_right/, depth_right/, pose_right.txt   (stereo=True: 0.25 m to the right)
        dynamic_mask/000000_left_mask.png            (dynamic=True: 255 where a leaf covers)
        synth.json                        the generator arguments and K (provenance)

The scene is a ground plane with leaf litter, leaning textured trunks, foliage ellipsoids
(canopies and bushes) and a sky, lit by a per-sequence sun; the camera flies a smooth path
through it that keeps clear of every trunk and bush. Images are ray cast with numpy
(loaders/_synth_render.py), so the written depth and poses are exactly consistent: a static
point reprojects between frames to well under 0.1 px. Falling leaves (dynamic=True) are drawn
into the images only, never into the depth, like moving foliage in real data.

The same arguments always give the same bytes (every random number comes from one seeded
numpy Generator per sequence; PNG and .npy encoding are deterministic). See docs/synthetic.md.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.core.cache import atomic_path
from forestbench.core.conventions import T_to_pose7, pose7_to_T
from forestbench.core.errors import CacheExistsError, ConfigError, did_you_mean

from . import _synth_render as R

logger = logging.getLogger(__name__)

#: Bumped whenever a change alters the rendered bytes for the same arguments.
GENERATOR_VERSION = 1
STEREO_BASELINE_M = 0.25
#: Display contrast around mid-grey after the gamma (1 = none).
CONTRAST = 1.3
#: Trunks, bushes and canopies keep at least this distance (m) from the camera path.
CLEARANCE_M = 1.2

default_conf = {
    "trees_per_m2": 0.045,  # trunk density over the forest area
    "bushes_per_m2": 0.02,  # low foliage ellipsoids on the ground
    "logs_per_m2": 0.006,  # fallen trunks lying on the ground
    "forest_radius_m": 70.0,  # trees exist within this distance of the path (fog hides the edge)
    "step_m": (0.25, 0.45),  # forward motion per frame (range; drawn per sequence)
    "height_m": (1.6, 2.6),  # mean camera height above the ground (range)
    "leaves_per_m3": 0.06,  # falling leaves (dynamic=True) in the volume around the path
    "leaf_radius_m": (0.035, 0.09),  # falling-leaf size (range)
    # Difficulty knobs (docs/synthetic.md, "Difficulty presets"). At these neutral values the
    # generator draws no extra random numbers and runs no extra code: output is unchanged.
    "turn_scale": 1.0,  # look-around yaw/pitch/roll amplitude multiplier
    "turn_period": 1.0,  # look-around period multiplier (< 1: faster turning)
    "exposure_jitter": 0.0,  # std of the per-frame exposure, log2 units (global light change)
    "cloud_shadow": 0.0,  # darkening by drifting cloud shadows (0: none, 1: black)
    "cloud_speed_m": 0.0,  # cloud-shadow drift per frame (m)
    "motion_blur": 0.0,  # exposure time as a fraction of the frame interval
    "haze_dist_m": float("inf"),  # extra exponential haze: reaches 1 - 1/e at this distance
    "wind_m": 0.0,  # foliage texture sway amplitude (m)
    "ground_texture": 1.0,  # ground litter/grain contrast (1: full, 0: plain soil)
    "repetitive_trunks": False,  # one bark, one species, one size, trunks on a jittered grid
}
#: Bumped whenever a change alters the rendered bytes of a knob at non-neutral values; recorded
#: in synth.json of preset / knob outputs (GENERATOR_VERSION stays in the seed of the default).
KNOBS_VERSION = 1
#: Named difficulty presets: generator config overrides plus falling leaves and the level folder.
#: "easy" is the plain generator (bit-identical to generate() without a preset).
PRESETS = {
    "easy": {"level": "Easy", "dynamic": False, "conf": {}},
    "hard": {
        "level": "Hard",
        "dynamic": True,
        "conf": {
            "step_m": (0.6, 0.85),
            "turn_scale": 2.5,
            "turn_period": 0.6,
            "exposure_jitter": 0.25,
            "cloud_shadow": 0.35,
            "cloud_speed_m": 0.6,
            "motion_blur": 0.25,
            "haze_dist_m": 150.0,
            "wind_m": 0.1,
            "ground_texture": 0.7,
            "repetitive_trunks": True,
        },
    },
}


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------
def intrinsics(width: int, height: int) -> np.ndarray:
    """TartanAir's K (fx=fy=320, cx=320, cy=240 at 640x480) scaled to width x height; (3, 3) float64."""
    sx, sy = width / 640.0, height / 480.0
    return np.array([[320.0 * sx, 0.0, 320.0 * sx], [0.0, 320.0 * sy, 240.0 * sy], [0.0, 0.0, 1.0]])


@dataclass
class Particles:
    """Falling leaves: positions are a closed-form function of the frame index."""

    p0: np.ndarray  # (P, 3) position at frame 0 (NED; heights as -z)
    drift: np.ndarray  # (P, 2) horizontal drift per frame (m)
    fall: np.ndarray  # (P,) fall per frame (m)
    sway: np.ndarray  # (P, 2) horizontal sway amplitude (m)
    sway_w: np.ndarray  # (P,) angular frequency per frame
    phase: np.ndarray  # (P,) phase
    radius: np.ndarray  # (P,) semi-major axis (m)
    colour: np.ndarray  # (P, 3) linear RGB
    spin_w: np.ndarray  # (P,) tumbling rate per frame
    top_m: float  # leaves wrap from the ground back up to this height

    def positions(self, frame: int) -> np.ndarray:
        """World positions (P, 3) at ``frame``."""
        t = float(frame)
        ph = self.sway_w * t + self.phase
        xy = self.p0[:, :2] + self.drift * t + self.sway * np.sin(ph)[:, None]
        hgt = np.mod(-self.p0[:, 2] - self.fall * t, self.top_m)
        return np.concatenate([xy, -hgt[:, None]], axis=1)


@dataclass
class Sequence:
    """One synthetic trajectory: its scene, left-camera poses and (optionally) falling leaves."""

    scene: R.Scene
    T_c2w_ned: np.ndarray  # (F, 4, 4) left camera, camera-to-world, NED body axes
    K: np.ndarray  # (3, 3)
    size_wh: tuple[int, int]
    particles: Particles | None = None
    exposure: np.ndarray | None = None  # (F,) linear gain per frame (exposure_jitter), None: 1
    motion_blur: float = 0.0  # exposure time as a fraction of the frame interval

    def camera_pose(self, i: int, camera: str = "left") -> np.ndarray:
        """Camera-to-world NED pose (4, 4) of frame i for "left" or "right"."""
        T = self.T_c2w_ned[i].copy()
        if camera == "right":
            # Rectified stereo: same orientation, offset along the body's right (y) axis.
            T[:3, 3] = T[:3, 3] + T[:3, :3] @ np.array([0.0, STEREO_BASELINE_M, 0.0])
        elif camera != "left":
            raise ConfigError(f"camera must be 'left' or 'right', got {camera!r}")
        return T

    def render(self, i: int, camera: str = "left"):
        """Frame i: RGB (H, W, 3) uint8, depth (H, W) float32, leaf mask (H, W) uint8 or None.

        Depth is in metres (sky 1e4) and always the sharp static scene at frame i's pose: motion
        blur is centred on that pose, and exposure, cloud shadows, haze and wind change colours only.
        """
        T = self.camera_pose(i, camera)
        rgb, depth = R.render_static(self.scene, T, self.K, self.size_wh, frame=i)
        if self.motion_blur > 0.0 and len(self.T_c2w_ned) > 1:
            rgb = _motion_blur(
                rgb,
                depth,
                T,
                [
                    self.subframe_pose(i, tau, camera)
                    for tau in (-0.5 * self.motion_blur, 0.5 * self.motion_blur)
                ],
                self.K,
            )
        mask = None
        if self.particles is not None:
            mask = _draw_leaves(rgb, depth, self.particles, i, T, self.K)
        if self.exposure is not None:
            rgb = rgb * np.float32(self.exposure[i])
        img = np.round(_to_srgb(rgb) * 255.0).astype(np.uint8)
        return img, depth, mask

    def subframe_pose(self, i: int, tau: float, camera: str = "left") -> np.ndarray:
        """Pose (4, 4) at time i + tau (|tau| <= 1).

        It lies on the constant-velocity screw towards the neighbour frame."""
        n = len(self.T_c2w_ned)
        j = i + 1 if (tau >= 0.0 and i + 1 < n) or i == 0 else i - 1
        s = tau if j == i + 1 else -tau
        T_i, T_j = self.camera_pose(i, camera), self.camera_pose(j, camera)
        D = np.linalg.inv(T_i) @ T_j
        rvec = _rotvec(D[:3, :3]) * s
        step = np.eye(4)
        step[:3, :3] = _rotmat(rvec)
        step[:3, 3] = D[:3, 3] * s
        return T_i @ step

    def depth_at(self, i: int, uv: np.ndarray, camera: str = "left") -> np.ndarray:
        """Exact static planar depth (N,) along rays through sub-pixel points uv (N, 2) of frame i.

        inf where the ray sees the sky."""
        return R.depth_at(self.scene, self.camera_pose(i, camera), self.K, self.size_wh, uv)


def _check_args(frames: int, width: int, height: int, seed: int) -> None:
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    if int(frames) != frames or frames < 1:
        raise ConfigError(f"frames must be an integer >= 1, got {frames!r}")
    if int(width) != width or int(height) != height or width < 8 or height < 8:
        raise ConfigError(f"image size must be integers of at least 8x8, got {width!r}x{height!r}")


def preset_conf(preset: str | None) -> dict:
    """The generator config overrides of a named preset ({} for None); ConfigError for an unknown name."""
    if preset is None:
        return {}
    if preset not in PRESETS:
        raise ConfigError(f"unknown synthetic preset {preset!r}; expected one of {sorted(PRESETS)}")
    return dict(PRESETS[preset]["conf"])


def make_sequence(
    seed: int,
    index: int,
    *,
    frames: int = 30,
    dynamic: bool = False,
    width: int = 640,
    height: int = 480,
    conf: dict | None = None,
    preset: str | None = None,
) -> Sequence:
    """Build (without rendering) sequence ``index`` of ``seed``: the same inputs give the same scene.

    ``preset`` (a PRESETS name) supplies config overrides and falling leaves; ``conf`` overrides
    it key by key.
    """
    cfg = {**default_conf, **preset_conf(preset), **(conf or {})}
    unknown = set(cfg) - set(default_conf)
    if unknown:
        raise ConfigError(
            f"unknown synthetic-forest config keys {sorted(unknown)}"
            f"{did_you_mean(sorted(unknown), default_conf)}; expected {sorted(default_conf)}"
        )
    _check_args(frames, width, height, seed)
    dynamic = dynamic or (preset is not None and PRESETS[preset]["dynamic"])
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), GENERATOR_VERSION]))
    palette = _palette(rng)
    noise = R.Noise(rng)
    T, path = _trajectory(rng, frames, cfg)
    scene = _forest(rng, path, cfg, palette, noise)
    particles = _particles(rng, path, cfg) if dynamic else None
    seq = Sequence(
        scene=scene,
        T_c2w_ned=T,
        K=intrinsics(width, height),
        size_wh=(width, height),
        particles=particles,
        motion_blur=float(cfg["motion_blur"]),
    )
    _apply_knobs(
        seq,
        cfg,
        np.random.default_rng(
            np.random.SeedSequence([int(seed), int(index), GENERATOR_VERSION, KNOBS_VERSION])
        ),
    )
    return seq


def _apply_knobs(seq: Sequence, cfg: dict, rng: np.random.Generator) -> None:
    """Per-frame exposure and the shading knobs (Scene.extra); nothing is set at neutral values.

    ``rng`` is a stream of its own, so the knobs never shift the scene's random numbers.
    """
    if cfg["motion_blur"] < 0.0 or cfg["motion_blur"] > 1.0:
        raise ConfigError(f"motion_blur must be in [0, 1], got {cfg['motion_blur']!r}")
    if not 0.0 <= cfg["ground_texture"] <= 1.0:
        raise ConfigError(f"ground_texture must be in [0, 1], got {cfg['ground_texture']!r}")
    ex = seq.scene.extra
    if cfg["exposure_jitter"] > 0.0:
        seq.exposure = np.power(2.0, rng.normal(0.0, cfg["exposure_jitter"], len(seq.T_c2w_ned)))
    if cfg["cloud_shadow"] > 0.0:
        az = rng.uniform(0.0, 2.0 * np.pi)
        ex["cloud_shadow"] = float(cfg["cloud_shadow"])
        ex["cloud_velocity"] = cfg["cloud_speed_m"] * np.array([np.cos(az), np.sin(az)])
        ex["cloud_offset"] = rng.uniform(0.0, 200.0, 2)
    if np.isfinite(cfg["haze_dist_m"]):
        ex["haze_dist_m"] = float(cfg["haze_dist_m"])
    if cfg["wind_m"] > 0.0:
        ex["wind_m"] = float(cfg["wind_m"])
    if cfg["ground_texture"] != 1.0:
        ex["ground_texture"] = float(cfg["ground_texture"])
    if cfg["repetitive_trunks"]:
        ex["same_bark"] = True


def generate(
    out_root,
    *,
    sequences: int = 1,
    frames: int = 30,
    seed: int = 0,
    dynamic: bool = False,
    stereo: bool = False,
    width: int = 640,
    height: int = 480,
    env: str = "synthforest",
    overwrite: bool = False,
    progress: bool = True,
    preset: str | None = None,
) -> list[Path]:
    """Render ``sequences`` trajectories of ``frames`` frames; return their folders.

    The folders are OUT/ENV/{Easy|Hard}/Pxxx. ``preset`` (None or a PRESETS name) picks a
    difficulty; its level ("Easy"/"Hard") names the folder. Without one, ``dynamic`` picks Hard
    (falling leaves) or Easy.

    Raises CacheExistsError (before rendering anything) if a target trajectory folder exists
    and ``overwrite`` is false. Each trajectory is written to a temporary folder beside the
    target and renamed on success, so an interrupted run leaves no complete-looking folder.
    """
    if sequences < 1:
        raise ConfigError(f"sequences must be >= 1, got {sequences}")
    if not env or "/" in env or "\\" in env or env.startswith("."):
        raise ConfigError(f"env must be a plain folder name, got {env!r}")
    _check_args(frames, width, height, seed)
    preset_conf(preset)
    level = PRESETS[preset]["level"] if preset is not None else ("Hard" if dynamic else "Easy")
    level_dir = Path(out_root) / env / level
    targets = [level_dir / f"P{k:03d}" for k in range(sequences)]
    existing = [p for p in targets if p.exists()]
    if existing and not overwrite:
        raise CacheExistsError(f"{existing[0]} exists; pass --overwrite to replace it")
    level_dir.mkdir(parents=True, exist_ok=True)
    args = dict(
        frames=frames,
        seed=seed,
        dynamic=dynamic,
        stereo=stereo,
        width=width,
        height=height,
        env=env,
        generator_version=GENERATOR_VERSION,
    )
    if preset is not None:
        # Only preset outputs record these: a run without a preset writes no knob fields to synth.json.
        args.update(
            preset=preset,
            knobs_version=KNOBS_VERSION,
            conf=preset_conf(preset),
            dynamic=dynamic or PRESETS[preset]["dynamic"],
        )
    for k, target in enumerate(targets):
        seq = make_sequence(
            seed, k, frames=frames, dynamic=dynamic, width=width, height=height, preset=preset
        )
        with atomic_path(target, overwrite=overwrite) as tmp:
            _write_trajectory(
                seq,
                tmp,
                {**args, "sequence": k, "K": seq.K.tolist()},
                stereo,
                progress,
                f"{env}/{level}/{target.name}",
            )
        logger.info("wrote %s (%d frames)", target, frames)
    return targets


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def _write_trajectory(seq: Sequence, folder: Path, meta: dict, stereo: bool, progress: bool, label: str):
    import cv2
    from tqdm import tqdm

    cams = ("left", "right") if stereo else ("left",)
    for cam in cams:
        (folder / f"image_{cam}").mkdir(parents=True)
        (folder / f"depth_{cam}").mkdir()
        poses = np.stack([seq.camera_pose(i, cam) for i in range(len(seq.T_c2w_ned))])
        np.savetxt(folder / f"pose_{cam}.txt", T_to_pose7(poses), fmt="%.18e")
    if seq.particles is not None:
        (folder / "dynamic_mask").mkdir()
    for i in tqdm(range(len(seq.T_c2w_ned)), desc=label, unit="frame", disable=not progress):
        for cam in cams:
            img, depth, mask = seq.render(i, cam)
            if not cv2.imwrite(str(folder / f"image_{cam}" / f"{i:06d}_{cam}.png"), img[:, :, ::-1]):
                raise OSError(f"could not write {folder / f'image_{cam}'}")
            np.save(folder / f"depth_{cam}" / f"{i:06d}_{cam}_depth.npy", depth)
            if mask is not None:
                cv2.imwrite(str(folder / "dynamic_mask" / f"{i:06d}_{cam}_mask.png"), mask)
    (folder / "synth.json").write_text(json.dumps(meta, sort_keys=True, indent=1) + "\n")


def _rotvec(Rm: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of a rotation matrix (angles well below pi, as between nearby frames)."""
    ang = np.arccos(np.clip((np.trace(Rm) - 1.0) / 2.0, -1.0, 1.0))
    w = np.array([Rm[2, 1] - Rm[1, 2], Rm[0, 2] - Rm[2, 0], Rm[1, 0] - Rm[0, 1]])
    return w * (0.5 if ang < 1e-9 else ang / (2.0 * np.sin(ang)))


def _rotmat(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation matrix (3, 3) of an axis-angle vector (3,)."""
    ang = np.linalg.norm(rvec)
    k = rvec / ang if ang > 0 else rvec
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(ang) * Kx + (1.0 - np.cos(ang)) * Kx @ Kx


def _motion_blur(
    rgb: np.ndarray, depth: np.ndarray, T: np.ndarray, T_ends: list, K: np.ndarray
) -> np.ndarray:
    """Average of the image over the exposure, T_ends = poses at its start and end (T at its middle).

    Each pixel's static point (from the depth) is projected into a sub-frame pose, giving the
    image motion f; the sub-frame image at x is approximated by the sharp one at x - f (locally
    constant flow). Symmetric about T, so keypoints stay centred on frame T's geometry.
    """
    import cv2

    h, w = depth.shape
    uv = R.pixel_grid((w, h))
    z = depth.reshape(-1).astype(np.float64)
    X_cv = np.c_[(uv - K[:2, 2]) / np.diag(K)[:2] * z[:, None], z]
    X_w = (X_cv @ R.C_NED2CV) @ T[:3, :3].T + T[:3, 3]
    flows = []
    for Te in T_ends:
        Xe = R.world_to_cv(Te, X_w)
        flows.append(Xe[:, :2] / np.maximum(Xe[:, 2:], 1e-6) * np.diag(K)[:2] + K[:2, 2] - uv)
    # About one sample per pixel of motion (99th percentile), 3 to 13 samples.
    span = max(np.percentile(np.linalg.norm(f, axis=1), 99) for f in flows)
    n = 2 * int(np.clip(np.ceil(span), 1, 6)) + 1
    acc = np.zeros_like(rgb)
    for a in np.linspace(0.0, 1.0, n):
        # The flow grows linearly in time from the middle of the exposure to either end.
        f = flows[0] * (1.0 - 2.0 * a) if a < 0.5 else flows[1] * (2.0 * a - 1.0)
        m = (uv - f).astype(np.float32).reshape(h, w, 2)
        acc += cv2.remap(rgb, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return acc / np.float32(n)


def _to_srgb(rgb: np.ndarray) -> np.ndarray:
    """Linear [0, 1] to display values: a 1/2.2 gamma, then a mild contrast curve around mid-grey.

    The gamma alone leaves the hazy forest flat; the extra contrast is what a camera's tone
    curve does and gives detectors the local contrast they threshold on.
    """
    g = np.power(np.clip(rgb, 0.0, 1.0), 1.0 / 2.2)
    return np.clip((g - 0.5) * CONTRAST + 0.5, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Scene construction
# --------------------------------------------------------------------------------------------
def _palette(rng: np.random.Generator) -> R.Palette:
    """Colours and light of one sequence: season-like hue shifts, sun direction, white balance."""
    autumn = rng.random()  # 0: summer greens, 1: autumn yellows/browns
    green = np.array([0.10, 0.22, 0.05])
    yellow = np.array([0.35, 0.25, 0.04])
    leaf = green + (yellow - green) * autumn * 0.8
    elev = rng.uniform(0.35, 1.1)  # sun elevation (rad)
    az = rng.uniform(0.0, 2.0 * np.pi)
    sun = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), -np.sin(elev)])
    tint = np.array([1.0, 1.0, 1.0]) + rng.uniform(-0.08, 0.08, 3)
    sky_h = np.array([0.70, 0.78, 0.85]) * rng.uniform(0.9, 1.05)
    soil = np.array([[0.10, 0.07, 0.045], [0.30, 0.22, 0.14]]) * rng.uniform(0.8, 1.2)
    litter = np.array(
        [
            [0.45, 0.25, 0.08],
            [0.60, 0.45, 0.20],
            [0.22, 0.11, 0.05],
            [0.20, 0.30, 0.08],
            [0.60, 0.20, 0.06],
            [0.75, 0.62, 0.35],
            [0.08, 0.06, 0.04],
        ]
    ) * rng.uniform(0.85, 1.15, (7, 1))
    return R.Palette(
        soil=soil,
        moss=leaf * 1.3,
        litter=litter,
        twig=np.array([0.16, 0.12, 0.09]),
        bark=np.array(
            [
                [[0.07, 0.04, 0.03], [0.36, 0.22, 0.14]],  # pine: reddish brown
                [[0.04, 0.035, 0.03], [0.24, 0.22, 0.19]],  # spruce: grey brown
                [[0.03, 0.03, 0.03], [0.62, 0.61, 0.57]],
            ]
        )  # birch: white, black marks
        * rng.uniform(0.8, 1.2),
        lichen=np.array([0.55, 0.58, 0.50]),
        sky=np.stack([sky_h, np.array([0.25, 0.45, 0.80])]),
        fog=sky_h,
        sun=sun,
        ambient=float(rng.uniform(0.3, 0.42)),
        sun_strength=float(rng.uniform(0.8, 1.1)),
        tint=tint,
        fog_dist_m=float(rng.uniform(38.0, 48.0)),
    )


def _rot_zyx(yaw, pitch, roll):
    """Body-to-world rotations (N, 3, 3) for NED yaw (about z, towards east), pitch (nose up), roll."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Rm = np.empty(np.shape(yaw) + (3, 3))
    Rm[..., 0, 0] = cy * cp
    Rm[..., 0, 1] = cy * sp * sr - sy * cr
    Rm[..., 0, 2] = cy * sp * cr + sy * sr
    Rm[..., 1, 0] = sy * cp
    Rm[..., 1, 1] = sy * sp * sr + cy * cr
    Rm[..., 1, 2] = sy * sp * cr - cy * sr
    Rm[..., 2, 0] = -sp
    Rm[..., 2, 1] = cp * sr
    Rm[..., 2, 2] = cp * cr
    return Rm


def _sines(rng, tau, amps, periods):
    """Sum of sinusoids with random phases: a smooth, bounded signal of the frame time tau."""
    out = np.zeros_like(tau)
    for a, p in zip(amps, periods):
        out += a * np.sin(2.0 * np.pi * tau / (p * rng.uniform(0.8, 1.25)) + rng.uniform(0, 2 * np.pi))
    return out


def _trajectory(rng, frames: int, cfg: dict):
    """Smooth flight: heading and speed vary slowly; yaw/pitch/roll add look-around on top.

    Returns the (F, 4, 4) NED camera-to-world poses (round-tripped through the 7-number pose
    format so rendering uses exactly what the pose file says) and dense path points (M, 3).
    """
    sub = 8
    tau = np.arange((frames - 1) * sub + 1) / sub
    step = rng.uniform(*cfg["step_m"])
    heading = rng.uniform(0, 2 * np.pi) + _sines(rng, tau, (0.45, 0.15), (80.0, 35.0))
    speed = step * (1.0 + _sines(rng, tau, (0.12,), (40.0,)))
    ds = np.concatenate([[0.0], 0.5 * (speed[1:] + speed[:-1]) / sub])
    hd = np.concatenate([[heading[0]], 0.5 * (heading[1:] + heading[:-1])])
    x = np.cumsum(ds * np.cos(hd))
    y = np.cumsum(ds * np.sin(hd))
    h = rng.uniform(*cfg["height_m"]) + _sines(rng, tau, (0.3,), (45.0,))
    path = np.stack([x, y, -h], axis=1)
    # turn_scale/turn_period are 1.0 by default, which leaves these products exact.
    ts, tp = cfg["turn_scale"], cfg["turn_period"]
    yaw = heading + _sines(rng, tau, (0.1 * ts, 0.04 * ts), (40.0 * tp, 17.0 * tp))
    pitch = rng.uniform(-0.12, 0.04) + _sines(rng, tau, (0.07 * ts, 0.03 * ts), (37.0 * tp, 11.0 * tp))
    roll = _sines(rng, tau, (0.03 * ts,), (23.0 * tp,))
    f = np.arange(frames) * sub
    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, :3, :3] = _rot_zyx(yaw[f], pitch[f], roll[f])
    T[:, :3, 3] = path[f]
    return pose7_to_T(T_to_pose7(T)), path


def _seg_point_dist(a: np.ndarray, b: np.ndarray, pts: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance (N,) from each segment a[i]-b[i] (N, 3) to the nearest of pts (M, 3)."""
    out = np.empty(len(a))
    for s in range(0, len(a), chunk):
        aa, bb = a[s : s + chunk, None, :], b[s : s + chunk, None, :]
        ab = bb - aa
        u = np.clip(
            np.einsum("nmk,nmk->nm", pts[None] - aa, ab)
            / np.maximum(np.einsum("nmk,nmk->nm", ab, ab), 1e-12),
            0.0,
            1.0,
        )
        out[s : s + chunk] = np.linalg.norm(aa + u[..., None] * ab - pts[None], axis=2).min(1)
    return out


def _sample_xy(rng, path, n_per_m2, radius):
    """Uniform points within ``radius`` (horizontally) of the path; density n_per_m2."""
    lo = path[:, :2].min(0) - radius
    hi = path[:, :2].max(0) + radius
    n = rng.poisson(n_per_m2 * np.prod(hi - lo))
    xy = lo + rng.random((n, 2)) * (hi - lo)
    pts = path[::4, :2]
    keep = np.ones(n, bool)
    for s in range(0, n, 512):
        d = np.linalg.norm(xy[s : s + 512, None] - pts[None], axis=2).min(1)
        keep[s : s + 512] = d <= radius
    return xy[keep]


def _grid_xy(rng, path, n_per_m2, radius):
    """Trees of a plantation: a rotated square grid of density n_per_m2, jittered by 10 % of its spacing."""
    a = 1.0 / np.sqrt(n_per_m2)
    ang = rng.uniform(0.0, np.pi / 2)
    centre = path[:, :2].mean(0)
    half = np.abs(path[:, :2] - centre).max() + radius
    k = np.arange(-np.ceil(half / a), np.ceil(half / a) + 1) * a
    g = np.stack(np.meshgrid(k, k), axis=-1).reshape(-1, 2)
    g = g + rng.uniform(-0.1 * a, 0.1 * a, g.shape)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    xy = centre + g @ rot.T
    pts = path[::4, :2]
    keep = np.ones(len(xy), bool)
    for s in range(0, len(xy), 512):
        keep[s : s + 512] = np.linalg.norm(xy[s : s + 512, None] - pts[None], axis=2).min(1) <= radius
    return xy[keep]


def _forest(rng, path, cfg, palette, noise) -> R.Scene:
    """Trunks, logs, canopies and bushes around ``path`` (M, 3), none closer than CLEARANCE_M to it."""
    cam_top = float((-path[:, 2]).max())
    pts = path[::2]
    trunks = _trunks(rng, path, pts, cfg, cam_top)
    leaf_base = palette.moss / 1.3
    c1, r1, col1 = _canopies(rng, trunks, cam_top, leaf_base)
    c2, r2, col2 = _bushes(rng, path, pts, cfg, leaf_base)
    return R.Scene(
        **trunks["scene"],
        ell_center=np.concatenate([c1, c2]),
        ell_radii=np.concatenate([r1, r2]),
        ell_colour=np.concatenate([col1, col2]).astype(np.float32),
        palette=palette,
        noise=noise,
    )


def _trunks(rng, path, pts, cfg, cam_top) -> dict:
    """Standing trees (log-uniform radius, small lean) and fallen logs that keep the path clear."""
    radius = cfg["forest_radius_m"]
    repeat = bool(cfg["repetitive_trunks"])
    xy = (_grid_xy if repeat else _sample_xy)(rng, path, cfg["trees_per_m2"], radius)
    n = len(xy)
    r = np.exp(rng.uniform(np.log(0.07), np.log(0.45), n))
    lean = np.minimum(np.abs(rng.normal(0.0, 0.08, n)), 0.3)
    az = rng.uniform(0, 2 * np.pi, n)
    axis = np.stack([np.sin(lean) * np.cos(az), np.sin(lean) * np.sin(az), -np.cos(lean)], axis=1)
    length = np.maximum(rng.uniform(7.0, 17.0, n), cam_top + 4.0)
    # The axis starts 0.4 m below the ground so leaning trunks meet the ground without a gap.
    base = np.concatenate([xy, np.full((n, 1), 0.4)], axis=1)
    # Logs: nearly horizontal trunks resting on the ground.
    xl = _sample_xy(rng, path, cfg["logs_per_m2"], radius)
    nl = len(xl)
    rl = rng.uniform(0.08, 0.3, nl)
    azl = rng.uniform(0, 2 * np.pi, nl)
    tilt = rng.uniform(-0.08, 0.08, nl)
    axis_l = np.stack([np.cos(azl) * np.cos(tilt), np.sin(azl) * np.cos(tilt), -np.abs(np.sin(tilt))], axis=1)
    len_l = rng.uniform(2.5, 8.0, nl)
    base_l = np.concatenate([xl, (-0.85 * rl)[:, None]], axis=1)
    bases, axes = np.concatenate([base, base_l]), np.concatenate([axis, axis_l])
    lens, rads = np.concatenate([length, len_l]), np.concatenate([r, rl])
    standing = np.arange(len(lens)) < n
    tone = rng.uniform(0.75, 1.25, len(lens))
    species = np.where(standing, rng.choice(3, len(lens), p=(0.5, 0.3, 0.2)), rng.choice(2, len(lens)))
    if repeat:
        # A plantation: one species, one size, upright; with Scene.extra["same_bark"] one bark pattern.
        rads[standing] = 0.2
        axes[standing] = np.array([0.0, 0.0, -1.0])
        tone[:] = 1.0
        species[standing] = 0
    keep = _seg_point_dist(bases, bases + axes * lens[:, None], pts) - rads >= CLEARANCE_M
    return {
        "standing": standing[keep],
        "scene": dict(
            trunk_base=bases[keep],
            trunk_axis=axes[keep],
            trunk_len=lens[keep],
            trunk_radius=rads[keep],
            trunk_tone=tone[keep],
            trunk_species=species[keep],
        ),
    }


def _canopies(rng, trunks: dict, cam_top: float, leaf_base: np.ndarray):
    """2-4 foliage blobs around each standing trunk's top (~10 % of trees are dead and bare)."""
    sc = trunks["scene"]
    centers, radii, colours = [], [], []
    alive = trunks["standing"] & (rng.random(len(sc["trunk_len"])) > 0.1)
    for j in np.nonzero(alive)[0]:
        top = sc["trunk_base"][j] + sc["trunk_axis"][j] * sc["trunk_len"][j]
        for _ in range(rng.integers(2, 5)):
            rr = np.array([rng.uniform(1.2, 3.2)] * 2 + [rng.uniform(0.9, 2.2)]) * (
                0.6 + sc["trunk_radius"][j] * 1.2
            )
            c = top + np.array([rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-0.5, 1.5)])
            # Keep the blob's underside above the camera path with margin (NED: up is -z).
            c[2] = min(c[2], -(cam_top + CLEARANCE_M + 0.5) - rr[2])
            centers.append(c)
            radii.append(rr)
            colours.append(leaf_base * rng.uniform(0.7, 1.35) * (1 + rng.uniform(-0.15, 0.15, 3)))
    return (
        np.array(centers).reshape(-1, 3),
        np.array(radii).reshape(-1, 3),
        np.array(colours).reshape(-1, 3),
    )


def _bushes(rng, path, pts, cfg, leaf_base: np.ndarray):
    """Low, flattened foliage blobs on the ground, CLEARANCE_M away from the path."""
    xb = _sample_xy(rng, path, cfg["bushes_per_m2"], cfg["forest_radius_m"])
    nb = len(xb)
    rb = np.stack([rng.uniform(0.4, 1.3, nb), rng.uniform(0.4, 1.3, nb), rng.uniform(0.3, 0.9, nb)], axis=1)
    cb = np.concatenate([xb, (-rb[:, 2] * rng.uniform(0.3, 0.8, nb))[:, None]], axis=1)
    colours = leaf_base * rng.uniform(0.6, 1.3, (nb, 1)) * (1 + rng.uniform(-0.2, 0.2, (nb, 3)))
    ok = _seg_point_dist(cb, cb, pts) - rb.max(1) >= CLEARANCE_M
    return cb[ok], rb[ok], colours[ok].reshape(-1, 3)


def _particles(rng, path, cfg) -> Particles:
    top = 6.0
    xy = _sample_xy(rng, path, cfg["leaves_per_m3"] * top, 14.0)
    n = len(xy)
    hues = np.array(
        [[0.75, 0.35, 0.05], [0.85, 0.65, 0.08], [0.65, 0.12, 0.05], [0.9, 0.8, 0.3], [0.35, 0.6, 0.1]]
    )
    colour = hues[rng.integers(0, len(hues), n)] * rng.uniform(0.8, 1.1, (n, 1))
    return Particles(
        p0=np.concatenate([xy, -rng.uniform(0, top, (n, 1))], axis=1),
        drift=rng.normal(0.0, 0.03, (n, 2)),
        fall=rng.uniform(0.04, 0.15, n),
        sway=rng.uniform(0.05, 0.25, (n, 2)),
        sway_w=rng.uniform(0.15, 0.6, n),
        phase=rng.uniform(0, 2 * np.pi, n),
        radius=rng.uniform(*cfg["leaf_radius_m"], n),
        colour=colour.astype(np.float32),
        spin_w=rng.uniform(0.1, 0.5, n),
        top_m=top,
    )


def _draw_leaves(
    rgb: np.ndarray, depth: np.ndarray, parts: Particles, frame: int, T_c2w_ned: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Draw falling leaves into rgb (H, W, 3) in place where they are in front of the static depth.

    The depth is left untouched on purpose. Returns the leaf mask (H, W) uint8, 255 where a leaf
    covers the pixel.
    """
    h, w = depth.shape
    mask = np.zeros((h, w), np.uint8)
    X = R.world_to_cv(T_c2w_ned, parts.positions(frame))
    z = X[:, 2]
    vis = z > 0.3
    u = K[0, 0] * X[:, 0] / np.where(vis, z, 1.0) + K[0, 2]
    v = K[1, 1] * X[:, 1] / np.where(vis, z, 1.0) + K[1, 2]
    rad_px = K[0, 0] * parts.radius / np.where(vis, z, 1.0)
    vis &= (rad_px >= 0.8) & (u > -rad_px) & (u < w - 1 + rad_px) & (v > -rad_px) & (v < h - 1 + rad_px)
    for j in np.nonzero(vis)[0][np.argsort(-z[vis])]:  # far to near: near leaves end on top
        rp = rad_px[j]
        x0, x1 = max(int(u[j] - rp - 1), 0), min(int(u[j] + rp + 2), w)
        y0, y1 = max(int(v[j] - rp - 1), 0), min(int(v[j] + rp + 2), h)
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        ang = parts.phase[j] + parts.spin_w[j] * frame
        flat = 0.3 + 0.7 * abs(np.cos(parts.phase[j] * 3.0 + parts.spin_w[j] * 1.7 * frame))
        dx, dy = xx - u[j], yy - v[j]
        ca, sa = np.cos(ang), np.sin(ang)
        a1 = (dx * ca + dy * sa) / rp
        a2 = (-dx * sa + dy * ca) / (rp * flat)
        rr = np.sqrt(a1 * a1 + a2 * a2)
        inside = (rr <= 1.0) & (z[j] < depth[y0:y1, x0:x1])
        if not inside.any():
            continue
        # Lit side and a darker midrib make each leaf a textured blob, not a flat disc.
        shade = (0.75 + 0.35 * a2) * (1.0 - 0.4 * np.exp(-((a2 / 0.15) ** 2))) * (0.6 + 0.4 * flat)
        col = parts.colour[j][None, None, :] * shade[..., None]
        patch = rgb[y0:y1, x0:x1]
        patch[inside] = col[inside]
        mask[y0:y1, x0:x1][inside] = 255
    return mask
