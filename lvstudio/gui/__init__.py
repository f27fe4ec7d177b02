"""LV Studio's desktop application: PySide6 + pyvistaqt views of what the workers stream.

Layers (napari style): :mod:`.state` holds Qt-free models (the loaded series, the selection with
undo/redo, the parameters, the run being watched) that emit plain callbacks; :mod:`.jobs`
holds the Qt-free functions the worker processes run; :mod:`.runner` is the one place that
starts workers (:mod:`lvstudio.workers`) and reads their messages; everything else is Qt and
draws those models on the Qt thread. Importing this package imports no Qt (a worker process
may import :mod:`.jobs` without paying for PySide6): the application starts with
:func:`lvstudio.gui.app.main` (``lvstudio gui``).
"""
