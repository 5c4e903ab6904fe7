"""``python -m app`` is the ``depthpilot`` command."""

from app.cli import main

raise SystemExit(main())
