"""Benchmark the fast PAC (``selfdeco_lite.pac.pac_conv2d``) against the direct unfold/einsum formulation.

    python benchmarks/pac_bench.py                      # CPU, default cases
    python benchmarks/pac_bench.py --device cuda        # GPU (times with synchronisation)
    python benchmarks/pac_bench.py --case 2,64,88,304,16 --repeats 9 --threads 1

For each case (B, C, H, W, Cg) -- input and output C channels, Cg guidance channels, 3x3 kernel:

1. **Equality**: outputs and the gradients w.r.t. x, guide, weight and bias of both methods agree
   to 1e-4 (float32; ``rtol = 1e-4``, ``atol = 1e-4 * max |reference|`` per tensor, since e.g. the
   weight gradient sums ~1e5 terms); the script stops if they do not. The column "max diff / max"
   is the worst ``max |fast - unfold| / max |unfold|`` over the five tensors.
2. **Time** of one forward + backward: median (and minimum) wall-clock over ``--repeats`` runs after a
   warm-up, the two methods interleaved so that load changes hit both alike. "GEMM floor" is the time
   of the three float32 matrix products that both methods must do (``W U``, ``gy U^T``, ``W^T gy``),
   alone, unchunked or in cache-warm chunks, whichever is faster; "bound" = unfold / floor is about
   the largest speed-up any implementation doing those products can reach. At batch 1 the unfold
   formulation's tensors fit in cache and its extra work is cheap, so the bound itself falls to ~4-5x.
3. **Peak memory** of one forward + backward above what was allocated before it (the inputs):
   on CPU the peak of the bytes held by torch's allocator, obtained by replaying the allocation and
   free events of the torch profiler (``profile_memory=True``) in time order -- ``tracemalloc`` does
   not see torch tensors. As a cross-check (``--rss``), each method also runs once in a fresh
   subprocess that reports its peak resident set size (``VmHWM``, reset before the run) minus its RSS
   before the run, which also counts allocator caching and fragmentation. On CUDA: ``torch.cuda.max_memory_allocated``.

The machine this runs on may be shared: read the times as indications and rerun on a quiet machine.
With all threads in use and another process on the cores, every parallel region waits for a
descheduled thread; the fast PAC issues a few hundred medium-sized operations (the unfold formulation
a few dozen huge ones), so it suffers much more from such oversubscription -- ``--threads 1`` gives
stable numbers on a busy machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import torch

from selfdeco_lite.pac import default_chunk, pac_conv2d, pac_conv2d_unfold
from selfdeco_lite.utils import markdown_header, markdown_row

METHODS = {"fast": pac_conv2d, "unfold": pac_conv2d_unfold}
# The case; KITTI-like: the 1/4-scale PAC of the network (64 depth channels) for the paper's KITTI input
# 1024x320 and for the usual 1216x352 crop, at batch 4 (a quarter of the paper's batch of 16), and at batch 1.
DEFAULT_CASES = [(4, 64, 48, 64, 16), (4, 64, 80, 256, 16), (4, 64, 88, 304, 16), (1, 64, 88, 304, 16)]


def make_inputs(case, device, seed=0):
    b, c, h, w, cg = case
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, c, h, w, generator=g)
    guide = torch.randn(b, cg, h, w, generator=g)
    weight = torch.randn(c, c, 3, 3, generator=g) / (3 * c ** 0.5)
    bias = torch.randn(c, generator=g)
    return [t.to(device).requires_grad_() for t in (x, guide, weight, bias)]


def run_once(fn, args, grad_y=None):
    for t in args:
        t.grad = None
    y = fn(*args)
    y.backward(torch.ones_like(y) if grad_y is None else grad_y)
    return y.detach()


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def check_equal(case, device):
    args = make_inputs(case, device)
    grad_y = torch.randn(args[0].shape, generator=torch.Generator().manual_seed(1)).to(device)  # C_out = C_in
    results = {}
    for name, fn in METHODS.items():
        y = run_once(fn, args, grad_y)
        results[name] = [y] + [t.grad.clone() for t in args]
    worst = 0.0
    for what, a, b in zip(["y", "x", "guide", "weight", "bias"], results["fast"], results["unfold"]):
        scale = float(b.abs().max())  # float32 sums over ~1e5 terms: compare relative to the tensor's scale
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * scale, msg=lambda m, what=what: f"{case} {what}: {m}")
        worst = max(worst, float((a - b).abs().max()) / scale)
    return worst


def time_methods(case, device, repeats):
    args = make_inputs(case, device)
    times = {name: [] for name in METHODS}
    for fn in METHODS.values():  # warm-up
        run_once(fn, args)
    sync(device)
    for _ in range(repeats):
        for name, fn in METHODS.items():
            t0 = time.perf_counter()
            run_once(fn, args)
            sync(device)
            times[name].append(time.perf_counter() - t0)
    return {n: (statistics.median(v), min(v)) for n, v in times.items()}


def gemm_floor(case, device, repeats):
    """A lower estimate of the float32 matrix-product time of one PAC forward+backward.

    Both methods compute ``y = W U``, ``dW = gy U^T`` and ``V = W^T gy`` with ``U`` (C*k*k, B*H*W). Timed
    alone, unchunked and in chunks of :func:`default_chunk` columns (as the fast path) with cache-warm
    operands (one chunk's operands reused, time scaled by the number of chunks); median after a warm-up,
    the faster of the two is reported. No implementation that does these products can be much faster,
    so ``unfold / floor`` bounds the speed-up.
    """
    b, c, h, w, cg = case
    n = b * h * w
    best = float("inf")
    for m in sorted({min(n, default_chunk(max(c, cg), 3, device)), n}):
        g = torch.Generator().manual_seed(0)
        wt, u, gy = (torch.randn(*s, generator=g).to(device) for s in ((c, 9 * c), (9 * c, m), (c, m)))
        # Bind this iteration's operands as defaults (each lambda is called only within this iteration).
        prods = (lambda wt=wt, u=u: wt @ u, lambda gy=gy, u=u: gy @ u.t(), lambda wt=wt, gy=gy: wt.t() @ gy)
        times = []
        for prod in prods:  # warm-up
            prod()
        for _ in range(repeats):
            sync(device)
            t0 = time.perf_counter()
            for prod in prods:
                prod()
            sync(device)
            times.append(time.perf_counter() - t0)
        best = min(best, statistics.median(times) * n / m)
    return best


def peak_bytes_profiler(fn, args):
    """Peak of the torch CPU allocator's live bytes during one forward+backward, above the start."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        run_once(fn, args)
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                    if e.name() == "[memory]" and e.device_type() == torch.autograd.DeviceType.CPU)
    live = peak = 0
    for _, nbytes in events:
        live += nbytes
        peak = max(peak, live)
    return peak


