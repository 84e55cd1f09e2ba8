"""The Predictor: images in memory -> full-frame unit normals, owning all pre- and post-processing.

Numpy at the edges, torch in the middle (spec geounips.md 6.2-6.3):

1. validate the stack (N x H x W x 3[+alpha], uint8 / uint16 / float, one size and one type) and the mask;
2. pick the image subset (``max_images``, seeded like the official ``permutation(N)[:max_images]``);
3. official square crop around the mask with a margin, resize (cubic, native type) to h x h, per-image max
   normalisation; a rectangular region *without a mask* is padded to a square instead of squashed;
4. the network, either on the whole h x h grid or in the official "scalable" polyphase mode (m x m tiles of
   ``tile_size``, each the whole field of view, so network memory does not grow with h);
5. back to the roi size (cubic), renormalise, paste into the full frame.

Normals are in the DiLiGenT frame: x right, y up, z toward the camera.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from geoprior.config import InferenceDefaults
from geoprior.data.transforms import (
    PreparedImages,
    Rectangular,
    Roi,
    prepare_images,
    uncrop_prediction,
    working_size,
)
from geoprior.decoder import split_into_chunks
from geoprior.precision import PrecisionLike, resolve_precision

__all__ = ["Prediction", "Predictor"]

_logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------- results


@dataclass
class Prediction:
    """Full-frame result of :meth:`Predictor.predict`.

    normals: [H, W, 3] float32 unit normals (x right, y up, z toward the camera), 0 where ``mask`` is False.
    mask: [H, W] bool valid pixels (inside the input mask, if any). indices: [K] images used, in stack order.
    roi: crop (r_s, r_e, c_s, c_e); working_size: h; tiles: network runs (m x m in scalable mode, empty tiles
    skipped); seed: the seed that drew ``indices`` (given to :meth:`Predictor.set_images`); decoder_seed: the
    seed of the decoder's pixel split; time_s: wall time of the network part.
    """

    normals: np.ndarray
    mask: np.ndarray
    indices: np.ndarray
    roi: Roi
    working_size: int
    tiles: int
    seed: int
    decoder_seed: int
    time_s: float
    extras: dict = field(default_factory=dict)

    def normals_in(self, frame: str) -> np.ndarray:
        """``normals`` [H, W, 3] in camera frame ``frame`` ("diligent" = "opengl", or "opencv": x right, y down,
        z forward), through :func:`geoprior.frames.convert_normals`; 0 stays 0."""
        from geoprior.frames import convert_normals

        return convert_normals(self.normals, "diligent", frame)

    def surface(self, camera=None, method: str = "bini", **kwargs):
        """Integrate these normals over ``mask``: ``geoprior.surface.integrate(normals, mask, camera, method, ...)``
        -> :class:`geoprior.surface.Surface` (then ``.write_mesh("mesh.ply")``). Back-facing network normals are
        tilted to grazing unless ``back_facing="error"`` is passed."""
        from geoprior.surface import integrate

        kwargs.setdefault("back_facing", "clamp")
        kwargs.setdefault("source", "prediction")
        return integrate(self.normals, self.mask, camera, method, **kwargs)  # type: ignore[arg-type]


def _generator(seed: int | torch.Generator | None) -> torch.Generator:
    if isinstance(seed, torch.Generator):
        return seed
    return torch.Generator().manual_seed(int(seed or 0))


@contextlib.contextmanager
def _eval_mode(model: nn.Module) -> Iterator[None]:
    """Run ``model`` in eval mode and give every submodule back the train/eval flag it had."""
    flags = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        yield
    finally:
        for module, training in flags:
            module.training = training


@contextlib.contextmanager
def _one_intra_op_thread() -> Iterator[None]:
    """``torch.set_num_threads(1)`` (process-wide) for the duration, then the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _weights_key(model: nn.Module) -> tuple:
    """Changes whenever a parameter or buffer is replaced, moved, cast or modified in place (``_version``
    counts in-place writes: optimiser steps, ``load_state_dict``), so a cached context can be checked."""
    return tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in (*model.parameters(), *model.buffers()))


