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

from .geometry import check_shape
from .warp import inverse_warp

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
    return -F.max_pool2d(-valid.float(), 3, stride=1, padding=1) > 0.5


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
    poses = [torch.where(pose_valid[:, s, None, None], T.to(target.dtype), eye) for s, T in enumerate(T_s_t)]
    src_valid = pose_valid[:, :, None, None]  # Bx S x1x1, broadcasts over pixels
    identity = None
    if automask:
        identity = torch.cat([photometric(src, target, alpha) for src in sources], dim=1)  # BxSxHxW
    has_pose = pose_valid.any(1)  # B
    n_photo = has_pose.sum().clamp(min=1)

    photo_k, depth_k, smooth_k, total = [], [], [], target.new_zeros(())
    kept = target.new_zeros(())
    for k, inv in enumerate(inv_depths):
        inv_full = inv if inv.shape[-2:] == (h, w) else F.interpolate(inv, size=(h, w), mode="bilinear",
                                                                      align_corners=False)
        depth = 1.0 / inv_full.clamp(min=min_inv_depth)
        photo = target.new_zeros(())
        if lambda_p != 0:
            errs, valids = [], []
            for src, T in zip(sources, poses):
                warped, valid = inverse_warp(src, depth, T, K)
                errs.append(photometric(warped, target, alpha))
                valids.append(erode_valid(valid) if alpha > 0 else valid)
            valid = torch.cat(valids, dim=1) & src_valid
            rep = min_reprojection(torch.cat(errs, 1), identity, valid=valid,
                                   identity_valid=None if identity is None else src_valid.expand_as(identity),
                                   reduce="min" if min_reproj else "mean", tie_tol=automask_tol)
            per_sample = torch.where(rep.mask, rep.loss, torch.zeros_like(rep.loss)).mean(dim=(1, 2, 3))  # B
            photo = torch.where(has_pose, per_sample, torch.zeros_like(per_sample)).sum() / n_photo
            if k == 0:
                kept = (rep.mask & has_pose[:, None, None, None]).sum() / (n_photo * h * w)
        dloss = sparse_depth_loss(depth, sparse, reduction=depth_reduction)
        img_k = target if inv.shape[-2:] == (h, w) else F.interpolate(target, size=inv.shape[-2:], mode="area")
        sloss = smoothness(inv, img_k)
        total = total + lambda_p * photo + lambda_d * dloss + lambda_s * sloss / 2**k
        photo_k.append(photo)
        depth_k.append(dloss)
        smooth_k.append(sloss)
    total = total / len(inv_depths)
    mean = lambda xs: torch.stack(xs).mean().detach()  # noqa: E731
    parts = {"loss": total.detach(), "photo": mean(photo_k), "depth": mean(depth_k), "smooth": mean(smooth_k),
             "automask": kept.detach(), "pose_valid": pose_valid.float().mean()}
    return total, parts
