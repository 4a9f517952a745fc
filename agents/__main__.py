"""``python -m agents`` runs the ``safe-nav`` command line."""

from agents.cli import main

raise SystemExit(main())
