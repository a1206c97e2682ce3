"""The bottom layer: the action vocabulary, the decision and policy types, atomic file writes, the
paths recorded for other machines (``paths``) and saved-settings comparison -- what every other layer speaks."""
