"""The engine in worker processes: streaming, cancel, crash isolation, batches and sweeps.

- :mod:`~lvstudio.workers.process`: one engine run in a ``spawn`` worker process --
  :func:`~lvstudio.workers.process.start_worker` and its handle (poll, cancel, join), and
  :func:`~lvstudio.workers.process.spawn_worker` for a process started ahead of its run;
  :mod:`~lvstudio.workers.child` is the worker's side.
- :mod:`~lvstudio.workers.messages`: what a worker streams (Started, Stage, Step, Warning,
  Error, Finished, Cancelled).
- :mod:`~lvstudio.workers.mailbox`, :mod:`~lvstudio.workers.transport`,
  :mod:`~lvstudio.workers.shm`: throttling, serialisation, shared-memory ownership.
- :mod:`~lvstudio.workers.executors`: where jobs run -- local worker processes or
  dask.distributed.
- :mod:`~lvstudio.workers.graph`: jobs with dependencies and retries over an executor.
- :mod:`~lvstudio.workers.batch`, :mod:`~lvstudio.workers.sweep`,
  :mod:`~lvstudio.workers.series`: many frames, parameter grids, warm-started series.

Nothing here imports Qt; the GUI drives these from its timers.
"""
