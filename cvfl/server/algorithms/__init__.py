"""The built-in algorithms: :class:`~cvfl.server.algorithms.cvfl.Cvfl` and :class:`~cvfl.server.algorithms.vanilla.Vanilla`."""
