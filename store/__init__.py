"""asyncwm store: the only code that knows the ``<root>`` layout, Parquet and MLflow.

Submodules:

- :mod:`store.layout`   paths under ``<root>``
- :mod:`store.atomic`   atomic file writes and temp-file cleanup
- :mod:`store.results`  the hive-partitioned Parquet result dataset (the truth of "done")
- :mod:`store.ledger`   JSON records of running and failed jobs
- :mod:`store.tracking` the MLflow adapter (imported lazily; MLflow is slow to import)
"""

from store.atomic import atomic_write, atomic_write_bytes, atomic_write_text, clean_temp_files
from store.layout import Layout

__all__ = [
    "Layout",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "clean_temp_files",
]
