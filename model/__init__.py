"""moorwatch's numerical core: the modal random response of a moored aerostat.

Pure numerics: arrays and validated descriptions in, frozen results out; no files, sockets or
plots. Frame: the paper's, origin at the aerostat nose, X aft, Y port, Z down (right-handed).
All quantities are SI; angular frequencies are rad/s; spectra are one-sided per rad/s.
"""

from moorwatch.model.analysis import AnalysisResult, LoadResult, analyze, prepare
from moorwatch.model.errors import AnalysisInputError, ModelError, UnconstrainedError
from moorwatch.model.spec import ModelSpec, parse_model_dict, parse_model_toml
from moorwatch.model.turbulence import WindState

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
