"""Benchmarks behind ``depthpilot bench <what>``: each module's ``run(quick) -> dict``."""
