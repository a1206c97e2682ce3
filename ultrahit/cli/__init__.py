"""The ``ultrahit`` command line: :mod:`.main` builds the parser and runs the commands,
:mod:`.train` the learning commands, :mod:`.dataset` the ``dataset`` sub-commands."""
