"""The self-supervised losses of SelfDeco (Choi et al., ICRA 2021, Sec. III-B), after Monodepth2.
Notebook: 04_photometric_losses.

.. math:: L_{tot} = L_{photo} + \\lambda_d L_{depth} + \\lambda_s L_{smooth},
          \\qquad \\lambda_d = 0.001, \\; \\lambda_s = 0.1

* :func:`ssim`, :func:`photometric` -- ``L_ph = alpha (1 - SSIM)/2 + (1 - alpha) |I_t - I'_t|`` (alpha = 0.85),
  Monodepth2's 3x3 box-window SSIM.
* :func:`min_reprojection` -- per-pixel minimum over source frames plus the auto-mask, deterministic.
* :func:`sparse_depth_loss` -- L1 to the sparse input where it has a measurement.
* :func:`smoothness` -- edge-aware smoothness of the mean-normalised inverse depth.
* :func:`total_loss` -- everything together, multi-scale, with per-sample / per-source pose validity.

No randomness anywhere: Monodepth2's ``randn * 1e-5`` tie-break is replaced by a strict ``<`` with a
small tolerance (ties are masked out).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from .geometry import check_shape, resize_intrinsics
from .warp import inverse_warp_multi

__all__ = [
    "AUTOMASK_TOL",
    "SSIM_C1",
    "SSIM_C2",
    "box_mean3",
    "ssim",
    "erode_valid",
    "photometric",
    "Reprojection",
    "min_reprojection",
    "sparse_depth_loss",
    "smoothness",
    "total_loss",
]

AUTOMASK_TOL = 2e-4
"""The auto-mask's default tie tolerance: twice the float32 round-off of an identity warp (~1e-4), so a
static camera is still masked, while on real and synthetic training targets it masks almost nothing
else (the measurement is in ``benchmarks/README.md``)."""

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _check_same(x: Tensor, y: Tensor, name_x: str, name_y: str) -> None:
    check_shape(x, ["B", "C", "H", "W"], name_x)
    if not isinstance(y, Tensor) or y.shape != x.shape:
        got = tuple(y.shape) if isinstance(y, Tensor) else type(y).__name__
        raise ValueError(f"{name_y}: expected the shape of {name_x}, {tuple(x.shape)}, got {got}")


# ----------------------------------------------------------------------------- photometric


def box_mean3(t: Tensor) -> Tensor:
    """3x3 box mean without padding: (..., H, W) -> (..., H-2, W-2), ``out[i, j] = mean(t[i:i+3, j:j+3])``.

    The same numbers as ``F.avg_pool2d(t, 3, stride=1)`` up to rounding, computed separably (three
    shifted row sums, then three column sums), because ``avg_pool2d``'s backward is slow on CPU
    (the speed-up is in ``benchmarks/README.md``).
    """
    rows = t[..., :, :-2] + t[..., :, 1:-1] + t[..., :, 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel SSIM index with a 3x3 box window (Monodepth2's ``SSIM`` layer, before ``(1-.)/2``).

    .. math:: \\mathrm{SSIM} = \\frac{(2\\mu_x\\mu_y + C_1)(2\\sigma_{xy} + C_2)}
                                     {(\\mu_x^2 + \\mu_y^2 + C_1)(\\sigma_x^2 + \\sigma_y^2 + C_2)}

    ``mu``, ``sigma`` are 3x3 box means over a reflection-padded image (``sigma_x^2 = E[x^2] - mu_x^2``,
    ``sigma_xy = E[xy] - mu_x mu_y``), ``C1 = 0.01^2``, ``C2 = 0.03^2`` (data range 1). The box mean is
    :func:`box_mean3` (Monodepth2's ``AvgPool2d(3, 1)``, computed separably).

    Args:
        x, y: (B, C, H, W) images in [0, 1], H, W >= 2.

    Returns:
        (B, C, H, W) SSIM index map in about [-1, 1] (1 = identical neighbourhoods).

    >>> ssim(torch.zeros(2, 3, 4, 5), torch.zeros(2, 3, 4, 5)).shape
    torch.Size([2, 3, 4, 5])
    """
    _check_same(x, y, "x", "y")
    if min(x.shape[-2:]) < 2:
        raise ValueError(f"ssim: reflection padding needs H, W >= 2, got {tuple(x.shape[-2:])}")
    xp, yp = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    pool = box_mean3
    mu_x, mu_y = pool(xp), pool(yp)
    sigma_x = pool(xp * xp) - mu_x**2
    sigma_y = pool(yp * yp) - mu_y**2
    sigma_xy = pool(xp * yp) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def erode_valid(valid: Tensor) -> Tensor:
    """(B, 1, H, W) bool -> bool: true where every pixel of the 3x3 window (inside the image) is valid.

    SSIM's 3x3 window reads the neighbours of a pixel; where a warp leaves a neighbour invalid (out of
    view, filled with 0), a *perfect* warp still gives a large error at the valid pixel next to it, so
    those pixels must not count. Windows are clipped at the image border (where SSIM reflects).
    """
    check_shape(valid, ["B", "C", "H", "W"], "valid")
    v = F.pad(valid.bool(), (1, 1, 1, 1), value=True)  # outside the image: no constraint
    rows = v[..., :, :-2] & v[..., :, 1:-1] & v[..., :, 2:]
    return rows[..., :-2, :] & rows[..., 1:-1, :] & rows[..., 2:, :]


