"""The names of the analysis methods (:func:`moorwatch.model.analysis.analyze`), in a module of
their own so that the wire contract can name them without importing the numerics."""

from __future__ import annotations

from typing import Literal

#: 'complex' (the default: the coupled modal response by complex modes), 'coupled', 'uncoupled'
#: (the paper's) or 'direct' (see :func:`moorwatch.model.analysis.analyze`)
Method = Literal["complex", "coupled", "uncoupled", "direct"]
