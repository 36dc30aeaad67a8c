"""Sampling and single-image reconstruction as a library: the loaded models (:mod:`.loading`), the sampling
pipeline that puts them together with the scheduler and the fusion (:mod:`.pipeline`); framing a photo for the model
(:mod:`.framing`), the camera of the crop (:mod:`.camera`) and the loaded model that samples a cloud
(:mod:`.reconstructor`); many photos at once: the files, per-image masks and cameras, the batch loop
(:mod:`.batch`)."""
