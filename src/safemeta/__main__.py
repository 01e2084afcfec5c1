"""``python -m safemeta`` runs the command line."""

from safemeta.cli import main

raise SystemExit(main())
