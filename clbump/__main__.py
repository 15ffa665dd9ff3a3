"""``python -m clbump``: the same as the ``clbump`` command (:func:`clbump.cli.main`)."""

from .cli import main

raise SystemExit(main())
