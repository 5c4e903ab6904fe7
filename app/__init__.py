"""depthpilot: vision-aided autonomous navigation for PX4 quadrotors.

The pure core (``app.perception``, ``app.planning``, ``app.missions``) takes numpy
arrays and frozen dataclasses and returns them; ``app.runtime`` is the only asyncio
and I/O of the application; ``app.sim`` is a separate peer (fake PX4 + depth camera).
"""

__version__ = "0.1.0"
