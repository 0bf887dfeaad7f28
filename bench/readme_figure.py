"""Regenerate the README's picture: a frame, its back propagation, its ADMM reconstruction
and the focus curve, for the bundled sample frame.

    .venv/bin/python -m fzascan.bench.readme_figure [--out docs/images/sample.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from fzascan.drivers.frame_files import read_frame
from fzascan.pipeline.decode import to_gray8
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan

SAMPLE = Path(__file__).resolve().parents[1] / "service" / "samples" / "paper-sim-qr.png"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images/sample.png"))
    args = parser.parse_args()
    frame = read_frame(SAMPLE)
    result = scan(frame, PRESETS["paper-sim"], ScanOptions(focus="sweep"))
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2), dpi=80)
    panels = [
        (frame, "raw frame (12-bit, 25 dB)"),
        (result.backprop, f"back propagation at {result.distance_mm:.0f} mm"),
        (result.reconstruction, "TV-ADMM, 20 iterations"),
    ]
    for ax, (img, title) in zip(axes, panels, strict=False):
        assert img is not None  # the scan keeps its images
        ax.imshow(to_gray8(img), cmap="gray")
        ax.set_title(title)
        ax.axis("off")
    ax = axes[3]
    ax.plot(result.focus.distances_mm, result.focus.scores, "o-", ms=3)
    ax.axvline(230.0, color="tab:green", lw=1, label="true 230 mm")
    ax.axvline(result.distance_mm, color="tab:red", lw=1, ls="--", label=f"found {result.distance_mm:.0f} mm")
    ax.set_xlabel("distance (mm)")
    ax.set_title("W-T-N focus curve (sweep)")
    ax.legend()
    decoded = ", ".join(c.text for c in result.codes) or "nothing"
    fig.suptitle(f"decoded: {decoded}")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(args.out)


if __name__ == "__main__":
    main()
