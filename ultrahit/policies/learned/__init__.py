"""The learned runtime policies ``ultrahit``, ``ultrahit-single`` and ``e2e-single``: run-folder
loading (:mod:`.run`), options (:mod:`.config`), the decision window (:mod:`.history`) and the
runtime guards (:mod:`.settle`, :mod:`.revisit`); the policies themselves in :mod:`.policy`.

Import the submodule you need: :mod:`.config` and :mod:`.run` load without torch's models."""
