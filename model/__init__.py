"""moorwatch's numerical core: the modal random response of a moored aerostat.

Pure numerics: arrays and validated descriptions in, frozen results out; no files, sockets or
plots. Frame: the paper's, origin at the aerostat nose, X aft, Y port, Z down (right-handed).
All quantities are SI; angular frequencies are rad/s; spectra are one-sided per rad/s.
"""

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from moorwatch.model.analysis import AnalysisResult, LoadResult, analyze, prepare
    from moorwatch.model.errors import AnalysisInputError, ModelError, UnconstrainedError
    from moorwatch.model.spec import ModelSpec, parse_model_dict, parse_model_toml
    from moorwatch.model.turbulence import WindState

#: where each name of the package lives: imported on first use, so that a light module of the
#: core (moorwatch.model.timebase, moorwatch.model.wind) comes without the numerics' imports
_WHERE = {"AnalysisResult": "analysis", "LoadResult": "analysis", "analyze": "analysis", "prepare": "analysis",
          "AnalysisInputError": "errors", "ModelError": "errors", "UnconstrainedError": "errors",
          "ModelSpec": "spec", "parse_model_dict": "spec", "parse_model_toml": "spec", "WindState": "turbulence"}


def __getattr__(name: str) -> Any:
    where = _WHERE.get(name)
    if where is None:
        raise AttributeError(f"module 'moorwatch.model' has no attribute {name!r}")
    return getattr(importlib.import_module(f"moorwatch.model.{where}"), name)

__all__ = [
    "AnalysisInputError",
    "AnalysisResult",
    "LoadResult",
    "ModelError",
    "ModelSpec",
    "UnconstrainedError",
    "WindState",
    "analyze",
    "parse_model_dict",
    "parse_model_toml",
    "prepare",
]
