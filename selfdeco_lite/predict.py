"""Inference: a trained checkpoint as a depth-completion predictor.

:func:`load_model` rebuilds the network of a checkpoint written by :class:`selfdeco_lite.train.Trainer` (or the
shipped one, :mod:`selfdeco_lite.pretrained`); :class:`ModelPredictor` wraps it as the evaluation predictor
``(rgb (H, W, 3) uint8, sparse (H, W) metres, K) -> depth (H, W) metres`` and warns when the input's density
differs from the training data's. ``python -m selfdeco_lite predict`` runs it on one frame.

Notebook: 07_training (a trained run), 08_evaluation_nyuv2_kitti (evaluated next to the classical fills).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from .train import _TUPLE_KEYS, TrainConfig, build_model, check_config_version, load_checkpoint
from .utils import image_to_tensor

__all__ = ["load_model", "ModelPredictor", "load_predictor"]


def load_model(checkpoint: str | Path | dict, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The trained network of a checkpoint (a path, or a dict from :func:`load_checkpoint`), in eval mode
    on ``device``: its moving-average weights when it has them (``ema``, ``TrainConfig.ema_decay``), else its
    weights."""
    ckpt = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(checkpoint, map_location=device)
    source = "checkpoint" if isinstance(checkpoint, dict) else str(checkpoint)
    saved = check_config_version(json.loads(ckpt["config"]), source)
    cfg = TrainConfig(**{**saved, "imagenet_weights": None})
    for key in _TUPLE_KEYS:
        if getattr(cfg, key) is not None:
            setattr(cfg, key, tuple(getattr(cfg, key)))
    model = build_model(cfg)
    model.load_state_dict(ckpt["ema"] if ckpt.get("ema") is not None else ckpt["model"])
    return model.to(device).eval()


class ModelPredictor:
    """A trained model as an evaluation predictor: ``(rgb (H,W,3) uint8, sparse (H,W) m, K) -> depth (H,W)``.

    The network runs at the image's own size (it pads internally), or at ``size = (H, W)``: the RGB resized as in
    training (area when shrinking, bilinear when enlarging), the sparse depth by
    :func:`selfdeco_lite.geometry.resize_sparse_depth` (points move, depths never mix), and the depth map
    resized back to the input's size bilinearly (``align_corners=False``: pixel centres). ``size="train"`` is the
    checkpoint's training size (``TrainConfig.size``; the input's own size when it trained at the stored one), for
    a model trained with ``--size``. ``K`` is not needed by the network.
    Density check: unnormalised sparse convolutions respond to the density of the input (measured pixels
    per pixel), so e.g. training at 640x480 and evaluating 500 points on the 304x228 NYUv2 crop (4.4x
    denser) is a different input distribution. The reference is the range seen in training (the
    checkpoint's ``density`` = (min, max)), since the frames of one LiDAR sequence vary by up to 7x (a wall
    close to the camera: the synthetic rooms' 2.5 %-17 %). A ``UserWarning`` is raised once, when the
    *median* density of the inputs seen so far lies more than ``DENSITY_TOLERANCE`` outside that range,
    from the ``MIN_INPUTS``-th input on; before that only a gross mismatch (``2 * DENSITY_TOLERANCE``) warns,
    so that one unusual frame of the right kind of data does not.
    """

    DENSITY_TOLERANCE = 3.0
    MIN_INPUTS = 5

    def __init__(self, checkpoint: str | Path, device: str | torch.device = "cpu",
                 size: tuple[int, int] | str | None = None):
        self.checkpoint = str(checkpoint)
        self.device = torch.device(device)
        ckpt = load_checkpoint(checkpoint, map_location=self.device)
        self.model = load_model(ckpt, self.device)
        if size == "train":
            trained = json.loads(ckpt["config"]).get("size")
            size = tuple(trained) if trained is not None else None
        elif size is not None and (isinstance(size, str) or len(size) != 2 or min(int(v) for v in size) < 1):
            raise ValueError(f"size: expected (H, W) positive, \"train\" or None, got {size!r}")
        self.size: tuple[int, int] | None = None if size is None else (int(size[0]), int(size[1]))
        self.train_density = self.density_range(ckpt.get("density"))
        self._warned = False
        self._densities: list[float] = []

    @staticmethod
    def density_range(stored: float | tuple[float, float] | None) -> tuple[float, float] | None:
        """A checkpoint's ``density`` as (min, max); checkpoints before the range was stored hold the mean,
        taken as mean/1.5 .. mean*1.5 (with the tolerance: the old 3x around the mean)."""
        if stored is None:
            return None
        if isinstance(stored, (int, float)):
            return stored / 1.5, stored * 1.5
        lo, hi = stored
        return float(lo), float(hi)

    def _check_density(self, sparse: np.ndarray) -> None:
        if self._warned or not self.train_density:
            return
        self._densities.append(float((np.asarray(sparse) > 0).mean()))
        n, density = len(self._densities), float(np.median(self._densities))
        tol = self.DENSITY_TOLERANCE * (1 if n >= self.MIN_INPUTS else 2)
        lo, hi = self.train_density
        if not lo / tol <= density <= hi * tol:
            self._warned = True
            what = "the sparse input has" if n == 1 else f"the {n} sparse inputs so far have a median of"
            warnings.warn(f"{self.checkpoint}: {what} {density:.2%} measured pixels, outside {tol:g}x the training "
                          f"data's range {lo:.2%}-{hi:.2%}; the model was trained on a different density (another "
                          "image size or sampling?) and may be off. Evaluate at the training geometry.",
                          UserWarning, stacklevel=3)

    @torch.no_grad()
    def __call__(self, rgb: np.ndarray, sparse: np.ndarray, K: np.ndarray | None = None) -> np.ndarray:
        h, w = np.shape(sparse)[:2]
        resize = self.size is not None and self.size != (h, w)
        if resize:
            from .data import _resize_rgb
            from .geometry import resize_sparse_depth

            rgb, sparse = _resize_rgb(np.asarray(rgb), self.size), resize_sparse_depth(np.asarray(sparse), self.size)
        self._check_density(sparse)
        x = image_to_tensor(rgb, self.device)
        s = torch.from_numpy(np.ascontiguousarray(sparse, dtype=np.float32))[None, None].to(self.device)
        depth = self.model(x, s)["depth"]
        if resize:
            depth = torch.nn.functional.interpolate(depth, size=(h, w), mode="bilinear", align_corners=False)
        return depth[0, 0].cpu().numpy()

    def describe(self) -> str:
        return f"checkpoint({self.checkpoint})" + (f" at {self.size[1]}x{self.size[0]}" if self.size else "")


def load_predictor(checkpoint: str | Path, device: str | torch.device = "cpu",
                   size: tuple[int, int] | str | None = None) -> ModelPredictor:
    """A checkpoint as a predictor (what :func:`selfdeco_lite.evaluate.make_predictor` builds for ``--checkpoint``)."""
    return ModelPredictor(checkpoint, device, size=size)
