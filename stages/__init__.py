"""Pipeline stages: one module (or small package) per stage, each exposing ``Params`` and ``run``."""
