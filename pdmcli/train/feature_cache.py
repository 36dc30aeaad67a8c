"""A memory-bounded cache of a frozen image encoder's output per training image (``train.feature_cache_mb``).

Why: a frozen encoder maps an image to the same features every time, and each training image recurs hundreds
of times (100k steps x 16 images over a few thousand images), so recomputing a ViT-S at every step is wasted
work. The cache keeps the encoder's *compact* output per image -- the maps before upsampling
(:meth:`pdmcli.models.encoders.ImageEncoder.encode_compact`: 384 x 14 x 14 fp32 = 301 KB for ViT-S/16 at
224 pixels, against 77 MB upsampled) -- in a least-recently-used dict bounded by a byte budget, and expands
them (the encoder's own :meth:`~pdmcli.models.encoders.ImageEncoder.expand`) at every use, so a cached step
computes exactly what an uncached one does -- bit for bit where the encoder gives an image the same numbers
whatever batch it is in (on the CPU: tested). On CUDA the kernels chosen can depend on the batch size, so a
cached image may differ from the same image re-encoded in another batch in the last bits (float rounding);
an uncached run differs from itself in the same way from one batch composition to the next.

Keys identify the image by content: a BLAKE2b digest of its bytes, shape and dtype (:func:`image_keys`),
plus the device type and the autocast dtype the features were computed under. They do not depend on which
dataset or view an image came from, so validation batches are safe too. The trainer hashes the batch while it
is still on the CPU -- in the DataLoader's workers (:func:`keyed_collate`; cheap beside a step) -- so no device
sync is added. Batches without keys (e.g. validation's) are hashed when encoded.

Only frozen encoders are cached (:func:`build_feature_cache` returns None for a trainable one, for no encoder
and for the prior): a trainable encoder's features change at every step. The cached tensors stay on the
device they were computed on (GPU memory on CUDA) and hold no autograd graph (computed under no_grad).

Sizing: under the trainer's shuffled epochs an image recurs about once per epoch, so an LRU smaller than the
training set's compact features evicts most images before they come back (hit rate roughly
``(budget / need)^2 / 2``); the cache pays off when the budget covers the training set, e.g. ~0.3 MB per
image for ViT-S/16 at 224: 1024 MB hold ~3,400 images.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Any, Callable, Hashable, Mapping, Sequence

import torch
from torch import nn

#: batch entry the trainer adds (one key per image) before moving the batch to the device
KEY_FIELD = "image_key"


def image_keys(images: torch.Tensor) -> list[bytes]:
    """images (B, ...) -> B content keys: a 16-byte BLAKE2b digest of each image's bytes, its shape and dtype.
    Hashing needs the bytes on the host: images on a GPU are copied (one sync); the trainer hashes on the CPU."""
    host = images.detach()
    if host.device.type != "cpu":
        host = host.cpu()
    keys = []
    for image in host:
        digest = hashlib.blake2b(digest_size=16)
        digest.update(f"{tuple(image.shape)}|{image.dtype}|".encode())
        digest.update(image.contiguous().view(torch.uint8).numpy())
        keys.append(digest.digest())
    return keys


class KeyedCollate:
    """``collate``, plus :data:`KEY_FIELD`: the content keys of the batch's ``image`` (B, 3, H, W), hashed
    while the batch is on the CPU -- in the DataLoader's workers when it has some, off the training step's
    critical path. Picklable when ``collate`` is (spawned workers)."""

    def __init__(self, collate: Callable[[Sequence[Any]], dict[str, Any]]) -> None:
        self.collate = collate

    def __call__(self, items: Sequence[Any]) -> dict[str, Any]:
        batch = self.collate(items)
        return {**batch, KEY_FIELD: image_keys(batch["image"])} if "image" in batch else batch


def keyed_collate(collate: Callable, cache: "FeatureCache | None") -> Callable:
    """The collate function for the training DataLoader: :class:`KeyedCollate` when ``cache`` is in use,
    ``collate`` itself otherwise."""
    return collate if cache is None else KeyedCollate(collate)


class FeatureCache:
    """LRU of per-image compact encoder outputs (tuples of tensors), at most ``max_bytes`` of tensor data.

    ``hits`` / ``misses`` count images. An entry larger than the whole budget is not stored."""

    def __init__(self, max_bytes: int) -> None:
        if max_bytes <= 0:
            raise ValueError(f"FeatureCache: max_bytes must be > 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self.hits = self.misses = 0
        self._entries: OrderedDict[Hashable, tuple[tuple[torch.Tensor, ...], int]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._entries

    def get(self, key: Hashable) -> tuple[torch.Tensor, ...] | None:
        """The entry of ``key`` (now the most recently used), or None."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        self._entries.move_to_end(key)
        return entry[0]

    def put(self, key: Hashable, value: tuple[torch.Tensor, ...]) -> None:
        """Store ``value`` (tensors owning their memory: slice views would pin the whole batch), evicting the
        least recently used entries until it fits."""
        size = sum(t.numel() * t.element_size() for t in value)
        if key in self._entries:
            self.nbytes -= self._entries.pop(key)[1]
        if size > self.max_bytes:
            return
        while self.nbytes + size > self.max_bytes:
            self.nbytes -= self._entries.popitem(last=False)[1][1]
        self._entries[key] = (value, size)
        self.nbytes += size

    def clear(self) -> None:
        self._entries.clear()
        self.nbytes = 0

    def encode(self, encoder: nn.Module, images: torch.Tensor, keys: Sequence[Hashable] | None = None, *,
               native: bool = False) -> torch.Tensor:
        """Features (B, C, H, W) of images (B, 3, H, W) from frozen ``encoder``, computing only the images not
        cached (once each, as one sub-batch, under no_grad) and storing them. ``keys``: one per image (from
        :func:`image_keys`; computed here when None). ``native``: the encoder's one map at its own resolution
        (B, C, h, w), as ``encoder.native``, instead of the upsampled features."""
        if not getattr(encoder, "frozen", False):
            raise ValueError("FeatureCache: only a frozen encoder's features may be cached")
        if keys is None:
            keys = image_keys(images)
        if len(keys) != images.shape[0]:
            raise ValueError(f"FeatureCache: {len(keys)} keys for {images.shape[0]} images")
        context = _context_key(images.device)
        full = [(context, k) for k in keys]
        found: dict[Hashable, tuple[torch.Tensor, ...]] = {}
        todo: dict[Hashable, int] = {}                       # key -> first row; an image twice is encoded once
        for i, key in enumerate(full):
            if key in found or key in todo:
                continue
            entry = self.get(key)
            if entry is None:
                todo[key] = i
            else:
                found[key] = entry
        self.misses += len(todo)
        self.hits += len(full) - len(todo)
        if todo:
            rows = list(todo.values())
            # The rows by slicing, never a Python-list index (an index tensor uploaded to the device, a sync).
            subset = images if rows == list(range(images.shape[0])) else torch.stack([images[i] for i in rows])
            with torch.no_grad():
                compact = encoder.encode_compact(subset)
            for row, key in enumerate(todo):
                value = tuple(part[row].clone() for part in compact)
                found[key] = value
                self.put(key, value)
        parts = zip(*(found[k] for k in full))
        stacked = tuple(torch.stack([p.to(images.device) for p in part]) for part in parts)
        if native:
            if len(stacked) != 1:
                raise ValueError(f"FeatureCache: {type(encoder).__name__} has {len(stacked)} maps, no native one")
            return stacked[0]
        with torch.no_grad():
            return encoder.expand(stacked, tuple(images.shape[-2:]))


