"""Draw the SelfDeco pipeline (the counterpart of the paper's Fig. 2) and write ``docs/pipeline.png``.

    python tools/pipeline_diagram.py                 # writes docs/pipeline.png
    python tools/pipeline_diagram.py --out other.png

Top: the depth-completion network that runs at test time (RGB + sparse depth -> dense depth).
Bottom: what training adds (poses from keypoints and PnP-RANSAC, inverse warping, the losses). Every box
carries the number of the notebook that builds it. Boxes show the paper's design; where this package
differs (XFeat instead of R2D2, the CPU recipe) the label says so in brackets, see
``docs/paper_vs_implementation.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# One colour per kind of box.
INPUT, NET, TRAIN, LOSS, EVAL = "#dbe9f6", "#fde2c8", "#d9f0d3", "#f6d5e5", "#e8e8e8"


class Diagram:
    """Boxes on a 0..100 x 0..62 canvas, arrows between their sides."""

    def __init__(self, width_in: float = 12.0, height_in: float = 7.4):
        self.fig = Figure(figsize=(width_in, height_in))
        self.ax = self.fig.add_axes((0, 0, 1, 1))
        self.ax.set_xlim(0, 100)
        self.ax.set_ylim(0, 62)
        self.ax.axis("off")
        self.boxes: dict[str, tuple[float, float, float, float]] = {}

    def box(self, key: str, x: float, y: float, w: float, h: float, text: str, colour: str,
            notebook: str | None = None, fontsize: float = 8.5) -> None:
        """A rounded box with lower-left corner (x, y); ``notebook`` ("05") is drawn as a badge."""
        self.ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.25,rounding_size=0.8",
                                         fc=colour, ec="0.25", lw=1.0))
        self.ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=fontsize, linespacing=1.25)
        if notebook:
            self.ax.text(x + w - 0.3, y + h - 0.2, notebook, ha="right", va="top", fontsize=7.5, color="white",
                         fontweight="bold", bbox=dict(boxstyle="round,pad=0.2", fc="#3a5f8f", ec="none"))
        self.boxes[key] = (x, y, w, h)

    def anchor(self, key: str, side: str, frac: float = 0.5) -> tuple[float, float]:
        """A point on a box side ("l", "r", "t", "b"), ``frac`` along it (left->right, bottom->top)."""
        x, y, w, h = self.boxes[key]
        pad = 0.25
        return {"l": (x - pad, y + frac * h), "r": (x + w + pad, y + frac * h),
                "t": (x + frac * w, y + h + pad), "b": (x + frac * w, y - pad)}[side]

    def arrow(self, a: tuple[float, float], b: tuple[float, float], text: str | None = None,
              rad: float = 0.0, style: str = "-", colour: str = "0.2", text_at: float = 0.5,
              text_offset: tuple[float, float] = (0.0, 0.8), fontsize: float = 7.5) -> None:
        self.ax.add_patch(FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=11, lw=1.1, color=colour,
                                          linestyle=style, connectionstyle=f"arc3,rad={rad}", shrinkA=0, shrinkB=0))
        if text:
            tx = a[0] + text_at * (b[0] - a[0]) + text_offset[0]
            ty = a[1] + text_at * (b[1] - a[1]) + text_offset[1]
            self.ax.text(tx, ty, text, ha="center", va="bottom", fontsize=fontsize, color=colour, style="italic")

    def polyline(self, points: list[tuple[float, float]], colour: str = "0.2", style: str = "-") -> None:
        """Straight segments ending in an arrow head (for routes around boxes)."""
        xs, ys = zip(*points)
        self.ax.plot(xs[:-1], ys[:-1], color=colour, lw=1.1, linestyle=style, solid_capstyle="butt")
        self.arrow(points[-2], points[-1], colour=colour, style=style)


def draw() -> Figure:
    d = Diagram()
    ax = d.ax

    # ------------------------------------------------------------------ network (test time)
    ax.text(1, 60.2, "Depth-completion network: what runs at test time", fontsize=11, fontweight="bold", va="top")
    ax.add_patch(FancyBboxPatch((13.2, 36.3), 68.3, 19.6, boxstyle="round,pad=0.3,rounding_size=1.2",
                                fc="none", ec="0.45", lw=1.0, linestyle="-."))
    ax.text(13.6, 56.4, "network (paper Fig. 4)", fontsize=7.5, color="0.35", va="bottom")
    ax.text(50.0, 60.0, "SelfDeco pipeline, after Choi et al. (ICRA 2021), Fig. 2", fontsize=8, color="0.35", va="top")

    d.box("rgb", 0.8, 47.0, 10.0, 6.0, "RGB image\n$I_t$", INPUT)
    d.box("sparse", 0.8, 38.0, 10.0, 6.8, "sparse depth $S_t$\n(LiDAR projection\nor 500 samples)", INPUT, "01")
    d.box("rgbenc", 15.0, 47.0, 16.0, 7.0, "RGB encoder\nResNet-34\n[cpu recipe: ResNet-18 / 4]", NET, "06")
    d.box("depthenc", 15.0, 37.5, 16.0, 7.4, "depth encoder\ndeep stack of sparse\nconvolutions (no mask norm.)",
          NET, "05")
    d.box("pac", 35.0, 37.5, 16.0, 7.4, "PAC fusion: image features\nguide the depth features\n"
          "(the PACs sit in the\ndepth encoder)", NET, "06")
    d.box("dec", 55.0, 41.5, 12.0, 8.0, "decoder\n(Ma et al. 2019)\ntransposed convs\n+ skips", NET, "06")
    d.box("sig", 70.0, 41.5, 10.0, 8.0, "sigmoid\n$\\to$ inverse\ndepth $\\hat d_t$", NET, "06")
    d.box("depth", 85.0, 41.5, 13.5, 8.0, "dense depth\n$\\hat D_t = 1 / \\hat d_t$\n(metres)", INPUT)
    d.box("eval", 85.0, 53.0, 13.5, 6.2, "evaluation vs gt\nRMSE, REL, $\\delta$\n(NYUv2, KITTI)", EVAL, "08")

    d.arrow(d.anchor("rgb", "r"), d.anchor("rgbenc", "l", 0.43))
    d.arrow(d.anchor("sparse", "r"), d.anchor("depthenc", "l"))
    d.arrow(d.anchor("depthenc", "r"), d.anchor("pac", "l"))
    d.arrow(d.anchor("rgbenc", "r", 0.5), d.anchor("pac", "t", 0.5), "guidance $f$", rad=-0.25,
            text_at=0.45, text_offset=(2.5, 0.6))
    d.arrow(d.anchor("rgbenc", "r", 0.8), d.anchor("dec", "t", 0.35), "RGB skips", rad=-0.15,
            text_at=0.5, text_offset=(0.0, 0.9))
    d.arrow(d.anchor("pac", "r"), d.anchor("dec", "l", 0.3))
    d.arrow(d.anchor("dec", "r"), d.anchor("sig", "l"))
    d.arrow(d.anchor("sig", "r"), d.anchor("depth", "l"))
    d.arrow(d.anchor("depth", "t"), d.anchor("eval", "b"))

    # ------------------------------------------------------------------ training
    ax.text(1, 32.0, "Self-supervised training: what training adds (no dense labels)", fontsize=11,
            fontweight="bold", va="top")
    ax.text(99, 32.0, "the loop, the recipes, a real run: notebook 07", fontsize=8.5, ha="right", va="top",
            color="#3a5f8f", fontweight="bold")

    d.box("frames", 0.8, 17.0, 12.0, 7.0, "adjacent frames\n$I_s$, $s \\in \\{t-1, t+1\\}$", INPUT)
    d.box("pose", 16.0, 16.0, 18.5, 9.0, "keypoints + matching\n+ PnP-RANSAC on $S_t$\n"
          "$\\to$ pose $T_{t\\to s}$ (metric)\n[paper: R2D2; here: XFeat]", TRAIN, "02")
    d.box("warp", 38.0, 16.0, 16.0, 9.0, "inverse warp\n"
          "$I'_t = I_s\\langle\\pi(K\\,T_{t\\to s}\\,\\hat D_t\\,K^{-1}x)\\rangle$\nbilinear sampling", TRAIN, "03")
    d.box("photo", 58.0, 16.0, 18.0, 9.0, "photometric loss\n$0.85\\,\\frac{1-\\mathrm{SSIM}}{2} + 0.15\\,L_1$\n"
          "against $I_t$: min over sources,\nauto-mask", LOSS, "04")
    d.box("sparseloss", 38.0, 4.5, 16.0, 7.0, "sparse-depth loss\n$\\sum_{\\Omega} |\\hat D_t - S_t|$ (L1)", LOSS, "04")
    d.box("smooth", 58.0, 4.5, 18.0, 7.0,
          "edge-aware smoothness of\n$\\hat d_t / \\overline{\\hat d_t}$, weighted by $I_t$'s edges", LOSS, "04")
    d.box("total", 80.5, 9.0, 18.0, 12.0, "total loss\n$L_{photo}$\n$+ \\lambda_d L_{depth}$ ($\\lambda_d = 0.001$)\n"
          "$+ \\lambda_s L_{smooth}$ ($\\lambda_s = 0.1$)", LOSS, "04")

    d.arrow(d.anchor("frames", "r"), d.anchor("pose", "l"))
    d.arrow(d.anchor("pose", "r"), d.anchor("warp", "l"))
    d.arrow(d.anchor("warp", "r"), d.anchor("photo", "l"), "$I'_t$", text_offset=(0, 0.6))
    d.arrow(d.anchor("photo", "r"), d.anchor("total", "l", 0.75))
    d.arrow(d.anchor("smooth", "r"), d.anchor("total", "l", 0.2))
    d.polyline([d.anchor("sparseloss", "b", 0.5), (46.0, 2.2), (96.0, 2.2), (96.0, 8.75)])
    # inputs of the training branch
    d.polyline([d.anchor("sparse", "b", 0.5), (5.8, 28.5), (25.25, 28.5), d.anchor("pose", "t", 0.5)])
    d.polyline([(5.8, 28.5), (2.2, 28.5), (2.2, 8.0), (37.75, 8.0)], colour="0.2")
    ax.text(30.0, 8.4, "$S_t$", fontsize=7.5, style="italic", color="0.2")
    # the prediction feeds the warp, the sparse loss and the smoothness
    d.polyline([d.anchor("depth", "b", 0.5), (91.75, 34.0), (46.0, 34.0), d.anchor("warp", "t", 0.5)],
               colour="#b0412e")
    ax.text(60.0, 34.4, "$\\hat D_t$, $\\hat d_t$ (every scale)", fontsize=7.5, color="#b0412e", style="italic")
    d.polyline([(46.0, 34.0), (36.0, 34.0), (36.0, 13.0), (46.0, 13.0), d.anchor("sparseloss", "t", 0.5)],
               colour="#b0412e")
    d.polyline([(56.0, 13.0), (67.0, 13.0), d.anchor("smooth", "t", 0.5)], colour="#b0412e")
    ax.plot([46.0, 56.0], [13.0, 13.0], color="#b0412e", lw=1.1)
    # backpropagation
    d.polyline([d.anchor("total", "t", 0.5), (89.5, 27.5), (40.0, 27.5), (40.0, 36.0)], colour="#3a5f8f", style="--")
    ax.text(65.0, 27.9, "gradients train the network (backpropagation)", fontsize=7.5, color="#3a5f8f",
            style="italic", ha="center")

    # legend
    ax.text(1, 0.6, "Blue badge = notebook number.  Square brackets: where this package differs from the paper "
            "(docs/paper_vs_implementation.md).", fontsize=7.5, color="0.3")
    return d.fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "pipeline.png", help="PNG to write")
    parser.add_argument("--dpi", type=int, default=100)
    args = parser.parse_args(argv)
    fig = draw()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".png.tmp")
    fig.savefig(tmp, dpi=args.dpi, format="png")
    tmp.replace(args.out)
    print(f"{args.out}: {args.out.stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
