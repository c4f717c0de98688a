"""Wind from sonic (or cup-and-vane) anemometers: samples, quality checks, the running window,
the streaming estimator and the integral scales.

``samples``: :class:`SampleBatch`, the sensor frame and the mean-wind rotation; ``quality``:
:class:`QualityConfig`, the rejection :class:`Reason` and the checks that need no history;
``window``: the per-interval sums and running totals; ``scales``: the integral scales;
``estimator``: :class:`WindEstimate` and :class:`WindEstimator`; ``sites``: one message of each
of many sites' estimators at once (:func:`moorwatch.model.wind.sites.feed_sites`).
"""

from moorwatch.model.timebase import NS
from moorwatch.model.wind.estimator import Fed, WindEstimate, WindEstimator
from moorwatch.model.wind.quality import REASONS, SPIKE_REFRESH, QualityConfig, Reason, verdict_labels
from moorwatch.model.wind.samples import SampleBatch, direction_from_deg, rotation_to_mean_wind
from moorwatch.model.wind.scales import integral_scale

__all__ = [
    "NS",
    "REASONS",
    "SPIKE_REFRESH",
    "Fed",
    "QualityConfig",
    "Reason",
    "SampleBatch",
    "WindEstimate",
    "WindEstimator",
    "direction_from_deg",
    "integral_scale",
    "rotation_to_mean_wind",
    "verdict_labels",
]