def _context_key(device: torch.device) -> tuple[str, str | None]:
    """What besides the image decides the features: the device type and the autocast dtype there."""
    kind = device.type
    if torch.is_autocast_enabled(kind):
        return kind, str(torch.get_autocast_dtype(kind))
    return kind, None


def build_feature_cache(model: nn.Module, megabytes: float) -> FeatureCache | None:
    """A cache for ``model``'s image encoder when it is frozen and ``megabytes`` > 0, else None (no encoder,
    the prior, a trainable encoder -- whose features change every step)."""
    encoder = getattr(model, "encoder", None)
    if megabytes <= 0 or encoder is None or not getattr(encoder, "frozen", False):
        return None
    if not getattr(model, "conditional", True) or getattr(encoder, "out_channels", 0) <= 0:
        return None
    return FeatureCache(int(megabytes * 2**20))


def encode_batch_images(model: nn.Module, batch: Mapping[str, Any], cache: FeatureCache | None) -> torch.Tensor | None:
    """``model.encode_image(batch["image"])``, through ``cache`` when one is given (keys from
    :data:`KEY_FIELD` when the batch has them)."""
    if cache is None:
        return model.encode_image(batch["image"])
    native = getattr(getattr(model, "cfg", None), "feature_resolution", "image") == "native"
    return cache.encode(model.encoder, batch["image"], batch.get(KEY_FIELD), native=native)
