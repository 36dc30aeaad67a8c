"""Sampling a whole test set into a sample set folder (what ``pdm sample`` runs): resume, batching, timing, the
clouds and the index.

``write_sample_set`` samples one cloud per object of a :class:`~pdmcli.data.dataset.PointCloudDataset` with a
:class:`~pdmcli.inference.pipeline.SamplingPipeline`: ``<uid>.ply`` in ``out_dir`` and ``index.json``
(:mod:`pdmcli.samplesets.index`), rewritten atomically after every batch. Each object's noise comes from its own
generator seeded with ``(seed, uid)``, so a cloud depends neither on the batch size nor on which objects were
already done. Resumable: the objects of an existing index with the same ``settings`` and their file present are
kept, not sampled again.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import torch

from ..data.dataset import batch_to, collate, swap_photos, with_photo_of
from ..diffusion.seeding import derive_seed, generator_for
from ..errors import UserError, Worded
from ..eval.efficiency import device_name, track_peak_memory
from ..geometry.pointcloud import write_ply
from ..samplesets.index import SampleRow, read_sample_index, write_sample_index


class SampleSetResult(NamedTuple):
    """objects: objects of the set now in the index (done before + new); new: sampled by this call; nfe: network
    evaluations per sample of the last batch (None when nothing was sampled)."""

    objects: int
    new: int
    nfe: int | None


def finished_rows(index_path: Path, settings: Mapping[str, Any],
                  warn: Callable[[str], None] | None = None) -> dict[str, SampleRow]:
    """{uid: row} of an existing ``index_path`` sampled with the same ``settings`` whose cloud file is present
    (what a resumed call keeps); empty when there is none, another setting, or an unreadable index (passed to
    ``warn``: the set is sampled again)."""
    if not index_path.is_file():
        return {}
    try:
        old = read_sample_index(index_path, fix="sampling every object again")
    except UserError as err:
        if warn is not None:
            warn(Worded(err))
        return {}
    if old.get("settings") != settings:
        return {}
    return {r.uid: r for r in old.rows if old.cloud_path(r).is_file()}


def write_sample_set(pipe: Any, dataset: Any, out_dir: Path, index_path: Path, header: Mapping[str, Any], *,
                     seed: int | str, sampler: str, batch_size: int, device: Any, limit: int = 0,
                     swapped: bool = False, warn: Callable[[str], None] | None = None,
                     progress: Any = None, category_ids: Sequence[int] | None = None) -> SampleSetResult:
    """Sample the first ``limit`` objects of ``dataset`` (0: all) into ``out_dir`` and ``index_path``.

    pipe: the :class:`~pdmcli.inference.pipeline.SamplingPipeline`. header: the index's header fields; its
    ``settings`` decide what a resumed call keeps (:func:`finished_rows`); ``batch_size``, ``device`` and the
    peak memory (``peak_memory_bytes``, ``memory_kind``) are added. seed: the sample seed (each object's
    generator: ``(seed, uid)``). swapped: each object sampled from the photo of the next test object of its
    category (:func:`~pdmcli.data.dataset.swap_photos`). progress: a console progress row (``set_completed``,
    ``advance``) or None. category_ids: the id the models embed for each of the data's categories (by name,
    :func:`~pdmcli.inference.loading.category_ids`; None: the same ids)"""
    header = dict(header)
    todo_idx = list(range(len(dataset)))
    if limit:
        todo_idx = todo_idx[:limit]
    done = finished_rows(index_path, header.get("settings"), warn)
    uids = dataset.uids
    todo = [i for i in todo_idx if uids[i] not in done]
    photo_of = swap_photos([r["category"] for r in dataset.rows]) if swapped else list(range(len(dataset)))
    # Efficiency report inputs (pdm eval): the batch the timings were taken at, the device, peak memory.
    header.update(batch_size=batch_size, device=device_name(device))
    order = {u: k for k, u in enumerate(uids)}

    def write_index() -> None:
        rows = sorted(done.values(), key=lambda r: order.get(r.uid, len(order)))
        write_sample_index(index_path, header, rows)

    nfe = None
    if progress is not None:
        progress.set_completed(len(todo_idx) - len(todo))
    for lo in range(0, len(todo), batch_size):
        chunk = todo[lo:lo + batch_size]
        items = [dataset[i] if photo_of[i] == i else with_photo_of(dataset[i], dataset[photo_of[i]])
                 for i in chunk]
        batch = batch_to(collate(items), device)
        if category_ids is not None:       # the models' ids of the data's categories; rows keep the data's names
            batch = {**batch, "category": torch.as_tensor(category_ids, device=device)[batch["category"]]}
        cond, pcond = pipe.conditions(batch)
        names = batch["uid"]
        gens = [generator_for(seed, u) for u in names]
        t0 = time.perf_counter()
        with track_peak_memory(device) as mem:
            res = pipe.sample(cond, gens, prior_cond=pcond)
        per = (time.perf_counter() - t0) / len(chunk)
        if mem.bytes is not None:
            header["peak_memory_bytes"] = max(int(mem.bytes), int(header.get("peak_memory_bytes") or 0))
            header["memory_kind"] = mem.kind
        nfe = res.nfe
        for b, uid in enumerate(names):
            fname = f"{uid}.ply"
            write_ply(out_dir / fname, res.points[b].float().cpu())
            cat = int(items[b]["category"])
            done[uid] = SampleRow(uid=uid, file=fname, category=dataset.categories[cat],
                                  seed=derive_seed(seed, uid), sampler=sampler, steps=pipe.steps, nfe=res.nfe,
                                  seconds=round(per, 4))
        write_index()
        if progress is not None:
            progress.advance(len(chunk))
    if not todo:
        write_index()
    return SampleSetResult(len([i for i in todo_idx if uids[i] in done]), len(todo), nfe)
