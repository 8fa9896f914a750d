"""``python -m mkgrid``: the command line (see :mod:`mkgrid.cli`)."""

from .cli import main

raise SystemExit(main())
