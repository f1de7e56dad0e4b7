"""Render docs/img/simulator_contact_sheet.png: 8 frames of a colon clip and 4 of a bronchus clip.

Usage: .venv/bin/python benchmarks/diagnostics/make_contact_sheet.py [--out docs/img/simulator_contact_sheet.png]
Frames are rendered in memory (no clip is written), 384 x 384, seed 0, shown at 256 x 256.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from endomix.simulate import SimulateConfig, build, render_frame

THUMB = 256


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img/simulator_contact_sheet.png"))
    args = ap.parse_args()
    tiles = []
    for scene, idx in (("colon", [0, 20, 40, 60, 80, 100, 120, 149]), ("bronchus", [0, 50, 100, 149])):
        sim = build(SimulateConfig(frames=150, size=384, scene=scene, seed=0))
        for i in idx:
            rgb = render_frame(sim, i)[0]
            tile = cv2.resize(rgb, (THUMB, THUMB), interpolation=cv2.INTER_AREA)
            cv2.putText(
                tile,
                f"{scene} {i}",
                (6, THUMB - 8),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
            tiles.append(tile)
    rows = [np.hstack(tiles[k : k + 4]) for k in range(0, len(tiles), 4)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
