"""``forestbench protocols``: list the named evaluation protocols (docs/protocols.md)."""

from __future__ import annotations

import argparse
import json

from forestbench.protocols import ALL_FRAMES, get_protocol, list_protocols

_EPILOG = """\
A protocol fixes which frames a benchmark pairs (trajectories, cameras, frame ranges, pairing) and the
RANSAC threshold and keypoint budget its tables use. Build its pair set with
`forestbench data build tartanair|finnforest ROOT --protocol NAME --out X.h5`; runs on that pair set
take its threshold and budget as defaults and record the protocol in runs.parquet. Cite a protocol by
name, version and hash, e.g. "tartanair-forest-test v1 (sha256 412b2b7b...)". Examples:
  forestbench protocols
  forestbench protocols tartanair-forest-test
  forestbench protocols --json
"""


def register(sub) -> None:
    p = sub.add_parser(
        "protocols",
        help="list the named evaluation protocols (the paper's splits)",
        description="List every protocol: name, version, dataset, trajectories, cameras, pairing, frames, "
        "RANSAC threshold, keypoint budget and source; with NAME, its trajectories and hash.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("name", nargs="?", metavar="NAME", help="show one protocol in full")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def _frames_text(d: dict) -> str:
    """Frames of all camera-trajectories, or what is known when some trajectory is full length."""
    if d["frames_total"] is not None:
        return f"{d['frames_total']:,}"
    known = [n for n in d["trajectories"].values() if n != ALL_FRAMES]
    return f"{len(d['trajectories']) - len(known)} full length + {sum(known) * len(d['cameras']):,}"


def _budget_text(d: dict) -> str:
    others = ", ".join(f"{b} {n}" for b, n in d["max_keypoints_by_baseline"].items())
    return str(d["max_keypoints"]) + (f" ({others})" if others else "")


def _table(rows: list[dict]) -> None:
    head = ("name", "version", "dataset", "task", "trajs", "cameras", "pairing", "frames", "pairs", "RANSAC")
    body = [
        (
            d["name"],
            d["version"],
            d["dataset"],
            d["task"],
            str(len(d["trajectories"])),
            ",".join(d["cameras"]),
            d["pairing"],
            _frames_text(d),
            "from the data" if d["pairs_total"] is None else f"{d['pairs_total']:,}",
            f"{d['ransac_th_px']:.1f} px",
        )
        for d in rows
    ]
    widths = [max(len(r[k]) for r in (head, *body)) for k in range(len(head))]
    for r in (head, *body):
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())
    print()
    for d in rows:
        print(f"{d['name']}: {d['title']}; keypoints {_budget_text(d)}")
        print(f"  source: {d['source']}")


def _one(d: dict) -> None:
    for key, label in (
        ("name", "protocol"),
        ("version", "version"),
        ("dataset", "dataset"),
        ("task", "task"),
    ):
        print(f"{label:<15} {d[key]}")
    print(f"{'title':<15} {d['title']}")
    print(f"{'cameras':<15} {', '.join(d['cameras'])}   pairing: {d['pairing']}")
    print(f"{'RANSAC':<15} {d['ransac_th_px']:.1f} px (PoseLib LO-RANSAC)   keypoints: {_budget_text(d)}")
    if d["intrinsics"]:
        k = d["intrinsics"]
        print(f"{'intrinsics':<15} fx {k['fx']} fy {k['fy']} cx {k['cx']} cy {k['cy']}")
    total = (
        "from the data (a trajectory is full length)" if d["pairs_total"] is None else f"{d['pairs_total']:,}"
    )
    print(f"{'pairs':<15} {total}")
    print(f"{'protocol_hash':<15} {d['protocol_hash'] or 'from the data'}")
    print(f"{'source':<15} {d['source']}")
    print(f"trajectories ({len(d['trajectories'])}, frames per camera from 000000):")
    for t, n in d["trajectories"].items():
        print(f"  {t:<34} {n}")


def run(args) -> int:
    if args.name:
        d = get_protocol(args.name).describe()
        if args.json:
            print(json.dumps(d, indent=2))
        else:
            _one(d)
        return 0
    rows = [p.describe() for p in list_protocols()]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _table(rows)
    return 0
