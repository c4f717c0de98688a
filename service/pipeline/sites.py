"""Site pipelines from a configuration: no Zenoh and no Rerun here, so that replay and the
pipeline's tests build exactly what the live service builds without either."""

from __future__ import annotations

from moorwatch.model.wind import QualityConfig
from moorwatch.service.pipeline.config import DEFAULT_LIMITS_N, ServiceConfig, SiteConfig
from moorwatch.service.pipeline.modelfile import load_model
from moorwatch.service.pipeline.site import AlertThresholds, SitePipeline, SiteSettings, table_key


def site_settings(sc: SiteConfig, structures: dict | None = None) -> SiteSettings:
    """A site's pipeline settings. ``structures``: a cache of assembled models by model file,
    so that sites of one model share one structure (and one response table)."""
    from moorwatch.model.analysis import prepare

    if structures is not None and sc.model in structures:
        structure = structures[sc.model]
    else:
        structure = prepare(load_model(sc.model))
        if structures is not None:
            structures[sc.model] = structure
    limits = dict(sc.limits) if sc.limits is not None else (
        {k: v for k, v in DEFAULT_LIMITS_N.items() if k in structure.output_names} if sc.model is None else {})
    return SiteSettings(sc.id, structure, limits, sc.rate_hz, sc.heading_deg, sc.window_s, sc.cadence_s,
                        sc.exposure_s, thresholds=AlertThresholds(**sc.alerts.model_dump()), scales=sc.scales,
                        response=sc.response, quality=QualityConfig(max_future_s=sc.max_future_s))


def build_pipelines(cfg: ServiceConfig, structures: dict | None = None) -> dict[str, SitePipeline]:
    """Every configured site's pipeline; sites of one model share its structure and table.
    ``structures``: assembled models by model entry to use instead of reading the files."""
    structures = dict(structures or {})
    tables: dict = {}
    out = {}
    for sc in cfg.sites:
        st = site_settings(sc, structures)
        key = table_key(st)
        pipe = SitePipeline(st, tables.get(key))
        if pipe.table is not None:
            tables[key] = pipe.table
        out[sc.id] = pipe
    return out
