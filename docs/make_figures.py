"""Draw docs/conventions.png: the vertical frame, the ROI and the grid indexing.

    python docs/make_figures.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from bevgs.frames import ANCHOR_Y_RANGE, GEOMETRY_GRID, REF_PLANE_Y, ROI_X, ROI_Z  # noqa: E402


def main():
    g = GEOMETRY_GRID
    fig, (side, top) = plt.subplots(1, 2, figsize=(11, 4.8), gridspec_kw={"width_ratios": [1.6, 1]})
    # side view: z forward to the right, y down (drawn downwards)
    side.plot([0, 8], [REF_PLANE_Y, REF_PLANE_Y], "k-", lw=1)
    side.text(7.9, REF_PLANE_Y - 0.03, "reference plane y = 1.1 m (h = 0)", ha="right", va="bottom")
    side.fill_between(list(ROI_Z), *ANCHOR_Y_RANGE, color="#8fd3ff", alpha=0.5, label="voxel anchors y in [0.9, 1.3]")
    side.plot(list(ROI_Z), [REF_PLANE_Y] * 2, color="#e4572e", lw=4, label="ROI z in [2.16, 7.08] m")
    side.plot(0, 0, "ks", ms=9)
    pitch = np.deg2rad(19)
    side.annotate("", xy=(2.5 * np.cos(pitch), 2.5 * np.sin(pitch)), xytext=(0, 0),
                  arrowprops=dict(arrowstyle="->", lw=1.5))
    side.text(0.1, -0.12, "left camera = origin\noptical axis pitched down (pitch > 0)", va="bottom")
    side.annotate("", xy=(1.0, 0), xytext=(0, 0), arrowprops=dict(arrowstyle="->", color="g"))
    side.text(1.02, 0.0, "z (forward)", color="g", va="center")
    side.annotate("", xy=(0, 0.5), xytext=(0, 0), arrowprops=dict(arrowstyle="->", color="g"))
    side.text(0.03, 0.5, "y (down)", color="g")
    side.set_xlim(-0.3, 8)
    side.set_ylim(1.5, -0.4)
    side.set_xlabel("z (m)")
    side.set_ylabel("y (m)")
    side.set_title("vertical frame, side view (not to scale): h = 110 - 100 y cm")
    side.legend(loc="lower left", fontsize=8)
    # top view of the grid
    for x in np.linspace(g.x_min, g.x_max, g.nx // 8 + 1):
        top.plot([x, x], [g.z_min, g.z_max], color="0.8", lw=0.5)
    for z in np.linspace(g.z_min, g.z_max, g.nz // 8 + 1):
        top.plot([g.x_min, g.x_max], [z, z], color="0.8", lw=0.5)
    top.add_patch(plt.Rectangle((g.x_min, g.z_max - g.cell), g.cell * 4, g.cell * 4, color="#e4572e"))
    top.text(g.x_min + 0.15, g.z_max - 0.1, "row 0, col 0\n(far left)", va="top", fontsize=8)
    top.text(g.x_max - 0.05, g.z_min + 0.08, "row 163, col 63\n(near right)", ha="right", fontsize=8)
    top.plot(0, 0.0, "ks", ms=8, clip_on=False)
    top.text(0.08, 0.05, "camera (origin)", fontsize=8)
    top.set_xlim(ROI_X[0] - 0.3, ROI_X[1] + 0.3)
    top.set_ylim(0, ROI_Z[1] + 0.2)
    top.set_aspect("equal")
    top.set_xlabel("x (m, right)")
    top.set_ylabel("z (m, forward)")
    top.set_title("elevation map [164, 64]: 3 cm cells")
    fig.tight_layout()
    out = Path(__file__).parent / "conventions.png"
    fig.savefig(out, dpi=110)
    print(out)


if __name__ == "__main__":
    main()
