"""Still frames of `tdterm evaluate --video` films, side by side (the README's picture).

Usage: python docs/frames.py OUT.png LABEL=FILM.mp4 [LABEL=FILM.mp4 ...]
Each film gives one row (its label at the left): its first frame, its middle one and its last.
Needs the 'video' extra (imageio, imageio-ffmpeg) and matplotlib.
"""

from __future__ import annotations

import sys


def main() -> int:
    import imageio.v3 as iio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, films = sys.argv[1], [arg.split("=", 1) for arg in sys.argv[2:]]
    fig, axes = plt.subplots(len(films), 3, figsize=(3.5, 1.25 * len(films) + 0.1), squeeze=False, layout="constrained")
    for row, (label, path) in enumerate(films):
        frames = iio.imread(path)
        picks = sorted({0, len(frames) // 2, len(frames) - 1})
        while len(picks) < 3:
            picks.append(picks[-1])
        for col, index in enumerate(picks):
            ax = axes[row][col]
            ax.imshow(frames[index])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"frame {index + 1}/{len(frames)}", fontsize=8)
            if col == 0:
                ax.set_ylabel(label, fontsize=8)
    fig.savefig(out, dpi=200)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
