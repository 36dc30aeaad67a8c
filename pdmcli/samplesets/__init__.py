"""Named sample sets of a split (``RUN/<split>/samples/<NAME>/``): the names a sampler configuration gets
(:mod:`.names`) and a set's ``index.json`` (:mod:`.index`: its rows and header, the one writer and the
validating reader)."""
