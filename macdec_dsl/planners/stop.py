"""The planners' stop request and deadlines: :mod:`macdec_dsl.stop` (below the planners, so
that the backends can ship a deadline without importing them); kept here under its old name."""

from ..stop import Deadline, Stopped, clear_stop, request_stop, stop_requested

__all__ = ["Deadline", "Stopped", "clear_stop", "request_stop", "stop_requested"]
