"""``python -m app`` is the ``depthpilot`` command."""

from app.cli import main

if __name__ == "__main__":  # not when a spawned child (the mission's process) imports it
    raise SystemExit(main())
