"""A small pipeline runner: validate pipeline.yaml, plan, cache, execute, publish atomically, resume."""
__version__ = "0.1.0"
