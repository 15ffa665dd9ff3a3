"""``python -m clbump``: the same as the ``clbump`` command (:func:`clbump.cli.run`)."""

from .cli import run

run()