def photometric(x: Tensor, y: Tensor, alpha: float = 0.85) -> Tensor:
    """Per-pixel photometric error (the paper's ``L_ph``, Monodepth2's ``compute_reprojection_loss``).

    .. math:: L_{ph} = \\alpha \\, \\overline{\\mathrm{clamp}\\big(\\tfrac{1 - \\mathrm{SSIM}(x, y)}{2}, 0, 1\\big)}
                       + (1 - \\alpha) \\, \\overline{|x - y|}

    where the bars are means over the C channels.

    Args:
        x, y: (B, C, H, W) images in [0, 1] (target and synthesised target).
        alpha: SSIM weight in [0, 1]; 0.85 in the paper.

    Returns:
        (B, 1, H, W) error, 0 for identical images.

    >>> photometric(torch.zeros(2, 3, 4, 5), torch.ones(2, 3, 4, 5)).shape
    torch.Size([2, 1, 4, 5])
    """
    _check_same(x, y, "x", "y")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha: expected a weight in [0, 1], got {alpha}")
    l1 = (x - y).abs().mean(1, keepdim=True)
    if alpha == 0.0:
        return l1
    dssim = ((1 - ssim(x, y)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * dssim + (1 - alpha) * l1


# The training objective's photometric errors, fast on CPU. Images are reflection-padded to (H+2, W+2) and
# laid out flat, one after the other, followed by 2 (W+2) + 2 zeros; a 3x3 box mean is then a sum of nine
# shifted contiguous 1-D slices (``_box3_flat``), and every elementwise step of SSIM runs on contiguous
# memory over the whole padded grid. Entries at padded rows/columns (r >= H or c >= W of the grid) are
# meaningless and are cut off at the end (forward) or get zero gradient (backward).


def _box3_flat(f: Tensor, wp: int, n: int) -> Tensor:
    """``out[i] = mean(f[i + a wp + b] for a, b in 0..2)`` for ``i < n``; ``f`` 1-D with >= n + 2 wp + 2 entries.

    On padded images of width ``wp`` laid out flat this is :func:`box_mean3` (same summation order)."""
    m = n + 2 * wp
    rows = f[:m] + f[1:m + 1]
    rows += f[2:m + 2]
    out = rows[:n] + rows[wp:wp + n]
    out += rows[2 * wp:2 * wp + n]
    return out.div_(9)


def _reflect_pad_flat(x: Tensor) -> Tensor:
    """(N, H, W) -> 1-D: ``F.pad(x, (1, 1, 1, 1), mode="reflect")`` flattened, then 2 (W+2) + 2 zeros."""
    n, h, w = x.shape
    hp, wp = h + 2, w + 2
    buf = x.new_empty(n * hp * wp + 2 * wp + 2)
    grid = buf[:n * hp * wp].view(n, hp, wp)
    grid[:, 1:-1, 1:-1] = x
    grid[:, 0, 1:-1] = x[:, 1]
    grid[:, -1, 1:-1] = x[:, -2]
    grid[:, :, 0] = grid[:, :, 2]
    grid[:, :, -1] = grid[:, :, -3]
    buf[n * hp * wp:].zero_()
    return buf


def _with_tail(t: Tensor, tail: int, front: bool = False) -> Tensor:
    """1-D ``t`` followed (or, ``front=True``, preceded) by ``tail`` zeros."""
    z = t.new_zeros(tail)
    return torch.cat([z, t] if front else [t, z])


def _reflect_pad_adjoint(gp: Tensor) -> Tensor:
    """The adjoint of ``F.pad(x, (1, 1, 1, 1), mode="reflect")``: (..., H+2, W+2) -> (..., H, W)."""
    cols = gp[..., :, 1:-1].clone()  # padded column 0 is column 1 of x, padded column W+1 is column W-2
    cols[..., :, 1] += gp[..., :, 0]
    cols[..., :, -2] += gp[..., :, -1]
    g = cols[..., 1:-1, :].clone()  # the same for the rows
    g[..., 1, :] += cols[..., 0, :]
    g[..., -2, :] += cols[..., -1, :]
    return g


class _Target(NamedTuple):
    """What :func:`photometric` needs of the target ``y`` (B, C, H, W), computed once for all its comparisons.

    ``yp`` is the padded-flat target (B*C*P + 2 (W+2) + 2 entries, ``P = (H+2)(W+2)``); ``mu``, ``mu2_c1``
    (``mu_y^2 + C1``) and ``var_c2`` (``sigma_y^2 + C2``) are (B*C*P,) on the padded grid."""

    y: Tensor
    yp: Tensor
    mu: Tensor
    mu2_c1: Tensor
    var_c2: Tensor


def _target_stats(y: Tensor) -> _Target:
    with torch.no_grad():
        b, c, h, w = y.shape
        n, wp = b * c * (h + 2) * (w + 2), w + 2
        yp = _reflect_pad_flat(y.reshape(b * c, h, w))
        mu, eyy = _box3_flat(yp, wp, n), _box3_flat(yp * yp, wp, n)
        mu2 = mu * mu
        return _Target(y, yp, mu, mu2 + SSIM_C1, eyy - mu2 + SSIM_C2)


def _channel_mean(t: Tensor) -> Tensor:
    """(G, B, C, h, w) -> (G, B, h, w) mean over C, as a sum of slices (a reduction over a middle
    dimension is several times slower on CPU)."""
    total = t[:, :, 0]
    for i in range(1, t.shape[2]):
        total = total + t[:, :, i]
    return total / t.shape[2]


def _photometric_forward(x: Tensor, target: _Target, alpha: float) -> tuple[Tensor, tuple[Tensor, ...]]:
    """(G, B, C, H, W) -> ((G, B, H, W) :func:`photometric` errors against ``target``, what backward needs)."""
    g, b, c, h, w = x.shape
    l1 = _channel_mean((x - target.y).abs())
    if alpha == 0.0:
        return l1, (x,)
    hp, wp = h + 2, w + 2
    nb = b * c * hp * wp  # one group, padded
    n, tail = g * nb, 2 * wp + 2
    xp = _reflect_pad_flat(x.reshape(g * b * c, h, w))
    xy = x.new_empty(n + tail)
    torch.mul(xp[:n].view(g, nb), target.yp[:nb], out=xy[:n].view(g, nb))
    xy[n:].zero_()
    view = lambda t: t.view(g, nb)  # noqa: E731  # broadcasts against the target's (nb,)
    mu_x, exx, exy = view(_box3_flat(xp, wp, n)), view(_box3_flat(xp * xp, wp, n)), view(_box3_flat(xy, wp, n))
    mxy = mu_x * target.mu
    big_a = 2 * mxy + SSIM_C1
    big_b = 2 * (exy - mxy) + SSIM_C2
    mu_x2 = mu_x * mu_x
    big_c = mu_x2 + target.mu2_c1
    big_d = exx - mu_x2 + target.var_c2
    inv_den = 1 / (big_c * big_d)
    s = big_a * big_b * inv_den
    dssim = (1 - s) / 2
    dssim_px = _channel_mean(dssim.clamp(0, 1).view(g, b, c, hp, wp)[..., :h, :w])
    err = alpha * dssim_px + (1 - alpha) * l1
    return err, (x, xp, mu_x, big_a, big_b, big_c, big_d, inv_den, s, dssim)


class _PhotometricToTarget(torch.autograd.Function):
    """:func:`photometric` of G groups of B images against one target, with a hand-written backward.

    ``x`` is (G, B, C, H, W) and is compared with ``target.y`` (B, C, H, W) in every group; the target's
    statistics come precomputed (:func:`_target_stats`) and are not differentiated. Forward: the three
    box means of the SSIM window over ``x`` (``mu_x``, ``E[x^2]``, ``E[xy]``), then
    ``S = A B' / (C' D)`` with ``A = 2 mu_x mu_y + C1``, ``B' = 2 (E[xy] - mu_x mu_y) + C2``,
    ``C' = mu_x^2 + mu_y^2 + C1``, ``D = sigma_x^2 + sigma_y^2 + C2``. Backward, for ``g_S = dL/dS``:

    .. math:: \\frac{\\partial L}{\\partial \\mu_x} = 2 g_S \\Big(\\mu_y \\frac{B' - A}{C' D}
              - \\mu_x S \\big(\\tfrac{1}{C'} - \\tfrac{1}{D}\\big)\\Big), \\quad
              \\frac{\\partial L}{\\partial E[x^2]} = -\\frac{g_S S}{D}, \\quad
              \\frac{\\partial L}{\\partial E[xy]} = \\frac{2 g_S A}{C' D}

    carried back through the box means (their adjoint: the box mean of the gradient preceded by
    ``2 (W+2) + 2`` zeros) and the reflection padding, plus the L1 term's ``sign(x - y)``. It equals
    autograd through :func:`photometric` up to float round-off (tested), with a fraction of its work.
    """

    @staticmethod
    def forward(ctx, x: Tensor, target: _Target, alpha: float) -> Tensor:  # type: ignore[override]
        err, saved = _photometric_forward(x, target, alpha)
        ctx.save_for_backward(*saved)
        ctx.conf = (target, alpha)
        return err

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        target, alpha = ctx.conf
        x = ctx.saved_tensors[0]
        g, b, c, h, w = x.shape
        grad_x = ((1 - alpha) / c) * grad.unsqueeze(2) * torch.sign(x - target.y)
        if alpha == 0.0:
            return grad_x, None, None
        _, xp, mu_x, big_a, big_b, big_c, big_d, inv_den, s, dssim = ctx.saved_tensors
        hp, wp = h + 2, w + 2
        nb = b * c * hp * wp
        n, tail = g * nb, 2 * wp + 2
        gp = grad.new_zeros(g, b, 1, hp, wp)  # zero at the padded rows/columns: they get no gradient
        gp[..., 0, :h, :w] = grad * (-alpha / (2 * c))
        g_s = (gp * ((dssim >= 0) & (dssim <= 1)).view(g, b, c, hp, wp)).view(g, nb)  # clamp passes 0 <= . <= 1
        gsi = g_s * inv_den
        gss = g_s * s
        g_mu = 2 * (gsi * target.mu * (big_b - big_a) - gss * mu_x * (1 / big_c - 1 / big_d))
        adjoint = lambda t: _box3_flat(_with_tail(t.view(-1), tail, front=True), wp, n).view(g, nb)  # noqa: E731
        grad_xp = adjoint(g_mu) + 2 * xp[:n].view(g, nb) * adjoint(-gss / big_d) \
            + target.yp[:nb] * adjoint(2 * gsi * big_a)
        grad_x += _reflect_pad_adjoint(grad_xp.view(g, b, c, hp, wp))
        return grad_x, None, None


def _photometric_to_target(x: Tensor, target: _Target, alpha: float) -> Tensor:
    """(G, B, C, H, W) images -> (G, B, H, W) :func:`photometric` errors against the target (``alpha`` > 0:
    with SSIM), differentiable with respect to ``x``."""
    if x.requires_grad and torch.is_grad_enabled():
        return _PhotometricToTarget.apply(x, target, alpha)
    with torch.no_grad():
        return _photometric_forward(x, target, alpha)[0]


# ----------------------------------------------------------------------------- min-reprojection


class Reprojection(NamedTuple):
    """Result of :func:`min_reprojection`.

    Attributes:
        loss: (B, 1, H, W) per-pixel photometric error to optimise (min or mean over usable sources;
            0 where no source is usable). Multiply by ``mask`` before averaging.
        mask: (B, 1, H, W) bool, pixels that take part in the loss (the auto-mask, and "valid in some
            source").
        source: (B, 1, H, W) int64 index of the source that gave the minimum, -1 where none is usable;
            ``None`` with ``reduce="mean"``.
    """

    loss: Tensor
    mask: Tensor
    source: Tensor | None


def _stack_errors(errors: Tensor | Sequence[Tensor], name: str) -> Tensor:
    """Lists of S (B,1,H,W), or stacked (B,S,H,W) / (B,S,1,H,W) -> (B,S,H,W)."""
    if isinstance(errors, Tensor):
        if errors.dim() == 5:
            check_shape(errors, ["B", "S", 1, "H", "W"], name)
            return errors[:, :, 0]
        check_shape(errors, ["B", "S", "H", "W"], name)
        return errors
    if not isinstance(errors, (list, tuple)) or len(errors) == 0:
        raise ValueError(f"{name}: expected a non-empty list of (B, 1, H, W) tensors or a (B, S, H, W) tensor, "
                         f"got {errors!r:.80}")
    for i, e in enumerate(errors):
        check_shape(e, ["B", 1, "H", "W"], f"{name}[{i}]")
        if e.shape != errors[0].shape:
            raise ValueError(f"{name}[{i}]: expected shape {tuple(errors[0].shape)} like {name}[0], "
                             f"got {tuple(e.shape)}")
    return torch.cat(list(errors), dim=1)


def _stack_valid(valid, like: Tensor, name: str) -> Tensor:
    if valid is None:
        return torch.ones_like(like, dtype=torch.bool)
    v = _stack_errors(valid, name)
    if v.shape != like.shape:
        raise ValueError(f"{name}: expected (B, S, H, W) = {tuple(like.shape)} after stacking, got {tuple(v.shape)}")
    return v.bool()


def _reduce(err: Tensor, valid: Tensor, reduce: str) -> tuple[Tensor, Tensor, Tensor | None]:
    """(B,S,H,W) errors over usable entries -> (B,1,H,W) value, any-usable, argmin (or None)."""
    any_valid = valid.any(1, keepdim=True)
    if reduce == "min":
        best, idx = torch.where(valid, err, torch.full_like(err, float("inf"))).min(1, keepdim=True)
        return torch.where(any_valid, best, torch.zeros_like(best)), any_valid, torch.where(any_valid, idx, -1)
    n = valid.sum(1, keepdim=True).clamp(min=1)
    total = torch.where(valid, err, torch.zeros_like(err)).sum(1, keepdim=True)
    return total / n, any_valid, None


def min_reprojection(
    warped_errors: Tensor | Sequence[Tensor],
    identity_errors: Tensor | Sequence[Tensor] | None = None,
    valid: Tensor | Sequence[Tensor] | None = None,
    identity_valid: Tensor | Sequence[Tensor] | None = None,
    reduce: str = "min",
    tie_tol: float = AUTOMASK_TOL,
) -> Reprojection:
    """Per-pixel minimum reprojection over source frames, with Monodepth2's auto-mask.

    .. math:: L(p) = \\min_s L_{ph}(I_t, I'_{s \\to t})(p), \\qquad
              \\mu(p) = \\big[\\min_s L_{ph}(I_t, I'_{s\\to t})(p) < \\min_s L_{ph}(I_t, I_s)(p) - \\tau\\big]

    The auto-mask ``mu`` keeps a pixel only where some warped source explains the target *strictly*
    better than every unwarped (identity) source, by more than ``tau = tie_tol``:
    ``min_warped < min_identity - tie_tol``. **Tie rule:** a tie (equal up to ``tie_tol``) counts as
    "not better", so the pixel is masked out -- e.g. two identical frames, a static camera (an identity
    pose reproduces the unwarped source up to float round-off, ~1e-4 in float32; hence the default
    :data:`AUTOMASK_TOL` = 2e-4), or a uniform region that looks the same warped or not. This is
    deterministic (Monodepth2 adds ``randn * 1e-5`` to the identity errors instead, which keeps a random
    half of the ties).

    Inputs are either lists of S tensors (B, 1, H, W) (one per source) or stacked (B, S, H, W) or
    (B, S, 1, H, W) tensors. ``identity_errors`` may have a different number of sources.

    Args:
        warped_errors: photometric errors of the warped sources against the target.
        identity_errors: photometric errors of the *unwarped* sources against the target; ``None``
            disables auto-masking.
        valid: optional bool, same layout as ``warped_errors``: where a warped error is usable (e.g. the
            warp's ``valid``: in front of and inside the source; false for a whole source whose pose
            failed). Unusable entries never win the minimum. A pixel usable in **no** source gets
            ``loss = 0``, ``mask = False`` and ``source = -1``.
        identity_valid: optional bool, same layout as ``identity_errors``: identity entries to ignore
            (e.g. a source whose pose failed). With none usable, the auto-mask keeps the pixel.
        reduce: ``"min"`` (the paper) or ``"mean"`` (Monodepth2's ``--avg_reprojection``: the mean over
            usable sources, compared with the mean of the usable identity errors).
        tie_tol: how much a warped error must beat the identity error by (>= 0); 0 gives a plain ``<``.

    Returns:
        :class:`Reprojection` ``(loss, mask, source)``, each (B, 1, H, W).

    >>> rep = min_reprojection(torch.zeros(2, 3, 4, 5), identity_errors=torch.ones(2, 3, 4, 5))
    >>> rep.loss.shape, rep.mask.shape, rep.source.shape
    (torch.Size([2, 1, 4, 5]), torch.Size([2, 1, 4, 5]), torch.Size([2, 1, 4, 5]))
    """
    if reduce not in ("min", "mean"):
        raise ValueError(f"reduce: expected 'min' or 'mean', got {reduce!r}")
    if not tie_tol >= 0:
        raise ValueError(f"tie_tol: expected a tolerance >= 0, got {tie_tol}")
    err = _stack_errors(warped_errors, "warped_errors")
    loss, mask, source = _reduce(err, _stack_valid(valid, err, "valid"), reduce)
    if identity_errors is not None:
        ident = _stack_errors(identity_errors, "identity_errors")
        if ident.shape[0] != err.shape[0] or ident.shape[2:] != err.shape[2:]:
            raise ValueError(
                f"identity_errors: expected (B, S', H, W) with B, H, W of warped_errors {tuple(err.shape)}, "
                f"got {tuple(ident.shape)}"
            )
        ident_valid = _stack_valid(identity_valid, ident, "identity_valid")
        ident_best, ident_any, _ = _reduce(ident, ident_valid, reduce)
        mask = mask & (~ident_any | (loss < ident_best - tie_tol))
    return Reprojection(loss, mask, source)


# ----------------------------------------------------------------------------- sparse depth, smoothness


def sparse_depth_loss(depth: Tensor, sparse: Tensor, reduction: str = "sum") -> Tensor:
    """L1 between predicted depth and the sparse input over the measured pixels ``Omega = {S > 0}``.

    .. math:: L_{depth} = \\sum_{x \\in \\Omega} |\\hat D_t(x) - S_t(x)|

    Normalisation (``reduction``):

    * ``"sum"`` (default, paper-exact): the sum over each image's measured pixels, then the mean over
      the batch. The paper's ``lambda_d = 0.001`` was tuned for this sum, so it is the default; note it
      grows with the number of measurements (``lambda_d * sum`` = ``0.5 * mean`` for 500 points).
    * ``"mean"``: the mean over all measured pixels of the batch (metres per measurement), independent
      of density and resolution; pair it with ``lambda_d ~ 0.001 * N`` for ``N`` points per image to keep
      the paper's balance.

    An image (batch) without measurements contributes 0.

    Args:
        depth: (B, 1, H, W) predicted depth, metres.
        sparse: (B, 1, H, W) sparse depth, metres, 0 = no measurement.
        reduction: ``"sum"`` or ``"mean"``.

    Returns:
        0-dim tensor.

    >>> sparse_depth_loss(torch.ones(2, 1, 4, 5), torch.zeros(2, 1, 4, 5)).shape
    torch.Size([])
    """
    check_shape(depth, ["B", 1, "H", "W"], "depth")
    check_shape(sparse, ["B", 1, "H", "W"], "sparse")
    if depth.shape != sparse.shape:
        raise ValueError(f"sparse: expected the shape of depth {tuple(depth.shape)}, got {tuple(sparse.shape)}")
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction: expected 'sum' or 'mean', got {reduction!r}")
    measured = sparse > 0
    err = torch.where(measured, (depth - sparse).abs(), torch.zeros_like(depth))
    if reduction == "sum":
        return err.sum(dim=(1, 2, 3)).mean()
    return err.sum() / measured.sum().clamp(min=1)


def smoothness(inv_depth: Tensor, image: Tensor) -> Tensor:
    """Edge-aware smoothness of the mean-normalised inverse depth (Monodepth2's ``get_smooth_loss``).

    .. math:: L_{smooth} = \\overline{|\\partial_x d^*| e^{-\\overline{|\\partial_x I|}}}
                         + \\overline{|\\partial_y d^*| e^{-\\overline{|\\partial_y I|}}}, \\qquad
              d^* = d / (\\bar d + 10^{-7})

    ``d`` is the inverse depth, ``bar d`` its mean over each image, ``partial`` forward differences,
    the inner bars channel means of the image gradient and the outer bars means over the batch and all
    difference positions. Dividing by the mean makes the term invariant to the depth scale.

    Args:
        inv_depth: (B, 1, H, W) inverse depth (1/m), positive.
        image: (B, C, H, W) the image at the same size, in [0, 1].

    Returns:
        0-dim tensor; 0 for a constant inverse depth.

    >>> smoothness(torch.ones(2, 1, 4, 5), torch.zeros(2, 3, 4, 5)).shape
    torch.Size([])
    """
    check_shape(inv_depth, ["B", 1, "H", "W"], "inv_depth")
    check_shape(image, ["B", "C", "H", "W"], "image")
    if image.shape[0] != inv_depth.shape[0] or image.shape[-2:] != inv_depth.shape[-2:]:
        raise ValueError(f"image: expected (B, C, H, W) matching inv_depth {tuple(inv_depth.shape)}, "
                         f"got {tuple(image.shape)}")
    if min(inv_depth.shape[-2:]) < 2:
        raise ValueError(f"smoothness: needs H, W >= 2, got {tuple(inv_depth.shape[-2:])}")
    d = inv_depth / (inv_depth.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx = (d[..., :, :-1] - d[..., :, 1:]).abs()
    dy = (d[..., :-1, :] - d[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


# ----------------------------------------------------------------------------- total


def _check_total_inputs(target, sources, T_s_t, pose_valid, K, sparse, inv_depths) -> tuple[int, int]:
    check_shape(target, ["B", 3, "H", "W"], "target")
    b, _, h, w = target.shape
    if not isinstance(sources, (list, tuple)) or not isinstance(T_s_t, (list, tuple)) or len(sources) == 0:
        raise ValueError(f"sources, T_s_t: expected non-empty lists, got {type(sources).__name__} "
                         f"and {type(T_s_t).__name__}")
    if len(sources) != len(T_s_t):
        raise ValueError(f"T_s_t: expected one pose per source ({len(sources)}), got {len(T_s_t)}")
    for i, (s, T) in enumerate(zip(sources, T_s_t)):
        if not isinstance(s, Tensor) or s.shape != target.shape:
            raise ValueError(f"sources[{i}]: expected the target's shape {tuple(target.shape)}, "
                             f"got {getattr(s, 'shape', s)}")
        check_shape(T, [b, 4, 4], f"T_s_t[{i}]")
    if pose_valid is not None:
        check_shape(pose_valid, [b, len(sources)], "pose_valid")
    check_shape(K, [b, 3, 3], "K")
    check_shape(sparse, [b, 1, h, w], "sparse")
    if not isinstance(inv_depths, (list, tuple)) or len(inv_depths) == 0:
        raise ValueError("inv_depths: expected a non-empty list of (B, 1, h, w) inverse depths, finest first, "
                         f"got {type(inv_depths).__name__}")
    for i, d in enumerate(inv_depths):
        check_shape(d, [b, 1, "h", "w"], f"inv_depths[{i}]")
    if inv_depths[0].shape[-2:] != (h, w):
        raise ValueError(f"inv_depths[0]: the finest scale must be the target's size {(h, w)}, "
                         f"got {tuple(inv_depths[0].shape[-2:])}")
    return b, len(sources)


def total_loss(
    target: Tensor,
    sources: Sequence[Tensor],
    T_s_t: Sequence[Tensor],
    pose_valid: Tensor | None,
    K: Tensor,
    sparse: Tensor,
    inv_depths: Sequence[Tensor],
    *,
    lambda_d: float = 1e-3,
    lambda_s: float = 0.1,
    alpha: float = 0.85,
    lambda_p: float = 1.0,
    automask: bool = True,
    min_reproj: bool = True,
    depth_reduction: str = "sum",
    automask_tol: float = AUTOMASK_TOL,
    min_inv_depth: float = 1e-6,
    photo_full_res: bool = True,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The SelfDeco training objective, multi-scale as Monodepth2.

    .. math:: L = \\frac{1}{N_{sc}} \\sum_{k=0}^{N_{sc}-1} \\Big( L^{(k)}_{photo} + \\lambda_d L^{(k)}_{depth}
              + \\frac{\\lambda_s}{2^k} L^{(k)}_{smooth} \\Big)

    For each scale ``k`` (``inv_depths[k]``, size ``h_k x w_k``):

    * the inverse depth is bilinearly upsampled to the full ``H x W`` (``align_corners=False``) and
      ``D = 1 / max(inv, min_inv_depth)``; every source is warped with it (:func:`inverse_warp`, full-res
      ``K``) and scored with :func:`photometric`; with SSIM (``alpha > 0``) a warped pixel counts only
      if its whole 3x3 window is valid (:func:`erode_valid`), since SSIM would read the zero-filled
      invalid neighbours; :func:`min_reprojection` takes the per-pixel min over
      usable sources (or the mean, ``min_reproj=False``) and, with ``automask``, the auto-mask against
      the unwarped sources. ``L_photo`` = the mean over all ``H x W`` pixels of ``loss * mask`` per sample
      (masked pixels count as 0, Monodepth2's normalisation), averaged over samples that have at least
      one valid pose;
    * with ``photo_full_res=False`` (beyond the paper: Monodepth v1's choice, not Monodepth2's) the
      photometric term of a coarse scale ``k >= 1`` is computed at that scale's own size instead: the
      target and sources are resized to ``h_k x w_k`` (``mode="area"``), ``K`` with them
      (:func:`~selfdeco_lite.geometry.resize_intrinsics`), ``D = 1 / max(inv_depths[k], min_inv_depth)``
      is used as it is, and ``L_photo`` is the mean over the ``h_k x w_k`` pixels; everything else (the
      erosion, min, auto-mask and normalisation above, ``L_depth``, ``L_smooth``, the finest scale) is
      unchanged. It costs ``1 + 1/4 + 1/16 + 1/64`` full-size photometric maps instead of 4;
    * ``L_depth`` = :func:`sparse_depth_loss` on the upsampled depth (``depth_reduction``);
    * ``L_smooth`` = :func:`smoothness` of ``inv_depths[k]`` with the target resized to ``h_k x w_k``
      (``mode="area"``), weighted ``1 / 2^k``.

    Pose validity: ``pose_valid[b, s] = False`` (PnP failed for source ``s`` of sample ``b``) removes
    that source from the sample's photometric term entirely -- as a warped candidate and from the
    auto-mask's identity errors; its pose is replaced by the identity before warping so a NaN pose
    cannot leak. A sample with no valid source contributes no photometric term (but still its depth and
    smoothness terms). Out-of-view warped pixels are excluded per source.

    Args:
        target: (B, 3, H, W) target image ``I_t`` in [0, 1].
        sources: S images (B, 3, H, W), e.g. ``[I_{t-1}, I_{t+1}]``.
        T_s_t: S poses (B, 4, 4) mapping target points into each source frame.
        pose_valid: (B, S) bool (any dtype/device; nonzero = valid), or ``None`` (all valid).
        K: (B, 3, 3) intrinsics at H x W.
        sparse: (B, 1, H, W) sparse depth, metres, 0 = none.
        inv_depths: network outputs, finest first, each (B, 1, h_k, w_k) in 1/m; ``inv_depths[0]`` is H x W.
        lambda_d, lambda_s, alpha: the paper's weights (0.001, 0.1, 0.85).
        lambda_p: weight of the photometric term (1 in the paper; 0 for the "what does the photometric
            signal buy" ablation -- the term is then not even computed).
        automask: use the auto-mask (else every usable pixel counts).
        min_reproj: per-pixel minimum over sources (else their mean).
        depth_reduction: ``"sum"`` (paper) or ``"mean"``, see :func:`sparse_depth_loss`.
        automask_tol: the auto-mask's tie tolerance (``tie_tol`` of :func:`min_reprojection`).
        min_inv_depth: inverse depths are clamped to at least this before ``1 / .``.
        photo_full_res: the photometric term of every scale at the full size (the paper, Monodepth2), or
            of each coarse scale at its own size (see above).

    Returns:
        loss: 0-dim tensor to back-propagate.
        parts: detached 0-dim tensors for logging -- ``"loss"``, ``"photo"``, ``"depth"``, ``"smooth"``
        (scale averages, unweighted), ``"automask"`` (fraction of pixels of the photometric samples kept
        by the mask, finest scale), ``"pose_valid"`` (fraction of valid (sample, source) pairs).
    """
    b, n_src = _check_total_inputs(target, sources, T_s_t, pose_valid, K, sparse, inv_depths)
    h, w = target.shape[-2:]
    if pose_valid is None:
        pose_valid = torch.ones(b, n_src, dtype=torch.bool, device=target.device)
    pose_valid = pose_valid.to(device=target.device, dtype=torch.bool)
    eye = torch.eye(4, dtype=target.dtype, device=target.device).expand(b, 4, 4)
    poses = torch.stack([torch.where(pose_valid[:, s, None, None], T.to(target.dtype), eye)
                         for s, T in enumerate(T_s_t)])  # S x B x 4 x 4

    depths, depth_k, smooth_k = [], [], []
    for inv in inv_depths:
        inv_full = inv if inv.shape[-2:] == (h, w) else F.interpolate(inv, size=(h, w), mode="bilinear",
                                                                      align_corners=False)
        depth = 1.0 / inv_full.clamp(min=min_inv_depth)
        depths.append(depth)
        depth_k.append(sparse_depth_loss(depth, sparse, reduction=depth_reduction))
        img_k = target if inv.shape[-2:] == (h, w) else F.interpolate(target, size=inv.shape[-2:], mode="area")
        smooth_k.append(smoothness(inv, img_k))
    photo_k = [target.new_zeros(())] * len(inv_depths)
    kept = target.new_zeros(())
    if lambda_p != 0:
        opts = dict(alpha=alpha, automask=automask, min_reproj=min_reproj, tie_tol=automask_tol)
        src = torch.stack(list(sources))
        if photo_full_res:
            photo, kept = _photometric_term(target, src, poses, pose_valid, K, torch.stack(depths), **opts)
            photo_k = list(photo.unbind(0))
        else:
            photo, kept = _photometric_term(target, src, poses, pose_valid, K, depths[0][None], **opts)
            photo_k = [photo[0]]
            for inv in inv_depths[1:]:
                size = tuple(inv.shape[-2:])
                t_k = F.interpolate(target, size=size, mode="area")
                s_k = F.interpolate(src.flatten(0, 1), size=size, mode="area").view(*src.shape[:3], *size)
                K_k = resize_intrinsics(K, (h, w), size)
                d_k = 1.0 / inv.clamp(min=min_inv_depth)
                photo_k.append(_photometric_term(t_k, s_k, poses, pose_valid, K_k, d_k[None], **opts)[0][0])
    total = target.new_zeros(())
    for k in range(len(inv_depths)):
        total = total + lambda_p * photo_k[k] + lambda_d * depth_k[k] + lambda_s * smooth_k[k] / 2**k
    total = total / len(inv_depths)
    mean = lambda xs: torch.stack(xs).mean().detach()  # noqa: E731
    parts = {"loss": total.detach(), "photo": mean(photo_k), "depth": mean(depth_k), "smooth": mean(smooth_k),
             "automask": kept.detach(), "pose_valid": pose_valid.float().mean()}
    return total, parts


_SCALES_PER_CHUNK = 1
"""Scales whose warps and photometric errors :func:`total_loss` computes in one batch (speed only)."""


def _photometric_errors(x: Tensor, target: Tensor, stats: _Target | None, alpha: float) -> Tensor:
    """(G, B, C, H, W) images -> (G, B, H, W) :func:`photometric` errors against ``target`` (B, C, H, W).

    The hand-written backward of :class:`_PhotometricToTarget` when the target needs no gradient (training
    data), else autograd through :func:`photometric`."""
    if stats is not None:
        return _photometric_to_target(x, stats, alpha)
    return torch.stack([photometric(xi, target, alpha)[:, 0] for xi in x.unbind(0)])


def _photometric_term(target: Tensor, sources: Tensor, poses: Tensor, pose_valid: Tensor, K: Tensor, depths: Tensor,
                      *, alpha: float, automask: bool, min_reproj: bool, tie_tol: float) -> tuple[Tensor, Tensor]:
    """``L_photo`` of every scale of :func:`total_loss` at once.

    Args:
        target: (B, 3, H, W); sources: (S, B, 3, H, W); poses: (S, B, 4, 4) (invalid ones already replaced);
        pose_valid: (B, S) bool; K: (B, 3, 3); depths: (N, B, 1, H, W), one full-resolution depth per scale.

    Returns:
        ``(photo (N,), kept)``: the photometric term of each scale, and the fraction of the photometric
        samples' pixels the mask keeps at the finest scale (0-dim).
    """
    n, (s, b, _, h, w) = depths.shape[0], sources.shape
    stats = None if target.requires_grad else _target_stats(target)
    errs, valids = [], []
    for k in range(0, n, _SCALES_PER_CHUNK):  # chunks of a few MiB stay in the CPU caches
        d = depths[k:k + _SCALES_PER_CHUNK]
        warped, valid = inverse_warp_multi(sources, d, poses, K)  # n' x S x B x 3 x H x W, n' x S x B x 1 x H x W
        errs.append(_photometric_errors(warped.view(-1, b, 3, h, w), target, stats, alpha))
        if alpha > 0:  # SSIM reads the 3x3 window: every pixel of it must be valid
            valid = erode_valid(valid.view(-1, 1, h, w))
        valids.append(valid.view(-1, s, b, h, w))
    err = torch.cat(errs).view(n, s, b, h, w)
    src_valid = pose_valid.t()[None, :, :, None, None]  # 1 x S x B x 1 x 1
    valid = torch.cat(valids) & src_valid
    reduce = "min" if min_reproj else "mean"
    loss, mask, _ = _reduce(err, valid, reduce)  # N x 1 x B x H x W
    if automask:
        ident = _photometric_errors(sources, target, stats, alpha)[None]  # 1 x S x B x H x W
        ident_best, ident_any, _ = _reduce(ident, src_valid.expand_as(ident), reduce)
        mask = mask & (~ident_any | (loss < ident_best - tie_tol))
    loss, mask = loss[:, 0], mask[:, 0]  # N x B x H x W
    has_pose = pose_valid.any(1)  # B
    n_photo = has_pose.sum().clamp(min=1)
    per_sample = torch.where(mask, loss, torch.zeros_like(loss)).mean(dim=(2, 3))  # N x B
    photo = torch.where(has_pose, per_sample, torch.zeros_like(per_sample)).sum(1) / n_photo
    kept = (mask[0] & has_pose[:, None, None]).sum() / (n_photo * h * w)
    return photo, kept
