"""The photo as pdm reads it: safe image decoding (:mod:`.images`) and the object's mask when a photo has none
(:mod:`.segmentation`, GrabCut)."""
