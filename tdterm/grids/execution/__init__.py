"""How runs are launched. Each run is a subprocess of its own (``worker``); the driver
(``driver``) claims runs from the database, hands them to an executor and alone writes the
results back. ``local`` runs them on this machine; ``dask`` on a Dask cluster."""
