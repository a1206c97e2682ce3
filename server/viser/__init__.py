"""The viser 3-D console: the scene (:mod:`.scene`), the control panel (:mod:`.panel`), the page
script (:mod:`.js`) and the console that ties them to the simulation (:mod:`.console`)."""
