"""``python -m app.sim [camera] [options]`` is ``depthpilot sim``."""

from app.sim.server import main

raise SystemExit(main())
