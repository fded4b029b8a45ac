"""Figures of the synthetic forest's difficulty knobs and presets (docs/figures/synth_*.png).

    .venv/bin/python benchmarks/synth_figures.py [--out docs/figures] [--width 256 --height 192]

Each figure is two (or four) panels of the same seed side by side, rendered by the real
generator: the knob off and on, or two consecutive frames where the knob acts over time. PNGs
are written with the strongest zlib level; at 192x144 per panel each is under 100 kB.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from forestbench.loaders import _synth_render as R
from forestbench.loaders import synthetic as S

SEED = 0


def _frame(
    conf: dict, wh, frame: int = 1, pose_frame: int | None = None, preset: str | None = None, frames: int = 4
) -> np.ndarray:
    """One uint8 RGB frame: ``frame``'s time (wind, clouds, exposure) at ``pose_frame``'s pose."""
    seq = S.make_sequence(SEED, 0, frames=frames, width=wh[0], height=wh[1], conf=conf, preset=preset)
    if pose_frame is None or pose_frame == frame:
        return seq.render(frame)[0]
    rgb, _ = R.render_static(seq.scene, seq.camera_pose(pose_frame), seq.K, seq.size_wh, frame=frame)
    if seq.exposure is not None:
        rgb = rgb * np.float32(seq.exposure[frame])
    return np.round(S._to_srgb(rgb) * 255.0).astype(np.uint8)


def figures(wh) -> dict[str, list[np.ndarray]]:
    """name -> panels (left to right; four panels make a 2 x 2 grid)."""
    hard = S.PRESETS["hard"]["conf"]
    motion = {k: hard[k] for k in ("step_m", "turn_scale", "turn_period")}
    clouds = {"cloud_shadow": 0.6, "cloud_speed_m": 3.0}  # stronger than "hard", to be visible here
    return {
        "synth_presets": [_frame({}, wh), _frame({}, wh, preset="hard")],
        "synth_motion": [_frame({}, wh, 0), _frame({}, wh, 2), _frame(motion, wh, 0), _frame(motion, wh, 2)],
        "synth_exposure": [_frame({"exposure_jitter": hard["exposure_jitter"]}, wh, f) for f in (1, 2)],
        "synth_clouds": [_frame(clouds, wh, f, pose_frame=1, frames=20) for f in (1, 19)],
        "synth_blur": [
            _frame({}, wh),
            _frame({"motion_blur": hard["motion_blur"], "step_m": hard["step_m"]}, wh),
        ],
        "synth_haze": [_frame({}, wh), _frame({"haze_dist_m": hard["haze_dist_m"]}, wh)],
        "synth_wind": [_frame({"wind_m": 0.3}, wh, f, pose_frame=1) for f in (1, 2)],
        "synth_ground": [_frame({}, wh), _frame({"ground_texture": hard["ground_texture"]}, wh)],
        "synth_trunks": [_frame({}, wh), _frame({"repetitive_trunks": True}, wh)],
    }


def _tile(panels: list[np.ndarray]) -> np.ndarray:
    gap = 4
    rows = [panels[:2], panels[2:]] if len(panels) == 4 else [panels]
    out = []
    for row in rows:
        h = row[0].shape[0]
        sep = np.full((h, gap, 3), 255, np.uint8)
        out.append(np.concatenate([x for p in row for x in (p, sep)][:-1], axis=1))
    if len(out) == 2:
        out.insert(1, np.full((gap, out[0].shape[1], 3), 255, np.uint8))
    return np.concatenate(out, axis=0)


def main() -> int:
    import cv2

    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="docs/figures", help="output folder (default docs/figures)")
    ap.add_argument("--width", type=int, default=192, help="panel width (default 192)")
    ap.add_argument("--height", type=int, default=144, help="panel height (default 144)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, panels in figures((a.width, a.height)).items():
        path = out / f"{name}.png"
        cv2.imwrite(str(path), _tile(panels)[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(f"{path}  {path.stat().st_size / 1024:.0f} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
