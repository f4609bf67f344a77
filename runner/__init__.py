"""A small pipeline runner: validate pipeline.yaml, plan, cache, execute, publish atomically, resume.

Modules: ``yamlio`` (safe YAML with line numbers), ``spec`` (the DAG and its validation), ``scene``
(scene.yaml), ``params`` (Params dataclass checks), ``keys`` (cache keys), ``files`` (digests,
atomic writes), ``execute`` (a stage in a subprocess, publish), ``worker`` (the subprocess),
``engine`` (plans a scene), ``api`` (what tools ask), ``lock``, ``dask_exec``, ``cli``.
"""
__version__ = "0.1.0"