def peak_bytes_cuda(fn, args):
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    run_once(fn, args)
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated() - base


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def rss_child(method, case):
    """Run in a fresh process: peak RSS (VmHWM) during one forward+backward minus the RSS before it.

    The high-water mark is reset first (``echo 5 > /proc/self/clear_refs``, Linux >= 4.0), so the
    transient peak of ``import torch`` does not mask the run's own peak.
    """
    args = make_inputs(case, torch.device("cpu"))
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_kib("VmRSS")
    run_once(METHODS[method], args)
    print(json.dumps({"delta": max(0, _status_kib("VmHWM") - before) * 1024}))


def peak_bytes_rss(method, case, threads):
    cmd = [sys.executable, __file__, "--rss-child", method, "--case", ",".join(map(str, case)),
           "--threads", str(threads)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["delta"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--case", action="append", help=f"B,C,H,W,Cg (repeatable); default: {DEFAULT_CASES}")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--rss", action="store_true", help="also measure peak RSS in subprocesses (CPU)")
    ap.add_argument("--rss-child", choices=sorted(METHODS), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cases = [tuple(int(v) for v in c.split(",")) for c in a.case] if a.case else DEFAULT_CASES
    if a.rss_child:
        rss_child(a.rss_child, cases[0])
        return 0
    device = torch.device(a.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {a.threads} threads"
    print(f"# PAC forward+backward, 3x3 kernel, float32, {name}, torch {torch.__version__}")
    header = ["case (B, C, H, W, Cg)", "max diff / max", "fast ms (median/min)", "unfold ms (median/min)", "speed-up",
              "GEMM floor ms", "bound", "fast MiB", "unfold MiB", "memory ratio"]
    print(markdown_header(header + (["RSS fast / unfold MiB"] if a.rss else [])))
    for case in cases:
        worst = check_equal(case, device)
        t = time_methods(case, device, a.repeats)
        floor = gemm_floor(case, device, a.repeats)
        args = make_inputs(case, device)
        peak = peak_bytes_cuda if device.type == "cuda" else peak_bytes_profiler
        mem = {n: peak(fn, args) / 2 ** 20 for n, fn in METHODS.items()}
        cells = [case, f"{worst:.1e}", f"{t['fast'][0] * 1e3:.1f} / {t['fast'][1] * 1e3:.1f}",
                 f"{t['unfold'][0] * 1e3:.1f} / {t['unfold'][1] * 1e3:.1f}", f"{t['unfold'][0] / t['fast'][0]:.2f}x",
                 f"{floor * 1e3:.1f}", f"{t['unfold'][0] / floor:.1f}x", f"{mem['fast']:.1f}", f"{mem['unfold']:.1f}",
                 f"{mem['fast'] / mem['unfold']:.2f}"]
        if a.rss and device.type == "cpu":
            rss = {n: peak_bytes_rss(n, case, a.threads) / 2 ** 20 for n in METHODS}
            cells.append(f"{rss['fast']:.0f} / {rss['unfold']:.0f}")
        print(markdown_row(cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
