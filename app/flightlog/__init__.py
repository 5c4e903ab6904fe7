"""The flight log: a run directory of ``run.json`` + ``log.jsonl`` (docs/flight_log.md).

:class:`FlightLogWriter` writes it (a plain synchronous object with bounded memory),
:func:`read_run` reads it back, :func:`app.flightlog.plot.plot_run` draws it.
"""

from app.flightlog.reader import FlightLog, Stream, read_run
from app.flightlog.writer import FORMAT, FlightLogWriter, to_jsonable

__all__ = ["FORMAT", "FlightLog", "FlightLogWriter", "Stream", "read_run", "to_jsonable"]
