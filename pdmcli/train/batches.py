"""From a collated data batch to the network's inputs: the condition, and the (t, ε, x_0) of the objective.

The training noise of a sample is a pure function of ``(seed, step, position in the global batch)``: one
process and K data-parallel processes draw the same numbers, and a resumed run draws what the uninterrupted
run would have drawn, without any RNG state to carry.

Point clouds are used as stored: the preprocessed clouds are already normalised (split-wide mean and std for
R2N2, per shape for Pix3D, docs/design.md §2), and the reference does not re-centre each object before noising, which
would also break the camera that maps the normalised cloud onto the image.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from ..diffusion.seeding import derive_seed


class NoisedBatch(NamedTuple):
    """x0: (B, N, 3) clean clouds; t: (B,) int64 timesteps; noise: (B, N, 3) ε."""

    x0: torch.Tensor
    t: torch.Tensor
    noise: torch.Tensor


def draw_training_noise(points: torch.Tensor, positions: Sequence[int], step: int, seed: int,
                        num_train_steps: int, num_points: int, *, stream: str = "train",
                        timesteps: Sequence[int] | None = None) -> NoisedBatch:
    """Per-sample t ~ U{0..T-1}, ε ~ N(0, I), and a random subset of ``num_points`` of each cloud's points
    (all of them, in stored order, when the cloud has exactly ``num_points``).

    points: (B, P, 3) on any device; positions: (B,) each sample's key within its batch; timesteps: (B,)
    fixed t values to use instead of drawing them (the validation loss uses evenly spread ones). All drawn on
    CPU from a generator seeded by (stream, seed, step, position), then moved to ``points.device``.
    """
    B, P, _ = points.shape
    if len(positions) != B:
        raise ValueError(f"draw_training_noise: {len(positions)} positions for a batch of {B}")
    if timesteps is not None and (len(timesteps) != B or not all(0 <= int(t) < num_train_steps for t in timesteps)):
        raise ValueError(f"draw_training_noise: timesteps must be {B} values in [0, {num_train_steps}), "
                         f"got {list(timesteps)}")
    if num_points > P:
        raise ValueError(f"the model wants {num_points} points but the clouds have only {P}")
    ts, eps, idx = [], [], []
    for pos in positions:
        g = torch.Generator().manual_seed(derive_seed(stream, seed, step, int(pos)))
        t = torch.randint(0, num_train_steps, (1,), generator=g)   # drawn even when replaced: same ε either way
        ts.append(t if timesteps is None else torch.tensor([int(timesteps[len(ts)])]))
        if num_points < P:
            idx.append(torch.randperm(P, generator=g)[:num_points])
        eps.append(torch.randn(num_points, 3, generator=g))
    dev = points.device
    if idx:
        gather = upload(torch.stack(idx), dev)
        x0 = torch.gather(points, 1, gather[..., None].expand(-1, -1, 3))
    else:
        x0 = points
    return NoisedBatch(x0.float(), upload(torch.cat(ts), dev), upload(torch.stack(eps), dev))


def upload(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host tensor on ``device`` without waiting: pinned first when the target is CUDA, so that the copy is
    queued behind the running step instead of stopping the host until the GPU is idle (a blocking copy from
    pageable memory does). Unchanged on the CPU."""
    if device.type == "cpu":
        return t
    if device.type == "cuda" and not t.is_pinned():
        t = t.pin_memory()
    return t.to(device, non_blocking=True)


class ConditionDrops(NamedTuple):
    """Which samples of a training batch keep their image and their category. keep_image, keep_category: (B,)
    bool (on the batch's device)."""

    keep_image: torch.Tensor
    keep_category: torch.Tensor


def draw_condition_drops(positions: Sequence[int], step: int, seed: int, image_drop: float,
                         category_drop: float, device: torch.device | str = "cpu") -> ConditionDrops | None:
    """Per sample, withhold the image with probability ``image_drop`` and the category with probability
    ``category_drop`` (independently): the unconditional branch that image guidance needs, and a model that
    does not need the label. None when both rates are 0 (nothing is drawn, the batch is used as is).

    Drawn from their own stream, seeded by (seed, step, position) like :func:`draw_training_noise`, so the
    noise, timesteps and point subsets are the same with and without drops, and a resumed run draws the same."""
    if not image_drop and not category_drop:
        return None
    img, cat = [], []
    for pos in positions:
        g = torch.Generator().manual_seed(derive_seed("drop", seed, step, int(pos)))
        u = torch.rand(2, generator=g)
        img.append(bool(u[0] >= image_drop))
        cat.append(bool(u[1] >= category_drop))
    dev = torch.device(device)
    return ConditionDrops(upload(torch.tensor(img), dev), upload(torch.tensor(cat), dev))
