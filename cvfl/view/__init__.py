"""The live view of a run (``--dashboard HOST:PORT``, ``cvfl view RUN_DIR``): a read-only web page of its rounds.

It reads only the run's directory (``rounds.jsonl``, ``metrics.jsonl``, ``summary.json``, ``config.toml``),
so a live run and a finished one are shown by the same code: :mod:`~cvfl.view.files` tails the files,
:mod:`~cvfl.view.app` is the ASGI app (Starlette) with its fixed routes and event stream, and
:mod:`~cvfl.view.serve` runs it with uvicorn in a daemon thread beside the round loop. Needs the ``view``
extra (``pip install 'cvfl[view]'``); docs/view.md.
"""
