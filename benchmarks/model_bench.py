"""Size and CPU inference time of every SelfDeco variant.

    python benchmarks/model_bench.py                                  # ResNet-34, widths 1.0 and 0.25
    python benchmarks/model_bench.py --encoder resnet18 --widths 0.5 --sizes 320x240 --repeats 5

Prints one markdown row per (variant, width): parameters, multiply-adds
(:func:`selfdeco_lite.model.count_macs`, at the internally padded size) and the median and minimum
wall-clock time of a batch-1 forward pass in eval mode without gradients (``--repeats`` passes after
one warm-up pass), for each image size ``WxH``. The input is a random image with 1 % sparse depth
(the time does not depend on the values). On a shared machine the minimum is the more robust number
and ``--threads 1`` avoids waiting for a busy second core; read the times as indications.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from selfdeco_lite.model import VARIANTS, SelfDeco, count_macs, count_parameters
from selfdeco_lite.utils import markdown_header, markdown_row


def make_inputs(width: int, height: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(1, 3, height, width, generator=g)
    sparse = torch.where(torch.rand(1, 1, height, width, generator=g) < 0.01,
                         0.5 + 9 * torch.rand(1, 1, height, width, generator=g), torch.zeros(1, 1, height, width))
    return rgb, sparse


def time_forward(model: torch.nn.Module, width: int, height: int, repeats: int) -> tuple[float, float]:
    rgb, sparse = make_inputs(width, height)
    with torch.no_grad():
        model(rgb, sparse)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(rgb, sparse)
            times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--encoder", default="resnet34", choices=["resnet18", "resnet34"])
    ap.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.25])
    ap.add_argument("--sizes", nargs="+", default=["160x120", "320x240", "640x480"], help="WxH")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in a.sizes]
    print(f"# SelfDeco inference, {a.encoder}, batch 1, float32, CPU {a.threads} threads, torch {torch.__version__}")
    header = ["variant", "width", "params (M)", *(f"GMAC {w}x{h}" for w, h in sizes),
              *(f"ms {w}x{h} (median / min)" for w, h in sizes)]
    print(markdown_header(header))
    for width in a.widths:
        for variant in a.variants:
            torch.manual_seed(0)
            model = SelfDeco(variant, a.encoder, width=width).eval()
            macs = [count_macs(model, h, w) / 1e9 for w, h in sizes]
            ms = [time_forward(model, w, h, a.repeats) for w, h in sizes]
            cells = [variant, f"{width:g}", count_parameters(model) / 1e6, *macs,
                     *(f"{t * 1e3:.0f} / {b * 1e3:.0f}" for t, b in ms)]
            print(markdown_row(cells, digits=2), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
