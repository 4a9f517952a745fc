"""``python -m agents`` runs the ``safe-nav`` command line."""

from agents.harness.cli import main

raise SystemExit(main())
