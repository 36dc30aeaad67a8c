"""Named sample sets: what a set of a split's samples is called, and which names are allowed.

``pdm sample`` writes each sampler configuration to its own folder ``RUN/<split>/samples/<NAME>/`` (clouds and
``index.json``), so direct and DWS samples, or DDPM and DDIM ones, live side by side and resume on their own.

The default name is derived from the settings that pick the sampler (:func:`default_name`):

* ``<sampler><steps>``: the sampler and its resolved number of steps (``ddpm1000``, ``ddim50``);
* ``-eta<eta>`` for DDIM with a non-zero eta (``ddim100-eta1``);
* ``-g<w>`` for image guidance w != 1, then ``-every<k>`` when its image-withheld call runs on every k-th step
  only (``sample.guidance_every`` > 1); ``-sil<s>`` for silhouette guidance s > 0; ``-best<k>`` for the best
  of k candidates by their silhouette (``sample.candidates`` > 1); ``-draws<d>`` for clouds of d draws joined
  (``sample.draws`` > 1; the reference sets too);
* ``-dws`` when the split's prior is fused in by DWS (``sample.fusion: dws`` and ``RUN/<split>/prior`` holds a
  checkpoint), ``-dws-paper`` for the paper's DWS schedule instead of the reference one; ``-bdm`` for BDM's
  blending (``sample.fusion: bdm``); nothing for direct sampling (``none``, or no prior trained);
* the reference sets: ``-swapped`` for ``sample.condition: swapped`` (each object from another object's photo),
  ``prior-<sampler><steps>[-eta<eta>][-draws<d>]`` for ``condition: none`` (no photo).

Other settings (seed, timestep spacing, the fusion window/milestones, ``center_noise``) are not part of the
name: changing one under the same name is refused by the runner like any changed config, and ``--name`` gives
the variant its own set.
"""

from __future__ import annotations

import re
from typing import Any

from ..errors import UserError, option

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
#: The files a split's ``samples/`` and ``eval/`` folders hold beside the sets' folders (the split's summary,
#: the reference scores, a set's score cache, the old layout's index; :class:`pdmcli.rundir.EvalFiles`): no set
#: may be called one of them, or its ``eval/<NAME>/`` folder would shadow the file.
RESERVED = frozenset({"metrics.json", "per_object.csv", "table.md", "scores.jsonl", "reference-scores.jsonl",
                      "index.json"})


def default_name(sample_cfg: Any, num_train_steps: int, has_prior: bool) -> str:
    """The set name of a ``sample:`` config (see the module docstring). ``has_prior``: whether the split has a
    prior to fuse (``sample.fusion`` says how)."""
    condition = getattr(sample_cfg, "condition", "image")
    name = f"{sample_cfg.sampler}{sample_cfg.resolved_steps(num_train_steps)}"
    if sample_cfg.sampler == "ddim" and sample_cfg.eta:
        name += f"-eta{sample_cfg.eta:g}"
    draws = getattr(sample_cfg, "draws", 1)
    if condition == "none":          # no photo: the prior alone, never fused with anything
        return f"prior-{name}" + (f"-draws{draws}" if draws > 1 else "")
    if getattr(sample_cfg, "guidance", 1.0) != 1.0:
        name += f"-g{sample_cfg.guidance:g}"
        if getattr(sample_cfg, "guidance_every", 1) > 1:
            name += f"-every{sample_cfg.guidance_every}"
    if getattr(sample_cfg, "silhouette", 0.0) > 0:
        name += f"-sil{sample_cfg.silhouette:g}"
    if getattr(sample_cfg, "candidates", 1) > 1:
        name += f"-best{sample_cfg.candidates}"
    if draws > 1:
        name += f"-draws{draws}"
    fusion = applied_fusion(sample_cfg, has_prior)
    if fusion == "dws":
        name += "-dws" if sample_cfg.dws_schedule == "reference" else f"-dws-{sample_cfg.dws_schedule}"
    elif fusion == "bdm":
        name += "-bdm"
    if condition == "swapped":
        name += "-swapped"
    return name


def applied_fusion(sample_cfg: Any, has_prior: bool) -> str:
    """The fusion a sample config gets: its ``fusion`` when the split has a prior, else ``none``."""
    return sample_cfg.fusion if has_prior else "none"


def check_name(name: str) -> str:
    """``name`` when it is a valid set name (one folder name: letters, digits, ``.``, ``_``, ``-``, at most 64
    characters, not starting with a dot or dash); a UserError otherwise."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise UserError(f"{option('name')} {name!r} is not a sample-set name; use letters, digits, '.', '_' or '-' "
                        f"(at most 64, starting with a letter or digit), e.g. {option('name')} ddim50-dws")
    if name.lower() in RESERVED:
        raise UserError(f"{option('name')} {name!r} is the name of one of the split's own files (its eval summary, "
                        f"scores or index); choose another name, e.g. {option('name')} ddim50-dws")
    return name
