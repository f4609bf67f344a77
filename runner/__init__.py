"""A small pipeline runner: validate pipeline.yaml, plan, cache, execute, publish atomically, resume.

Modules: ``yamlio`` (safe YAML with line numbers), ``spec`` (the DAG and its validation),
``params`` (Params dataclass checks), ``digest`` (content hashes with a fingerprint cache),
``engine`` (keys, states, execution, publish, lock), ``worker`` (runs one stage in a subprocess),
``dask_exec`` (Dask executor), ``cli`` (``python -m runner``).
"""
__version__ = "0.1.0"
