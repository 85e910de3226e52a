"""``python -m trnet ...``: the same as the ``trnet`` command."""

from trnet.cli import main

raise SystemExit(main())