# ----------------------------------------------------------------------------------------------- predictor


def _covered(chunks: Sequence[Sequence[Tensor]], like: Tensor) -> Tensor:
    """[B, 1, h, w] on ``like``'s device: 1 at the pixels of ``chunks`` (host ids into the h x w grid of ``like``
    [B, C, h, w], a list per stack), else 0; built on the host, one transfer."""
    B, _, h, w = like.shape
    keep = torch.zeros(B, h * w, dtype=like.dtype)
    for b, stack in enumerate(chunks):
        for ids in stack:
            keep[b, ids] = 1
    return keep.view(B, 1, h, w).to(like.device)


class Predictor:
    """GeoUniPS inference on images in memory, like Segment Anything's ``SamPredictor``.

    ``set_images`` prepares a stack (and, when the network runs as one tile, caches the lighting context), then
    ``predict`` decodes, possibly several times with different seeds; ``predict(images, mask)`` does both.
    ``predict_torch`` is the tensor core for batch users. The model stays a plain ``nn.Module``; this class owns
    device, dtype, ``torch.inference_mode`` and every transform.

    ``precision``: "fp32", "mixed", "bf16" (see :mod:`geoprior.precision`) or "auto" (default): "mixed" on CUDA
    devices with bf16 and on CPUs with bf16 matrix units, "fp32" elsewhere. It needs float32 weights (``dtype``
    None or float32); ``dtype=torch.bfloat16`` casts the whole model instead and runs with precision "fp32".

    Memory knobs: ``pixel_samples`` (decoder chunk, cost grows with its square), ``tile_size`` (polyphase tile of
    the scalable mode, and the step of the working-size rule), ``max_res`` (cap of the working size h).
    ``tile_workers``: tiles of the scalable mode run at once, each on one intra-op thread (None: on a CPU, as many
    as torch has threads; elsewhere 1); when the network runs as one tile, its context is computed once and its
    pixel chunks are spread over the workers instead. The per-pixel stages are dominated by small kernels that do
    not profit from intra-op threads, so on a CPU this is the faster way to use the cores; the result is the same
    tile by tile and chunk by chunk. While workers run, ``torch.set_num_threads(1)`` is in force process-wide
    (restored after). ``max_res`` / ``tile_size`` / ``scalable`` / ``pixel_samples`` left None take the model's
    ``inference_defaults`` (set from a checkpoint's sidecar by ``GeoUniPS.from_pretrained``; the official 512 /
    512 / off / 10000 otherwise), as ``geoprior predict`` does.

    The caller's module is not changed: each network call runs in eval mode and the train/eval flags are put back
    afterwards (so a Predictor built for validation mid-training leaves dropout on). The model is used on its own
    device and dtype; ``device``/``dtype`` that differ move it **in place** (``nn.Module.to``), with a warning.
    The cached lighting context is tied to the weights it was computed from: after an optimiser step,
    ``load_state_dict`` or a move it is recomputed.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        max_res: int | None = None,
        tile_size: int | None = None,
        scalable: bool | None = None,
        pixel_samples: int | None = None,
        margin: int = 8,
        rectangular: Rectangular = "auto",
        precision: PrecisionLike = "auto",
        tile_workers: int | None = None,
    ) -> None:
        if pixel_samples is not None and pixel_samples < 1:
            raise ValueError(f"pixel_samples must be >= 1, got {pixel_samples}")
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        if tile_workers is not None and tile_workers < 1:
            raise ValueError(f"tile_workers must be >= 1 (or None), got {tile_workers}")
        defaults = getattr(model, "inference_defaults", None) or InferenceDefaults()
        max_res = int(defaults.max_res if max_res is None else max_res)
        tile_size = int(defaults.tile_size if tile_size is None else tile_size)
        working_size(1, 1, max_res, tile_size)  # validates both
        self.model = model
        param = next(iter(model.parameters()), None)
        target_dtype = dtype or (param.dtype if param is not None else torch.float32)
        if precision == "auto" and target_dtype != torch.float32:
            precision = "fp32"  # a model cast to another dtype runs in that dtype
        target = torch.device(device) if device is not None else (param.device if param is not None else None)
        policy = resolve_precision(precision, target)
        if policy.bf16_stages and target_dtype != torch.float32:
            raise ValueError(f"precision {policy.name!r} needs float32 weights, got dtype {target_dtype}")
        if param is None:
            self.device, self.dtype = target or torch.device("cpu"), target_dtype
        else:
            other_device = target.type != param.device.type or (
                target.index is not None and target.index != param.device.index)
            if other_device or (dtype is not None and dtype != param.dtype):
                _logger.warning("Predictor: moving the caller's model in place from %s/%s to %s/%s (nn.Module.to); "
                                "move it before building the Predictor to silence this", param.device, param.dtype,
                                target, dtype or param.dtype)
                model.to(device=target, dtype=dtype)
                param = next(iter(model.parameters()))
            self.device, self.dtype = param.device, param.dtype
        self.precision = policy
        self.max_res, self.tile_size, self.scalable = (
            max_res, tile_size, bool(defaults.scalable if scalable is None else scalable))
        self.pixel_samples = int(defaults.pixel_samples if pixel_samples is None else pixel_samples)
        self.margin, self.rectangular = int(margin), rectangular
        self.tile_workers = tile_workers
        self.reset_images()

    # ------------------------------------------------------------------------------------------ state
    def reset_images(self) -> None:
        """Forget the images set by :meth:`set_images`."""
        self.prepared: PreparedImages | None = None
        self._images: Tensor | None = None
        self._mask: Tensor | None = None
        self._context: list[Tensor | None] | None = None
        self._context_key: tuple | None = None

    @property
    def is_image_set(self) -> bool:
        return self.prepared is not None

    def _workers_for(self, num_tiles: int) -> int:
        """Tiles to run at once (see ``tile_workers``)."""
        if num_tiles < 2:
            return 1
        if self.tile_workers is not None:
            return min(self.tile_workers, num_tiles)
        return min(torch.get_num_threads(), num_tiles) if self.device.type == "cpu" else 1

    def _num_tiles_per_side(self, size: int) -> int:
        return size // self.tile_size if self.scalable and size % self.tile_size == 0 else 1

    def _chunk_groups(self, job: tuple, groups: int, images: Tensor, mask: Tensor, m: int) -> list[tuple]:
        """Split one tile's job into ``groups`` jobs on the same lighting context (encoded here if not cached),
        each with every ``groups``-th pixel chunk of each stack; a chunk is decoded on its own (across its own
        pixels only), so the result is the tile's, pixel for pixel."""
        ky, kx, chunks, glc = job
        if glc is None:
            with torch.inference_mode():
                glc = self.model.encode(images[..., ky::m, kx::m], mask[..., ky::m, kx::m], precision=self.precision)
        return [(ky, kx, [stack[g::groups] for stack in chunks], glc) for g in range(groups)]

    def set_images(self, images: np.ndarray | Sequence[np.ndarray], mask: np.ndarray | None = None, *,
                   max_images: int | None = None, seed: int = 0) -> PreparedImages:
        """Prepare N images [H, W, 3] (uint8/uint16/float; or [H, W, 4] with alpha) and an optional mask [H, W].

        ``max_images`` picks a seeded subset (see :func:`select_images`); the choice is in ``prepared.indices``.
        When the network runs as a single tile, the lighting context is computed here once.
        """
        self.reset_images()
        prepared = prepare_images(images, mask, max_images=max_images, seed=seed, margin=self.margin,
                                  max_res=self.max_res, tile_size=self.tile_size, scalable=self.scalable,
                                  rectangular=self.rectangular)
        x = torch.from_numpy(prepared.images).permute(0, 3, 1, 2)[None]  # [1, K, 3, h, h]
        m = torch.from_numpy(prepared.mask)[None, None]  # [1, 1, h, h]
        self._images = x.to(self.device, self.dtype)
        self._mask = m.to(self.device, self.dtype)
        self.prepared = prepared
        self._refresh_context()
        return prepared

    def _refresh_context(self) -> None:
        """(Re)compute the single-tile lighting context unless it was computed from the current weights."""
        if self.prepared is None or self._num_tiles_per_side(self.prepared.working_size) != 1:
            self._context = None
            return
        key = (_weights_key(self.model), self.precision)
        if self._context is not None and self._context_key == key:
            return
        with torch.inference_mode(), _eval_mode(self.model):
            self._context = [self.model.encode(self._images, self._mask, precision=self.precision)]
        self._context_key = key

    # ------------------------------------------------------------------------------------------ inference
    def predict_torch(self, images: Tensor, mask: Tensor, *, generator: torch.Generator | int | None = 0,
                      pixel_samples: int | None = None, context: Sequence[Tensor | None] | None = None) -> Tensor:
        """Normals on the working grid for prepared stacks.

        images [B, K, 3, h, h] max-normalised, mask [B, 1, h, h] -> unit normals [B, 3, h, h] float32 (zero outside
        the mask). In scalable mode with h = m * tile_size (m > 1) the grid is split into m² polyphase tiles
        ``x[..., ky::m, kx::m]`` run one by one (empty ones skipped) and merged back. ``context``: cached GLCs,
        one per tile (None entries are computed). Inputs are moved to the predictor's device and dtype; the
        pixel chunks are drawn on the host from a copy of the mask (one transfer, no device syncs per tile).
        """
        if images.ndim != 5 or mask.ndim != 4 or images.shape[-2:] != mask.shape[-2:]:
            raise ValueError(f"expected images [B, K, 3, h, h] and mask [B, 1, h, h], got {tuple(images.shape)} "
                             f"and {tuple(mask.shape)}")
        if images.shape[-1] != images.shape[-2]:
            raise ValueError(f"predict_torch needs a square working grid [B, K, 3, h, h], got {tuple(images.shape)}; "
                             "predict() crops and resizes any image to one")
        if mask.shape[0] != images.shape[0] or mask.shape[1] != 1:
            raise ValueError(f"mask must be [B, 1, h, h] for images {tuple(images.shape)}, got {tuple(mask.shape)}")
        host_mask = mask.detach()[:, 0].cpu().numpy() > 0
        return self._predict_tiles(images, mask, host_mask, generator, pixel_samples, context)

    def predict_grid(self, *, seed: int = 0, pixel_samples: int | None = None) -> Tensor:
        """Normals of the images set by :meth:`set_images` on the working grid: [1, 3, h, h] float32 on the
        predictor's device (what :meth:`predict` pastes back into the full frame)."""
        if self.prepared is None or self._images is None or self._mask is None:
            raise RuntimeError("no images set: call predictor.set_images(images, mask) first, "
                               "or pass them to predict(images, mask)")
        return self._predict_tiles(self._images, self._mask, self.prepared.mask[None], seed, pixel_samples,
                                   self._context)

    def _predict_tiles(self, images: Tensor, mask: Tensor, host_mask: np.ndarray, generator, pixel_samples,
                       context) -> Tensor:
        """predict_torch's body; ``host_mask`` [B, h, h] bool (numpy) decides empty tiles and the pixel chunks."""
        gen = _generator(generator)
        samples = int(pixel_samples or self.pixel_samples)
        images = images.to(self.device, self.dtype)
        mask = mask.to(self.device, self.dtype)
        B, _, _, h, w = images.shape
        m = self._num_tiles_per_side(h) if h == w else 1
        out = torch.zeros(B, 3, h, w, dtype=torch.float32, device=self.device)
        jobs = []  # (ky, kx, pixel chunks, cached GLC); the decoder's random split is drawn here, in tile order
        for t in range(m * m):
            ky, kx = divmod(t, m)
            tile_host = host_mask[:, ky::m, kx::m]
            if tile_host.any():
                chunks = [split_into_chunks(torch.from_numpy(np.flatnonzero(tb)), samples, gen) for tb in tile_host]
                jobs.append((ky, kx, chunks, context[t] if context is not None else None))

        def run(job: tuple) -> Tensor:
            ky, kx, chunks, glc = job
            with torch.inference_mode():  # thread-local: entered in each worker
                tile_mask = mask[..., ky::m, kx::m]
                tile_images = images[..., ky::m, kx::m]
                if glc is None:
                    glc = self.model.encode(tile_images, tile_mask, precision=self.precision)
                # the chunks replace the decoder's random split: no generator is shared between workers
                normals = self.model.decode(glc, tile_images, tile_mask, decoder_resolution=tile_images.shape[-1],
                                            pixel_samples=samples, generator=None, chunks=chunks,
                                            precision=self.precision)
                normals = normals.float()
                return normals * _covered(chunks, normals)  # only the job's own pixels

        with _eval_mode(self.model):
            tiles = len(jobs)
            groups = self._workers_for(max(len(stack) for stack in jobs[0][2])) if tiles == 1 else 1
            if groups > 1:  # one tile: its context once, then its pixel chunks spread over the workers
                jobs = self._chunk_groups(jobs[0], groups, images, mask, m)
            workers = self._workers_for(len(jobs))
            if workers > 1:
                with _one_intra_op_thread(), ThreadPoolExecutor(workers, thread_name_prefix="geoprior-tile") as pool:
                    results = list(pool.map(run, jobs))
            else:
                results = [run(job) for job in jobs]
        for (ky, kx, _, _), normals in zip(jobs, results):  # disjoint pixels: each sum adds to exact zeros
            out[..., ky::m, kx::m] += normals
        self._last_tiles = tiles
        return out

    def predict(self, images: np.ndarray | Sequence[np.ndarray] | None = None, mask: np.ndarray | None = None, *,
                seed: int = 0, max_images: int | None = None, pixel_samples: int | None = None) -> Prediction:
        """Full-frame normals.

        With ``images`` (N x [H, W, 3]) this first calls :meth:`set_images` (``max_images`` drawn with ``seed``);
        without, it reuses the images already set (and their draw). ``seed`` also drives the decoder's pixel
        split. ``Prediction.seed`` is the seed that drew the indices, ``Prediction.decoder_seed`` this ``seed``.
        Returns a :class:`Prediction` (normals [H, W, 3] float32, mask [H, W] bool, indices, roi, ...).
        """
        if images is not None:
            self.set_images(images, mask, max_images=max_images, seed=seed)
        elif mask is not None or max_images is not None:
            raise ValueError("mask/max_images need images; pass them together or call set_images()")
        if self.prepared is None or self._images is None or self._mask is None:
            raise RuntimeError("no images set: call predictor.set_images(images, mask) first, "
                               "or pass them to predict(images, mask)")
        self._refresh_context()
        start = time.perf_counter()
        normals = self.predict_grid(seed=seed, pixel_samples=pixel_samples)
        elapsed = time.perf_counter() - start
        small = normals[0].permute(1, 2, 0).cpu().numpy()  # [h, h, 3]
        full, valid = uncrop_prediction(small, self.prepared)
        return Prediction(normals=full, mask=valid, indices=self.prepared.indices.copy(), roi=self.prepared.roi,
                          working_size=self.prepared.working_size, tiles=self._last_tiles, seed=self.prepared.seed,
                          decoder_seed=int(seed), time_s=elapsed)

    __call__ = predict
